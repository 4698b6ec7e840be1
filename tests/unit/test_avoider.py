"""Avoider.step: the whole core per frame; bad input; invariants of the command."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from visavoid.core.avoider import PAPER_R0_GUESS_M, Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.guidance import meg_accel, pn_accel
from visavoid.core.types import InputError, OwnShipState, PixelMeasurement

CAM = CameraModel.from_hfov(640, 480, 60.0)
WP = np.array([500.0, 0.0, -120.0])
V = np.array([15.0, 0.0, 0.0])


def own(t, pos=None, vel=V):
    pos = np.array([0.0, 0.0, -120.0]) + V * t if pos is None else pos
    return OwnShipState(t, pos, vel, np.zeros(3), np.eye(3))


def px_of(obstacle_ned, o: OwnShipState):
    R_CL = (o.R_LB @ CAM.R_BC).T
    u, v = CAM.project((R_CL @ (obstacle_ned - o.position_ned_m))[None])[0]
    return PixelMeasurement(float(u), float(v))


def snapshot(av: Avoider):
    return (
        [
            (t.track_id, t.x.copy(), t.P.copy(), t.n_updates, t.last_update_s)
            for t in av.tracker.tracks
        ],
        av.tracker.n_created,
        av._prev,
    )


def assert_same(a, b):
    assert len(a[0]) == len(b[0]) and a[1] == b[1] and a[2] is b[2]
    for (i1, x1, P1, n1, t1), (i2, x2, P2, n2, t2) in zip(a[0], b[0], strict=True):
        assert i1 == i2 and n1 == n2 and t1 == t2
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(P1, P2)


def running_avoider():
    av = Avoider(AvoiderConfig(), CAM)
    obs = np.array([150.0, 10.0, -125.0])
    for k in range(5):
        o = own(k / 30)
        av.step(o, [px_of(obs, o)], WP)
    return av, obs


@pytest.mark.parametrize(
    "kind, field",
    [
        ("u_nan", "measurements[0].u_px"),
        ("v_inf", "measurements[0].v_px"),
        ("sigma_nan", "measurements[0].sigma_px"),
        ("sigma_neg", "measurements[0].sigma_px"),
        ("radius_neg", "measurements[0].radius_px"),
        ("radius_inf", "measurements[0].radius_px"),
        ("outside", "outside the 640x480 image"),
        ("not_a_measurement", "measurements[1]"),
        ("waypoint_nan", "waypoint_ned_m"),
        ("waypoint_shape", "waypoint_ned_m"),
        ("t_f_inf", "t_f_s"),
        ("time_backwards", "own.time_s"),
        ("own_not_state", "own"),
    ],
)
def test_bad_input_names_the_field_and_leaves_state_unchanged(kind, field):
    av, obs = running_avoider()
    before = snapshot(av)
    o = own(5 / 30)
    good = px_of(obs, o)
    meas = [good]
    wp, t_f, oo = WP, None, o
    if kind == "u_nan":
        meas = [PixelMeasurement(math.nan, good.v_px)]
    elif kind == "v_inf":
        meas = [PixelMeasurement(good.u_px, math.inf)]
    elif kind == "sigma_nan":
        meas = [PixelMeasurement(good.u_px, good.v_px, math.nan)]
    elif kind == "sigma_neg":
        meas = [PixelMeasurement(good.u_px, good.v_px, -1.0)]
    elif kind == "radius_neg":
        meas = [PixelMeasurement(good.u_px, good.v_px, None, -3.0)]
    elif kind == "radius_inf":
        meas = [PixelMeasurement(good.u_px, good.v_px, None, math.inf)]
    elif kind == "outside":
        meas = [good, PixelMeasurement(700.0, 10.0)]
    elif kind == "not_a_measurement":
        meas = [good, (1.0, 2.0)]
    elif kind == "waypoint_nan":
        wp = np.array([1.0, math.nan, 0.0])
    elif kind == "waypoint_shape":
        wp = np.zeros(2)
    elif kind == "t_f_inf":
        t_f = math.inf
    elif kind == "time_backwards":
        oo = own(0.0)
    elif kind == "own_not_state":
        oo = {"time_s": 1.0}
    with pytest.raises(InputError) as ei:
        av.step(oo, meas, wp, t_f)
    assert field in str(ei.value)
    assert_same(before, snapshot(av))
    # and it still works afterwards
    out = av.step(o, [good], WP)
    assert out.measurement_track_ids == (0,)


@pytest.mark.parametrize(
    "field, value",
    [
        ("position_ned_m", [0.0, math.nan, 0.0]),
        ("velocity_ned_m_s", [math.inf, 0.0, 0.0]),
        ("accel_ned_m_s2", [0.0, 0.0]),
        ("R_LB", np.diag([1.0, 1.0, -1.0])),
        ("time_s", math.nan),
    ],
)
def test_bad_own_ship_state_is_refused_at_construction(field, value):
    kw = dict(
        time_s=0.0,
        position_ned_m=np.zeros(3),
        velocity_ned_m_s=V,
        accel_ned_m_s2=np.zeros(3),
        R_LB=np.eye(3),
    )
    kw[field] = value
    with pytest.raises(InputError, match=f"OwnShipState.{field}"):
        OwnShipState(**kw)


@pytest.mark.parametrize("r0", [0.0, -5.0, (100.0, 0.0), (), math.nan, "far", [1.0, math.inf]])
def test_bad_range_guess_is_refused(r0):
    with pytest.raises(InputError, match="r0_guess_m"):
        AvoiderConfig(r0_guess_m=r0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("d_m", 0.0),
        ("margin_m", -1.0),
        ("T_s", math.inf),
        ("sigma_px", 0.0),
        ("accel_limit_m_s2", -1.0),
        ("assignment", "nearest"),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(InputError, match=field):
        AvoiderConfig(**{field: value})


def test_range_guess_accepts_scalars_lists_and_arrays():
    assert AvoiderConfig(r0_guess_m=np.float64(50.0)).r0_guess_m == 50.0
    assert AvoiderConfig(r0_guess_m=[10.0, 20.0]).r0_guess_m == (10.0, 20.0)
    assert AvoiderConfig(r0_guess_m=np.array([10.0, 20.0])).r0_guess_m == (10.0, 20.0)


def test_diagnostics_cannot_corrupt_the_tracker():
    av, obs = running_avoider()
    out = av.step(own(5 / 30), [px_of(obs, own(5 / 30))], WP)
    with pytest.raises(ValueError):
        out.tracks[0].position_rel_ned_m[0] = 0.0
    with pytest.raises(ValueError):
        out.tracks[0].covariance_ned_m2[0, 0] = 0.0


def test_r0_sequence_is_used_in_track_creation_order():
    av = Avoider(AvoiderConfig.paper(), CAM)
    o = own(0.0)
    obs = [
        np.array([130.0, 15.0, -125.0]),
        np.array([300.0, 0.0, -120.0]),
        np.array([200.0, -30.0, -110.0]),
    ]
    out = av.step(o, [px_of(x, o) for x in obs], WP)
    assert out.born_track_ids == (0, 1, 2)
    r0 = [t.r0_m for t in av.tracker.tracks]
    assert r0 == [PAPER_R0_GUESS_M[0], PAPER_R0_GUESS_M[1], PAPER_R0_GUESS_M[1]]
    for t in out.tracks:  # X0 = r0·[1, z0]: depth along the optical axis is r0
        assert t.position_rel_ned_m[0] == pytest.approx(av.tracker.tracks[t.track_id].r0_m)


def test_modes_pn_meg_escape():
    cfg = AvoiderConfig(r0_guess_m=150.0)
    # nothing in view: PN (25) to the waypoint
    av = Avoider(cfg, CAM)
    o = own(0.0)
    out = av.step(o, [], WP)
    t_f = (WP[0] - o.position_ned_m[0]) / V[0]
    assert out.mode == "pn" and out.critical_track_id is None
    assert out.t_f_s == pytest.approx(t_f)
    np.testing.assert_allclose(out.accel_cmd_ned_m_s2, pn_accel(o.position_ned_m, V, WP, t_f))
    # an obstacle dead ahead within T: critical, MEG through the right-hand tangent point
    av = Avoider(AvoiderConfig(r0_guess_m=60.0), CAM)
    obs = o.position_ned_m + np.array([60.0, 0.0, 0.0])
    for k in range(3):
        ok = own(k / 30)
        out = av.step(ok, [px_of(obs, ok)], WP)
    assert out.mode == "meg" and out.critical_track_id == 0
    tr = out.track(0)
    assert tr.critical and 0 < out.t_go_s < cfg.T_s and tr.cone_kind == "parallel"
    assert out.aiming_point_ned_m[1] > ok.position_ned_m[1]  # dead ahead: pass on the right
    expect = meg_accel(
        ok.position_ned_m,
        V,
        out.aiming_point_ned_m,
        WP,
        out.t_go_s,
        out.t_f_s - ok.time_s - out.t_go_s,
    )
    np.testing.assert_allclose(out.accel_unlimited_ned_m_s2, expect)
    assert out.accel_cmd_ned_m_s2[0] == 0.0
    # inside the safety sphere (range guess 20 m < d + margin): escape at the limit, away
    av = Avoider(AvoiderConfig(r0_guess_m=20.0), CAM)
    obs = o.position_ned_m + np.array([20.0, 3.0, 0.0])
    out = av.step(o, [px_of(obs, o)], WP)
    assert out.mode == "pn" and out.tracks[0].n_updates == 1  # tentative: not critical yet
    for k in (1, 2):
        ok = OwnShipState(k / 30, o.position_ned_m, V * 0.01, np.zeros(3), np.eye(3))
        out = av.step(ok, [px_of(obs, ok)], WP)
    assert out.mode == "escape" and out.track(0).cone_kind == "inside" and out.t_go_s == 0.0
    depth = cfg.d_eff_m - np.linalg.norm(out.track(0).position_rel_ned_m)
    assert depth > cfg.escape_band_m  # deep inside: full authority
    a = out.accel_cmd_ned_m_s2
    assert np.hypot(a[1], a[2]) == pytest.approx(cfg.accel_limit_m_s2) and a[1] < 0  # go west


def test_command_invariants_and_no_nan_under_random_input():
    """Random attitudes, jumps, detections anywhere in the image, tracks passing behind."""
    rng = np.random.default_rng(99)
    cfg = AvoiderConfig(accel_limit_m_s2=3.0, max_tracks=8)
    av = Avoider(cfg, CameraModel.from_hfov(640, 480, 90.0))
    t = 0.0
    pos = np.zeros(3)
    for _ in range(600):
        t += rng.uniform(0.0, 0.2)
        vel = rng.normal(size=3) * rng.choice([0.0, 1.0, 20.0])
        pos = pos + rng.normal(size=3) * 5
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        o = OwnShipState(t, pos, vel, rng.normal(size=3), R)
        n = rng.integers(0, 4)
        meas = [
            PixelMeasurement(
                rng.uniform(-0.5, 639.5), rng.uniform(-0.5, 479.5), rng.choice([None, 0.5, 5.0])
            )
            for _ in range(n)
        ]
        wp = pos + rng.normal(size=3) * 100
        out = av.step(o, meas, wp, None if rng.random() < 0.5 else t + rng.uniform(-5, 20))
        a = out.accel_cmd_ned_m_s2
        assert np.isfinite(a).all() and a[0] == 0.0
        assert np.hypot(a[1], a[2]) <= cfg.accel_limit_m_s2 * (1 + 1e-12)
        assert len(out.tracks) <= cfg.max_tracks
        for tr in out.tracks:
            assert np.isfinite(tr.position_rel_ned_m).all()
            assert np.isfinite(tr.covariance_ned_m2).all()
            assert np.isfinite(tr.aiming_point_ned_m).all()
            assert np.linalg.eigvalsh(tr.covariance_ned_m2).min() > 0
        assert out.ztest.shape == (n, len(out.ztest_track_ids))
        assert not np.isnan(out.ztest).any()


def test_avoider_does_not_mutate_its_inputs():
    av, obs = running_avoider()
    o = own(5 / 30)
    wp = WP.copy()
    meas = [px_of(obs, o)]
    keep = copy.deepcopy(meas)
    av.step(o, meas, wp)
    np.testing.assert_array_equal(wp, WP)
    assert meas == keep


def inject(av: Avoider, rel_positions):
    from visavoid.core.tracker import Track

    av.tracker.tracks = [
        Track(i, np.asarray(x, dtype=float), np.eye(3) * 0.01, 0.0, 0.0, 10, 100.0)
        for i, x in enumerate(rel_positions)
    ]
    av.tracker.n_created = len(rel_positions)


def test_most_critical_is_the_smallest_time_to_go():
    """The paper's rule (aim_search off; with it: the first along the leg, test_aim_search)."""
    av = Avoider(AvoiderConfig(aim_search=False), CAM)
    inject(av, [[55.0, 3.0, 0.0], [40.0, -4.0, 1.0], [300.0, 0.0, 0.0]])
    out = av.step(own(0.0), [], WP)
    crit = {t.track_id: t for t in out.tracks if t.critical}
    assert set(crit) == {0, 1}  # the third is beyond T
    assert crit[1].t_go_s < crit[0].t_go_s and out.critical_track_id == 1
    assert out.t_go_s == crit[1].t_go_s
    np.testing.assert_array_equal(out.aiming_point_ned_m, crit[1].aiming_point_ned_m)


