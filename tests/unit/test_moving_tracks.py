"""Moving obstacles, companion side: the constant-velocity track (6 states), the aiming-point
search on relative motion, MEG to a moving aiming point, and closed loops against
intruders (point mass, ideal camera, in process)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from tests.unit.test_guidance import least_effort_first_accel
from visavoid.core.aim_search import direct_clearance_m, search_aim
from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.guidance import meg_accel
from visavoid.core.tracker import Tracker, cv_init, cv_predict, cv_update, ekf_init
from visavoid.core.types import InputError
from visavoid.kinematic import fly_paper

CAM = CameraModel.from_hfov(640, 480, 90.0)
I3 = np.eye(3)
DT = 1.0 / 30.0
SPEED = 15.0
FT = 0.3048


def test_cv_prediction_is_constant_velocity_relative_motion():
    x, v = np.array([100.0, 5.0, -3.0]), np.array([-4.0, 2.0, 0.5])
    C = np.diag([4.0, 1.0, 1.0, 9.0, 9.0, 1.0])
    V, a, dt = np.array([15.0, 1.0, -0.5]), np.array([0.0, 2.0, 1.0]), 0.1
    xp, vp, Cp = cv_predict(x, v, C, dt, V, a, 0.0, 0.0)
    np.testing.assert_allclose(xp, x + (v - V) * dt - 0.5 * a * dt * dt, err_msg="position")
    np.testing.assert_array_equal(vp, v, err_msg="velocity")
    Phi = np.eye(6)
    Phi[:3, 3:] = dt * I3
    np.testing.assert_allclose(Cp, Phi @ C @ Phi.T, err_msg="covariance without noise")
    # the white-acceleration noise: Monte Carlo of the exact integral over dt
    rng = np.random.default_rng(3)
    q, n, sub = 0.7, 20000, 50
    h = dt / sub
    dv = rng.normal(0.0, q * math.sqrt(h), (n, sub))  # velocity increments, one axis
    v_end = dv.sum(axis=1)
    x_end = (dv * (dt - (np.arange(sub) + 0.5) * h)).sum(axis=1)
    _, _, Cq = cv_predict(x, v, np.zeros((6, 6)), dt, V, a, 0.0, q)
    emp = np.cov(np.c_[x_end, v_end].T)
    np.testing.assert_allclose(Cq[[0, 3]][:, [0, 3]], emp, rtol=0.05, err_msg="Q of [x, v]")


def test_cv_with_no_velocity_uncertainty_is_the_static_filter():
    """σ_v = 0 and no velocity noise: the 6-state track is the paper's 3-state one."""
    rng = np.random.default_rng(11)
    X = np.array([90.0, 12.0, -4.0])
    kw = dict(ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0)
    static = Tracker(CAM, **kw)
    moving = Tracker(CAM, motion_model="constant_velocity", sigma_v_m_s=0.0, sigma_accel=0.0, **kw)
    V = np.array([SPEED, 0.0, 0.0])
    for k in range(120):
        a = np.array([0.0, 2.0 * math.sin(0.5 * k * DT), 0.0])
        z = CAM.h(X, I3)[None, :] + rng.normal(0.0, 1.0, (1, 2))
        for tr in (static, moving):
            tr.step(k * DT, DT if k else 0.0, V, a, z, np.array([1.0]), I3)
        X = X - V * DT - 0.5 * a * DT * DT
        V = V + a * DT
    s, m = static.tracks[0], moving.tracks[0]
    np.testing.assert_allclose(m.x, s.x, atol=1e-9, err_msg="position")
    np.testing.assert_allclose(m.P, s.P, atol=1e-9, err_msg="covariance")
    np.testing.assert_array_equal(m.v, np.zeros(3), err_msg="velocity")


