"""The avoidance's departures from the paper for random layouts (issue: robust in
clutter), each a named config choice; each test shows what the choice does and fails
with the choice switched off.

* ``level_exit``: the aiming point's climb or descent that the autopilot's vertical
  speed limits cannot fly by its time-to-go is replaced by a level exit;
* ``manoeuvre_urgency``: an obstacle on the path is critical as early as its manoeuvre
  needs, not only from the paper's T;
* ``birth_shadow``: a near sphere that sweeps across the image does not start a track
  per frame;
* the velocity reference never asks the autopilot for more than its vertical limits.

``level_exit``, ``manoeuvre_urgency``, ``cluster_merge`` and ``keep_side`` act only
without ``aim_search`` (tests/unit/test_aim_search.py), which replaces them: their tests here
run with ``aim_search=False`` (``LEGACY``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from visavoid.companion.mission import load_mission
from visavoid.companion.mission_runner import MissionRunner, Phase
from visavoid.core.avoider import LEVEL_EXIT_RATE_FRACTION, Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.criteria import assess
from visavoid.core.legs import LegFrame
from visavoid.core.tracker import Tracker
from visavoid.core.types import OwnShipState, PixelMeasurement

ROOT = Path(__file__).resolve().parents[2]
#: the choices before aim_search (which replaces level_exit, manoeuvre_urgency,
#: cluster_merge, side_check and keep_side)
LEGACY = AvoiderConfig(aim_search=False)
CAM = CameraModel.from_hfov(640, 480, 60.0)
V = np.array([15.24, 0.0, 0.0])
WP = np.array([490.0, 0.0, 0.0])


def _own(t: float, pos=(0.0, 0.0, 0.0), vel=V) -> OwnShipState:
    return OwnShipState(t, np.array(pos, float), np.array(vel, float), np.zeros(3), np.eye(3))


def _px(obstacle, o: OwnShipState) -> PixelMeasurement:
    R_CL = (o.R_LB @ CAM.R_BC).T
    u, v = CAM.project((R_CL @ (np.asarray(obstacle) - o.position_ned_m))[None])[0]
    return PixelMeasurement(float(u), float(v), 1.0)


def _converged(cfg: AvoiderConfig, obstacle, frames: int = 60) -> tuple[Avoider, object]:
    """An avoider that has tracked ``obstacle`` (F_L, m; the vehicle at 15.24 m/s along x
    from the origin) for ``frames`` frames at 30 Hz, started with the true range; the last
    step."""
    r0 = float(np.linalg.norm(obstacle))
    av = Avoider(dataclasses.replace(cfg, r0_guess_m=r0, T_s=0.01, manoeuvre_urgency=False), CAM)
    for k in range(frames):
        o = _own(k / 30.0, V * k / 30.0)
        step = av.step(o, [_px(obstacle, o)], WP)
    av.config = cfg  # the criteria of the config under test from here on
    return av, step


def _first_critical(av: Avoider, obstacle, k0: int = 60):
    """Step on (30 Hz, along x at 15.24 m/s) until a track is critical: (own, step)."""
    for k in range(k0, k0 + 300):
        o = _own(k / 30.0, V * k / 30.0)
        step = av.step(o, [_px(obstacle, o)], WP)
        if step.critical_track_id is not None:
            return o, step
    raise AssertionError("the obstacle never became critical")


def test_level_exit_replaces_a_climb_the_vertical_limits_cannot_fly():
    # a sphere 7 m below the path, 1.5 m to the right: (20)'s tangent point is in the
    # plane of X and V, nearly straight up (about 30 m within the time-to-go), which a
    # vehicle limited to 3 m/s up cannot fly
    obstacle = np.array([110.0, 1.5, 7.0])
    cfg = dataclasses.replace(LEGACY, range_sigma_k=0.0)  # the criteria on the estimate itself
    d = cfg.d_eff_m
    av, _ = _converged(cfg, obstacle, frames=30)
    o, step = _first_critical(av, obstacle, 30)
    aim = np.asarray(step.aiming_point_ned_m) - o.position_ned_m
    assert abs(aim[2]) < 1e-6, f"aiming point {aim[2]:.2f} m off the vehicle's level"
    # on the circle the safety sphere cuts in the vehicle's level plane: at d in 3-D
    x = av.tracker.tracks[0].x
    gap = float(np.linalg.norm(aim - x))
    assert gap == pytest.approx(d, rel=0.02), f"level aiming point {gap:.2f} m from the centre"

    paper, _ = _converged(dataclasses.replace(cfg, level_exit=False), obstacle, frames=30)
    o0, step0 = _first_critical(paper, obstacle, 30)
    aim0 = np.asarray(step0.aiming_point_ned_m) - o0.position_ned_m
    climb = -aim0[2] / step0.t_go_s
    assert climb > LEVEL_EXIT_RATE_FRACTION * cfg.climb_rate_max_m_s, (
        f"without level_exit the aiming point asks for {climb:.2f} m/s up on average"
    )


def test_a_small_climb_within_the_limits_keeps_the_papers_aiming_point():
    obstacle = np.array([160.0, 20.0, 3.0])  # mostly beside: (20)'s exit is nearly level
    cfg = dataclasses.replace(LEGACY, range_sigma_k=0.0)
    av, _ = _converged(cfg, obstacle, frames=30)
    paper, _ = _converged(dataclasses.replace(cfg, level_exit=False), obstacle, frames=30)
    o, a = _first_critical(av, obstacle, 30)
    o0, b = _first_critical(paper, obstacle, 30)
    assert o.time_s == o0.time_s
    np.testing.assert_allclose(a.aiming_point_ned_m, b.aiming_point_ned_m, atol=1e-9)
    dz = float(b.aiming_point_ned_m[2] - o.position_ned_m[2])
    assert abs(dz) < LEVEL_EXIT_RATE_FRACTION * cfg.descent_rate_max_m_s * b.t_go_s


def test_an_obstacle_on_the_path_is_critical_as_early_as_its_manoeuvre_needs():
    cfg = LEGACY  # T = 4 s, 4 m/s²
    d = cfg.d_eff_m
    X = np.array([15.24 * 5.0 + d * 0.3, 0.5, 0.0])  # on the path, 5 s out (tangent point)
    pos, vel = np.zeros(3), V
    on = assess(X, pos, vel, d, cfg.T_s, math.inf, 0.2, None, 0.0, None, cfg.accel_limit_m_s2, 0.5)
    off = assess(X, pos, vel, d, cfg.T_s, math.inf, 0.2)
    assert 4.0 < on.t_go_rel_s < 5.7
    assert on.critical, "33.5 m aside at 4 m/s² takes 5.2 s (+0.5 s): critical at 5 s to go"
    assert not off.critical, "the paper's T = 4 s: not yet"
    # the time needed on a profile at the limit: just enough, not more than the paper's T
    # needs for an obstacle already nearly beside the path
    beside = np.array([15.24 * 5.0, 28.0, 0.0])
    c = assess(beside, pos, vel, d, cfg.T_s, math.inf, 0.2, None, 0.0, None, 4.0, 0.5)
    assert c.cone.in_cone and not c.critical, "a 5 m side step at 5 s to go is not urgent"


def _shadow_tracker(shadow: bool) -> Tracker:
    d = AvoiderConfig().d_eff_m
    return Tracker(
        CAM,
        ztest_threshold=3.0,
        sigma_X=0.03,
        sigma_r_m=3.0,
        r0_guess_m=(math.hypot(30.0, 10.0), 240.0),  # the near one at its true range
        shadow_range_m=2.0 * d if shadow else 0.0,
        shadow_radius_m=d,
    )


@pytest.mark.parametrize("shadow", [True, False])
def test_a_near_sphere_sweeping_across_the_image_starts_no_duplicate(shadow):
    """A confirmed track 30 m ahead and 10 m aside; its measurement comes 40 px off the
    prediction (close up, faster than the filter follows): with the shadow, no track is
    born; without it (the paper's rule), a duplicate at r0 = 240 m."""
    tr = _shadow_tracker(shadow)
    R_CL = np.eye(3)  # camera along F_L x (paper convention)
    target = np.array([30.0, 10.0, 0.0])
    u = CAM.cx + CAM.fx * target[1] / target[0]
    v = CAM.cy
    sig = np.array([1.0])
    for k in range(5):  # converge on the true bearing
        tr.step(k / 30.0, 1 / 30.0 if k else 0.0, np.zeros(3), np.zeros(3),
                np.array([[u, v]]), sig, R_CL)  # fmt: skip
    assert len(tr.tracks) == 1 and tr.tracks[0].n_updates >= 3
    res = tr.step(0.2, 1 / 30.0, np.zeros(3), np.zeros(3), np.array([[u + 40.0, v]]), sig, R_CL)
    assert res.measurement_track_ids == (None,) if shadow else len(res.born_ids) == 1
    assert len(tr.tracks) == (1 if shadow else 2)
    assert res.shadowed == ((0,) if shadow else ())
    # a sphere far from the near one still starts its own track in its shadow's absence
    far = tr.step(0.25, 1 / 30.0, np.zeros(3), np.zeros(3), np.array([[40.0, 400.0]]), sig, R_CL)
    assert len(far.born_ids) == 1


def test_the_vertical_velocity_reference_stays_within_the_autopilots_limits():
    m = load_mission(ROOT / "sim/scenarios/missions/paper.toml")
    assert (m.climb_rate_max_m_s, m.descent_rate_max_m_s) == (4.0, 3.0)
    r = MissionRunner(m)
    own = _own(0.0, (60.96, 0.0, -121.92), (15.24, 0.0, 0.0))
    r.begin(own)
    r.on_offboard()

    @dataclasses.dataclass
    class Step:
        accel_cmd_ned_m_s2: np.ndarray

    up = Step(np.array([0.0, 0.0, -4.0]))  # the guidance asks for 4 m/s² up, for 5 s
    vz = []
    for k in range(150):
        t = k / 30.0
        own = _own(t, (60.96 + 15.24 * t, 0.0, -121.92), (15.24, 0.0, -min(4.0 * t, 4.0)))
        cmd = r.update(t, own, up)
        vz.append(float(cmd.velocity_ned_m_s[2]))
    assert r.phase == Phase.AVOID
    assert min(vz) == pytest.approx(-m.climb_rate_max_m_s), "the reference is clipped at the limit"
    assert min(vz) >= -m.climb_rate_max_m_s - 1e-9


def test_the_leg_frame_carries_the_level_exit_on_a_climbing_leg():
    """On a climbing leg 'level' is the leg's own plane: the aiming point keeps the
    vehicle on its climb (z of F_L unchanged), not at its altitude."""
    f = LegFrame.between([0.0, 0.0, 0.0], [400.0, 0.0, -70.5])  # 10 deg climb
    assert math.degrees(f.climb_rad) == pytest.approx(10.0, abs=0.01)
    z_axis_ned = f.R_NL[:, 2]
    assert z_axis_ned[0] > 0.15 and z_axis_ned[2] > 0.95  # below the leg, tilted forward


def test_a_cluster_with_no_way_between_is_avoided_as_one_obstacle():
    """Two spheres 63 m apart (less than 2(d + margin) = 67 m: no way between them at d):
    with cluster_merge the aiming point clears both, and the legs to it and on to the
    waypoint pass neither within d + margin; sphere by sphere (with only the side check),
    the aiming point leads within d of one of them."""
    from tests.unit.test_avoider import inject
    from visavoid.core.avoider import _segment_distance

    ft = 0.3048
    o = _own(0.0, np.array([200.0, 0.0, -400.0]) * ft)
    left = np.array([900.0, -70.0, -400.0]) * ft - o.position_ned_m
    right = np.array([1000.0, 110.0, -420.0]) * ft - o.position_ned_m
    wp = np.array([1800.0, 0.0, -400.0]) * ft
    res = {}
    for merge in (True, False):
        av = Avoider(dataclasses.replace(LEGACY, T_s=20.0, cluster_merge=merge), CAM)
        inject(av, [left, right])
        res[merge] = av.step(o, [], wp)
    d = AvoiderConfig().d_eff_m

    def clearance(step) -> float:
        aim = np.asarray(step.aiming_point_ned_m)
        centres = [o.position_ned_m + left, o.position_ned_m + right]
        return min(
            min(_segment_distance(c, o.position_ned_m, aim), _segment_distance(c, aim, wp))
            for c in centres
        )

    assert res[True].critical_track_id is not None
    assert clearance(res[True]) >= d * 0.98, f"merged: legs pass {clearance(res[True]):.1f} m"
    assert clearance(res[False]) < d, "one sphere at a time: the aim leads into the other"


@pytest.mark.parametrize("keep", [True, False])
def test_the_aiming_side_is_kept_while_the_obstacle_stays_critical(keep):
    """An obstacle near the line of flight whose estimate crosses it (2 m right, then 2 m
    left, 60 m ahead): (20)'s nearer tangent point flips sides; with keep_side the aim
    stays on the side chosen first."""
    from tests.unit.test_avoider import inject

    av = Avoider(dataclasses.replace(LEGACY, T_s=20.0, keep_side=keep), CAM)
    sides = []
    for k, y in enumerate((2.0, -2.0, 2.0, -2.0)):
        o = _own(k / 30.0, V * k / 30.0)
        inject(av, [[60.0, y, 0.0]])
        step = av.step(o, [], WP)
        assert step.critical_track_id == 0
        sides.append(np.sign(step.aiming_point_ned_m[1] - o.position_ned_m[1]))
    if keep:
        assert len(set(sides)) == 1, f"the side flipped: {sides}"
    else:
        assert len(set(sides)) == 2, f"(20) should flip with the estimate: {sides}"


def test_an_obstacle_critical_from_its_manoeuvre_time_stays_critical_as_the_vehicle_moves_aside():
    """manoeuvre_urgency's time shrinks as the vehicle starts to move aside; the urgency
    the obstacle became critical with is kept (as T is), so guidance does not hand back
    to PN half-way through the manoeuvre and come back to it too late."""
    from tests.unit.test_avoider import inject

    cfg = dataclasses.replace(LEGACY, accel_limit_m_s2=3.0)  # 33.5 m aside: 6.3 s needed
    av = Avoider(cfg, CAM)
    inject(av, [[100.0, 0.5, 0.0]])  # on the path, 5.8 s to its tangent point
    first = av.step(_own(0.0), [], WP)
    assert first.critical_track_id == 0 and first.t_go_s > cfg.T_s * (1 + cfg.hysteresis)
    side = float(np.sign(first.aiming_point_ned_m[1]))
    # 0.3 s later, moving aside towards the aiming point at 4 m/s
    moved = _own(0.3, (4.6, side * 0.6, 0.0), (15.24, side * 4.0, 0.0))
    x_then = [100.0 - 4.6, 0.5 - side * 0.6, 0.0]
    inject(av, [x_then])
    later = av.step(moved, [], WP)
    assert later.t_go_s > cfg.T_s * (1 + cfg.hysteresis), "T's own hysteresis would keep it"
    assert later.critical_track_id == 0, "handed back to PN half-way through the manoeuvre"
    # a fresh avoider in that state would not call it critical yet: it is the kept urgency
    fresh = Avoider(cfg, CAM)
    inject(fresh, [x_then])
    assert fresh.step(moved, [], WP).critical_track_id is None