def test_aiming_point_beyond_the_waypoint_and_waypoint_passed():
    av = Avoider(AvoiderConfig(), CAM)
    o = own(0.0)
    inject(av, [[50.0, 2.0, 0.0]])
    near_wp = o.position_ned_m + np.array([45.0, 0.0, 0.0])  # t_f before the aiming point
    out = av.step(o, [], near_wp, t_f_s=o.time_s + 30.0)  # explicit t_f: aim is before it
    assert out.mode == "meg" and out.t_f_s == pytest.approx(30.0)
    t1 = out.t_go_s
    out = av.step(own(0.0), [], near_wp, t_f_s=t1 + 0.1)  # t2 = 0.1 s < hand-over
    assert out.mode == "pn_aim"
    np.testing.assert_allclose(
        out.accel_unlimited_ned_m_s2, pn_accel(o.position_ned_m, V, out.aiming_point_ned_m, t1)
    )
    behind = o.position_ned_m - np.array([10.0, 0.0, 0.0])
    out = Avoider(AvoiderConfig(), CAM).step(o, [], behind)
    assert out.mode == "coast" and np.array_equal(out.accel_cmd_ned_m_s2, np.zeros(3))


def test_side_check_aims_away_from_a_second_obstacle():
    """Two obstacles with no gap (the generic two_in_view scenario at its start): the
    nearer tangent point of the critical one leads into the other's sphere, so the far
    tangent point is taken; with side_check=False the paper's (20) keeps the near one."""
    ft = 0.3048
    o = own(0.0, pos=np.array([200.0, 0.0, -400.0]) * ft)
    left = np.array([900.0, -70.0, -400.0]) * ft - o.position_ned_m
    right = np.array([1000.0, 110.0, -420.0]) * ft - o.position_ned_m
    wp = np.array([1800.0, 0.0, -400.0]) * ft
    res = {}
    for check in (True, False):
        cfg = AvoiderConfig(T_s=20.0, side_check=check, cluster_merge=False, aim_search=False)
        av = Avoider(cfg, CAM)
        inject(av, [left, right])
        res[check] = av.step(o, [], wp)
    assert res[False].critical_track_id == 0 and not res[False].aim_side_switched
    assert res[False].aiming_point_ned_m[1] > o.position_ned_m[1] + left[1]  # east of left
    assert res[True].critical_track_id == 0 and res[True].aim_side_switched
    assert res[True].aiming_point_ned_m[1] < o.position_ned_m[1] + left[1]  # west of left
    assert res[True].mode == "meg" and res[True].accel_cmd_ned_m_s2[1] < 0  # turning west