def cv_nees_passes(n_pass: int) -> np.ndarray:
    """Mean NEES of [x, v] at three checkpoints over seeded passes (1 px noise, matched).

    The vehicle flies at 15 m/s and weaves (±2 m/s² across the line of sight): a
    constant-velocity obstacle's range is observable only through such a manoeuvre. The
    obstacle starts 10° right / 3° down at a depth drawn from N(r0, σ_r²), with a velocity
    drawn from the prior N(0, σ_v²·I)."""
    rng = np.random.default_rng(2027)
    r0, sr, sv, sp = 200.0, 25.0, 3.0, 1.0
    az, el = math.radians(10.0), math.radians(3.0)
    checkpoints = (45, 100, 150)
    nees = np.zeros((n_pass, len(checkpoints)))
    for p in range(n_pass):
        depth = r0 + sr * rng.normal()
        X = depth * np.array([1.0, math.tan(az), math.tan(el)])
        W = sv * rng.normal(size=3)
        V = np.array([SPEED, 0.0, 0.0])
        x, P = ekf_init(CAM.h(X, I3) + rng.normal(0.0, sp, 2), sp, r0, sr, CAM, I3)
        v, C = cv_init(x, P, sv)
        c = 0
        for k in range(1, checkpoints[-1] + 1):
            a = np.array([0.0, 2.0 * math.sin(0.8 * k * DT), 1.0 * math.cos(0.8 * k * DT)])
            X = X + (W - V) * DT - 0.5 * a * DT * DT
            x, v, C = cv_predict(x, v, C, DT, V, a, 0.0, 0.0)
            V = V + a * DT
            res = cv_update(x, v, C, CAM.h(X, I3) + rng.normal(0.0, sp, 2), sp, CAM, I3)
            assert res is not None
            x, v, C = res
            if k == checkpoints[c]:
                e = np.r_[x - X, v - W]
                nees[p, c] = e @ np.linalg.solve(C, e)
                c += 1
    return nees.mean(axis=0)


def test_cv_track_is_consistent_over_200_weaving_passes():
    n = 200
    lo, hi = chi2.ppf([0.025, 0.975], 6 * n) / n
    mean = cv_nees_passes(n)
    assert ((mean > lo) & (mean < hi)).all(), f"mean NEES {mean}, 95 % bounds ({lo:.2f}, {hi:.2f})"


def test_cv_track_rotates_with_the_leg_frame():
    tr = Tracker(
        CAM, ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0,
        motion_model="constant_velocity", sigma_v_m_s=4.0, sigma_accel=0.1,
    )  # fmt: skip
    tr.step(0.0, 0.0, np.array([SPEED, 0, 0]), np.zeros(3), np.array([[400.0, 250.0]]),
            np.array([1.0]), I3)  # fmt: skip
    t = tr.tracks[0]
    t.v = np.array([1.0, -2.0, 0.5])
    x, v, C = t.x.copy(), t.v.copy(), t.C.copy()
    c, s = math.cos(0.7), math.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t.rotate(R)
    np.testing.assert_allclose(t.x, R @ x, err_msg="position")
    np.testing.assert_allclose(t.v, R @ v, err_msg="velocity")
    R6 = np.kron(np.eye(2), R)
    np.testing.assert_allclose(t.C, R6 @ C @ R6.T, err_msg="covariance")
    np.testing.assert_allclose(t.P, t.C[:3, :3], err_msg="P is C's position block")


# ------------------------------------------------------------------ aiming point, MEG
D = 110.0 * FT


def test_search_with_zero_velocities_is_the_static_search():
    rng = np.random.default_rng(5)
    for _ in range(20):
        X = np.r_[rng.uniform(60, 200), rng.normal(0, 15, 2)]
        others = np.c_[rng.uniform(40, 300, 3), rng.normal(0, 40, (3, 2))]
        vel = np.r_[SPEED, rng.normal(0, 1, 2)]
        wp = np.r_[400.0, 0.0, 0.0]
        args = (X, others, vel, wp, 400.0 / SPEED, D, 4.0, 4.0, 3.0, None)
        a, b = search_aim(*args), search_aim(*args, np.zeros(3), np.zeros((3, 3)))
        assert a is not None and b is not None
        np.testing.assert_array_equal(a.aim_rel_m, b.aim_rel_m)
        assert (a.effort, a.clearance_m) == (b.effort, b.clearance_m)
        assert direct_clearance_m(others, vel, wp, 400.0 / SPEED, D) == direct_clearance_m(
            others, vel, wp, 400.0 / SPEED, D, np.zeros((3, 3))
        )