def test_uncertain_range_makes_the_criteria_act_earlier():
    """range_sigma_k: a track 150 m dead ahead whose range σ is 60 m (unobservable so far)
    is judged at 90 m: critical with T = 7 s, where the mean estimate (k = 0, the
    paper's rule) is not yet."""
    from visavoid.core.tracker import Track

    out = {}
    for k in (0.0, 1.0):
        av = Avoider(AvoiderConfig(T_s=7.0, range_sigma_k=k), CAM)
        P = np.diag([60.0**2, 0.01, 0.01])
        av.tracker.tracks = [Track(0, np.array([150.0, 0.0, 0.0]), P, 0.0, 0.0, 9, 150.0)]
        av.tracker.n_created = 1
        out[k] = av.step(own(0.0), [], WP)
    assert out[0.0].critical_track_id is None and out[0.0].tracks[0].t_go_s > 7.0
    assert out[1.0].critical_track_id == 0 and out[1.0].t_go_s < 7.0
    # the reported track estimate itself is not changed
    np.testing.assert_array_equal(out[1.0].tracks[0].position_rel_ned_m, [150.0, 0.0, 0.0])


def test_a_single_false_detection_never_commands_and_is_forgotten():
    """Generic range guess 180 m ± 90 m, pulled in by 1σ: a one-frame false detection dead
    ahead would be critical at once. Tentative, it is not; after 1 s unseen it is gone."""
    cfg = AvoiderConfig(r0_guess_m=180.0, sigma_r_m=90.0, T_s=7.0)
    av = Avoider(cfg, CAM)
    out = av.step(own(0.0), [PixelMeasurement(CAM.cx, CAM.cy)], WP)
    assert out.born_track_ids == (0,) and out.mode == "pn"
    assert out.tracks[0].t_go_s < cfg.T_s and out.tracks[0].in_cone  # would be critical
    assert not out.tracks[0].critical
    for k in range(1, 40):
        out = av.step(own(k / 30), [], WP)
        assert out.mode == "pn"
        if out.dropped_track_ids:
            break
    assert out.dropped_track_ids == (0,) and out.tracks == ()
    assert out.time_s == pytest.approx(31 / 30)  # first frame more than 1 s after it