@pytest.mark.parametrize(
    "W",
    [np.array([0.0, -9.0, 0.0]), np.array([-9.0, 1.0, 0.0]), np.array([6.0, 0.0, 0.0]),
     np.array([0.0, 7.0, 2.5])],
    ids=["crossing", "head_on", "overtaking", "descending"],
)  # fmt: skip
def test_the_aiming_point_stands_beside_the_obstacle_where_the_vehicle_meets_it(W):
    """t1 = X_x / (U - W_x); the aiming point is D or more from the obstacle's predicted
    centre at t1, and the plan through it keeps D (less the search's tolerance) from the
    moving centre at every sampled time."""
    U = SPEED
    X = np.array([150.0, -W[1] * 150.0 / (U - W[0]), -W[2] * 150.0 / (U - W[0])])  # collision
    vel = np.array([U, 0.0, 0.0])
    wp = np.array([500.0, 0.0, 0.0])
    plan = search_aim(X, np.zeros((0, 3)), vel, wp, 500.0 / U, D, 4.0, 4.0, 3.0, None, W, None)
    assert plan is not None and plan.clear and plan.flyable, plan
    t1 = X[0] / (U - W[0])
    assert plan.t1_s == pytest.approx(t1)
    centre = X + W * t1
    assert plan.aim_rel_m[0] == pytest.approx(U * t1), "aim x is where the vehicle is at t1"
    assert np.linalg.norm(plan.aim_rel_m - centre) >= D * (1 - 1e-9), "aim inside the sphere"
    # fly the plan: MEG each small step towards the (fixed) predicted aiming point
    p, v, dt, t = np.zeros(3), vel.copy(), 0.01, 0.0
    closest = math.inf
    while t < t1 + 2.0:
        tgo = t1 - t
        if tgo > 0.05:
            a = meg_accel(p, v, plan.aim_rel_m, wp, tgo, plan.t2_s)
        else:
            a = np.zeros(3)
        p, v, t = p + v * dt + 0.5 * a * dt * dt, v + a * dt, t + dt
        closest = min(closest, float(np.linalg.norm(X + W * t - p)))
    assert closest >= D * 0.95, f"plan passed the moving centre at {closest:.1f} m < D {D:.1f}"


def test_meg_to_a_moving_aiming_point_is_the_least_effort_solution():
    """A point moving at W must be passed when the vehicle (x = U·t) draws level with it:
    a numerical root of x(t) = aim_x(t), then the discretised least-effort solution with
    the y, z constraints there, equals meg_accel through the predicted point."""
    rng = np.random.default_rng(9)
    U = SPEED
    for _ in range(15):
        aim0 = np.r_[rng.uniform(60, 200), rng.normal(0, 30, 2)]
        W = np.r_[rng.uniform(-12, 8), rng.normal(0, 5, 2)]
        vel = np.r_[U, rng.normal(0, 2, 2)]
        lo, hi = 0.0, 1000.0  # bisection on U·t - (aim0_x + W_x·t)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if U * mid < aim0[0] + W[0] * mid else (lo, mid)
        t1 = 0.5 * (lo + hi)
        assert t1 == pytest.approx(aim0[0] / (U - W[0]), rel=1e-9)
        h = t1 / 2000
        t2 = round(rng.uniform(2.0, 10.0) / h) * h
        wp = np.r_[U * (t1 + t2), rng.normal(0, 20, 2)]
        aim_t1 = aim0 + W * t1
        a = meg_accel(np.zeros(3), vel, aim_t1, wp, t1, t2)
        for ax in (1, 2):
            ref = least_effort_first_accel(vel[ax], [(t1, aim_t1[ax]), (t1 + t2, wp[ax])])
            assert a[ax] == pytest.approx(ref, rel=0.01, abs=1e-3 * (abs(ref) + 1e-3)), ax


# ------------------------------------------------------------------ config, closed loops
def test_moving_obstacles_need_the_aim_search():
    with pytest.raises(InputError, match="motion_model"):
        AvoiderConfig(motion_model="constant_velocity", aim_search=False)
    with pytest.raises(InputError, match="motion_model"):
        AvoiderConfig(motion_model="ballistic")
    with pytest.raises(InputError, match="sigma_v_m_s"):
        AvoiderConfig(motion_model="constant_velocity", sigma_v_m_s=float("nan"))


def _intruder_flight(model: str, obstacles_ft, velocities_ft_s) -> dict:
    cfg = AvoiderConfig(
        motion_model=model,
        r0_guess_m=600.0 * FT,
        sigma_r_m=300.0 * FT,
        margin_m=10.0 * FT,
        sigma_px=2.0,
        sigma_X=0.03,
        accel_limit_m_s2=4.0,
        climb_rate_max_m_s=4.0,
        descent_rate_max_m_s=3.0,
    )
    r = fly_paper(
        seed=1, config=cfg, camera=CAM, obstacles_ft=obstacles_ft,
        obstacle_velocities_ft_s=velocities_ft_s, latency_s=0.1,
    )  # fmt: skip
    return r.metrics


def test_a_crossing_intruder_is_avoided_only_with_its_velocity_estimated():
    """30 ft/s from the right at 90°, on a collision course at x = 1000 ft (t = 16 s)."""
    obstacles, velocities = ((1000.0, 480.0, -400.0),), ((0.0, -30.0, 0.0),)
    m = _intruder_flight("constant_velocity", obstacles, velocities)
    o = m["obstacles"][0]
    assert o["min_separation_ft"] >= 100.0, f"min separation {o['min_separation_ft']:.1f} ft"
    assert m["waypoint_miss_ft"] is not None and m["waypoint_miss_ft"] <= 5.0, m["waypoint_miss_ft"]
    assert o["velocity_error_at_closest_m_s"] < 3.0, o["velocity_error_at_closest_m_s"]
    static = _intruder_flight("static", obstacles, velocities)["obstacles"][0]
    assert static["min_separation_ft"] < 100.0, "the static model was expected to fail here"


def test_the_velocity_prior_keeps_the_paper_flight_clear():
    """Static spheres under the 6-state model: still clear of d (less tightly estimated)."""
    m = _intruder_flight("constant_velocity", ((600.0, 50.0, -420.0), (1200.0, 0.0, -400.0)), None)
    for o in m["obstacles"]:
        assert o["min_separation_ft"] >= 100.0, (o["name"], o["min_separation_ft"])
    assert m["waypoint_miss_ft"] <= 5.0


def test_avoider_reports_the_velocity_estimate():
    av = Avoider(AvoiderConfig(motion_model="constant_velocity"), CAM)
    from visavoid.core.types import OwnShipState, PixelMeasurement

    own = OwnShipState(0.0, np.zeros(3), np.array([SPEED, 0, 0]), np.zeros(3), I3)
    out = av.step(own, [PixelMeasurement(400.0, 250.0, None)], np.array([500.0, 0, 0]))
    assert out.tracks[0].velocity_ned_m_s.shape == (3,)
    assert av.tracker.tracks[0].C is not None and av.tracker.tracks[0].C.shape == (6, 6)


@pytest.mark.parametrize("W_e", [-9.0, 9.0], ids=["moving_left", "moving_right"])
def test_a_crossing_intruder_is_passed_behind_even_against_the_side_chosen_before(W_e):
    """Ahead of a crossing obstacle the plan must outrun it and an error in its velocity
    carries it into the plan: the aiming point is on the side it comes from, also when the
    previous frame chose the other side (before its velocity was known)."""
    U, W = SPEED, np.array([0.0, W_e, 0.0])
    t_meet = 10.0
    X = np.array([U * t_meet, -W_e * t_meet, 0.0])  # on a collision course
    vel, wp = np.array([U, 0.0, 0.0]), np.array([600.0, 0.0, 0.0])
    ahead = np.array([math.copysign(1.0, W_e), 0.0])  # the side it moves towards
    for prev in (None, ahead):
        plan = search_aim(X, np.zeros((0, 3)), vel, wp, 600.0 / U, D, 4.0, 4.0, 3.0, prev, W, None)
        assert plan is not None and plan.clear and plan.flyable
        assert float(plan.direction_yz @ W[1:]) < 0.0, (
            f"previous side {prev}: aiming point on the side the intruder moves to "
            f"({plan.direction_yz})"
        )
