"""``aim_search``: aiming points weighed against every track (visavoid/core/aim_search.py).

Oracles: the plan against the closed-form MEG and against a discretised least-effort
solution; closed-loop flights (perfect tracks, point mass) against the safety spheres;
and a random layout flown in process with the camera, which the paper's rule breaks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.unit.test_avoider import inject
from visavoid.core.aim_search import (
    CLEARANCE_TOL,
    VERTICAL_RATE_FRACTION,
    _lateral,
    direct_clearance_m,
    plan_coefficients,
    search_aim,
)
from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.criteria import collision_cone
from visavoid.core.guidance import meg_accel
from visavoid.core.types import OwnShipState
from visavoid.kinematic import fly_paper

CAM = CameraModel.from_hfov(640, 480, 60.0)
FT = 0.3048
U = 15.24
#: the paper's mission without the paper's rule: every departure off, as printed
PAPER_RULE = dict(
    aim_search=False, cluster_merge=False, side_check=False, level_exit=False,
    keep_side=False, manoeuvre_urgency=False,
)  # fmt: skip


def _own(t: float, pos, vel) -> OwnShipState:
    return OwnShipState(t, np.asarray(pos, float), np.asarray(vel, float), np.zeros(3), np.eye(3))


def test_the_plan_is_the_exact_meg_and_passes_through_its_points():
    rng = np.random.default_rng(3)
    for _ in range(50):
        t1, t2 = rng.uniform(0.5, 20.0, 2)
        v0 = rng.normal(0.0, 3.0, 2)
        A = rng.normal(0.0, 40.0, (4, 2))
        B = rng.normal(0.0, 40.0, 2)
        alpha, beta, kappa = plan_coefficients(t1, t2, v0, A, B)
        for k in range(len(A)):
            a = meg_accel(np.zeros(3), np.r_[U, v0], np.r_[1.0, A[k]], np.r_[2.0, B], t1, t2)
            np.testing.assert_allclose(alpha[k], a[1:], rtol=1e-9, atol=1e-12, err_msg="α")
        p, _ = _lateral(np.array([t1, t1 + t2]), t1, t2, v0, A, alpha, beta, kappa)
        np.testing.assert_allclose(p[:, 0], A, atol=1e-7, err_msg="position at t1")
        np.testing.assert_allclose(p[:, 1], np.broadcast_to(B, A.shape), atol=1e-7,
                                   err_msg="position at t1 + t2")  # fmt: skip
        # acceleration continuous at t1 and zero at the end (free final velocity)
        np.testing.assert_allclose(alpha + beta * t1, kappa * t2, atol=1e-9)
        # velocity continuous at t1: the two segments' formulas agree there
        eps = 1e-9
        _, w2 = _lateral(np.array([t1 - eps, t1 + eps]), t1, t2, v0, A, alpha, beta, kappa)
        np.testing.assert_allclose(w2[:, 0], w2[:, 1], atol=1e-5, err_msg="velocity at t1")


def test_the_plan_is_the_least_effort_path_of_a_discretised_double_integrator():
    """min Σ a_k² h over n piecewise-constant steps, subject to the aiming point at t1
    and the waypoint at t1 + t2: the minimum-norm solution of two linear constraints."""
    t1, t2, n = 6.0, 9.0, 3000
    v0, A, B = np.array([1.2]), np.array([[25.0]]), np.array([-4.0])
    h = (t1 + t2) / n
    tk = (np.arange(n) + 0.5) * h

    def row(T: float) -> np.ndarray:  # position at T of a unit acceleration in step k
        return np.clip(T - tk, 0.0, None) * h  # (exact for the midpoint rule in the limit)

    C = np.stack([row(t1), row(t1 + t2)])
    rhs = np.array([A[0, 0] - v0[0] * t1, B[0] - v0[0] * (t1 + t2)])
    a = C.T @ np.linalg.solve(C @ C.T, rhs)
    alpha, beta, kappa = plan_coefficients(t1, t2, v0, A, B)
    plan = np.where(tk <= t1, alpha[0, 0] + beta[0, 0] * tk, kappa[0, 0] * (t1 + t2 - tk))
    effort_plan = float(np.sum(plan**2) * h)
    effort_num = float(np.sum(a**2) * h)
    assert effort_plan == pytest.approx(effort_num, rel=2e-3), "effort"
    assert float(np.max(np.abs(plan - a))) < 2e-3 * float(np.max(np.abs(a))), "profile"


def _fly_with_perfect_tracks(cfg: AvoiderConfig, obstacles, wp, start, t_end: float = 40.0):
    """Point mass at 30 Hz (a held per frame), the avoider given every obstacle's true
    relative position each frame. Returns the smallest distance (m) to each obstacle."""
    av = Avoider(cfg, CAM)
    pos, vel = np.asarray(start, float), np.array([U, 0.0, 0.0])
    obstacles = [np.asarray(o, float) for o in obstacles]
    best = [np.inf] * len(obstacles)
    dt, t = 1.0 / 30.0, 0.0
    while t < t_end and pos[0] < wp[0]:
        inject(av, [o - pos for o in obstacles])
        a = av.step(_own(t, pos, vel), [], wp).accel_cmd_ned_m_s2
        for _ in range(10):
            h = dt / 10
            pos = pos + vel * h + 0.5 * a * h * h
            vel = vel + a * h
            gaps = [float(np.linalg.norm(o - pos)) for o in obstacles]
            best = [min(b, g) for b, g in zip(best, gaps, strict=True)]
        t += dt
    return best


def test_the_aim_clears_a_neighbour_that_the_papers_tangent_point_leads_into():
    """Two spheres 63 m apart (less than 2(d + margin)): the paper's nearer tangent point
    of the first leads into the second."""
    start = np.array([200.0, 0.0, -400.0]) * FT
    obstacles = [np.array([900.0, -70.0, -400.0]) * FT, np.array([1000.0, 110.0, -420.0]) * FT]
    wp = np.array([1800.0, 0.0, -400.0]) * FT
    cfg = AvoiderConfig()
    d = cfg.d_m
    seps = _fly_with_perfect_tracks(cfg, obstacles, wp, start)
    assert min(seps) >= d, f"aim_search: closest {min(seps) / FT:.1f} ft"
    paper = _fly_with_perfect_tracks(AvoiderConfig(**PAPER_RULE), obstacles, wp, start)
    assert min(paper) < d, f"the paper's rule should break d here: {min(paper) / FT:.1f} ft"


#: layout_0009 of `layouts random --seed 1`: five spheres, four within 130 ft of one
#: another across the path; the paper's rule (and the earlier cluster_merge) broke d
LAYOUT_0009_FT = (
    (795.1, 89.6, -450.9),
    (872.5, -31.7, -479.6),
    (901.6, -88.0, -400.2),
    (900.5, 75.1, -360.5),
    (1153.6, -71.0, -394.8),
)


def test_a_random_layout_is_flown_clean_through_the_camera_and_not_without_the_search():
    """The same layout flown in process: ideal camera with 1 px noise, EKF tracks from
    r0 = 600 ft, the paper's 0.12 s latency. Before aim_search: 31.3 ft."""
    cfg = AvoiderConfig(r0_guess_m=600.0 * FT, sigma_r_m=300.0 * FT, sigma_px=2.0,
                        sigma_X=0.03, accel_limit_m_s2=4.0)  # fmt: skip
    res = fly_paper(seed=1, config=cfg, obstacles_ft=LAYOUT_0009_FT, latency_s=0.12)
    seps = [o["min_separation_ft"] for o in res.metrics["obstacles"]]
    assert min(seps) >= 100.0, seps
    assert res.metrics["waypoint_miss_ft"] < 1.0, res.metrics["waypoint_miss_ft"]
    old = fly_paper(
        seed=1, config=dataclasses.replace(cfg, aim_search=False), obstacles_ft=LAYOUT_0009_FT,
        latency_s=0.12,
    )  # fmt: skip
    assert min(o["min_separation_ft"] for o in old.metrics["obstacles"]) < 100.0


def test_the_side_is_kept_while_the_estimate_crosses_the_line_of_flight():
    av = Avoider(AvoiderConfig(T_s=20.0), CAM)
    V, wp = np.array([U, 0.0, 0.0]), np.array([490.0, 0.0, 0.0])
    sides = []
    for k, y in enumerate((2.0, -2.0, 2.0, -2.0, 3.0, -3.0)):
        o = _own(k / 30.0, V * k / 30.0, V)
        inject(av, [[60.0, y, 0.0]])
        step = av.step(o, [], wp)
        assert step.critical_track_id == 0
        sides.append(float(np.sign(step.aiming_point_ned_m[1] - o.position_ned_m[1])))
    assert len(set(sides)) == 1, f"the side flipped: {sides}"


def test_a_climb_the_vertical_limits_cannot_fly_is_not_planned():
    """A sphere 7 m below the path, 1.5 m right, 110 m ahead: the paper's tangent point is
    nearly straight up, ~30 m within the time-to-go; the plan keeps its vertical speed
    within the autopilot's limits (3 m/s up, 1.5 m/s down)."""
    cfg = AvoiderConfig()
    X = np.array([110.0, 1.5, 7.0])
    V = np.array([U, 0.0, 0.0])
    wp = np.array([490.0, 0.0, 0.0])
    plan = search_aim(X, np.zeros((0, 3)), V, wp, 490.0 / U, cfg.d_eff_m, cfg.accel_limit_m_s2,
                      cfg.climb_rate_max_m_s, cfg.descent_rate_max_m_s)  # fmt: skip
    assert plan is not None and plan.clear and plan.flyable
    t = np.linspace(0.0, plan.t1_s + plan.t2_s, 200)
    A = plan.aim_rel_m[None, 1:]
    al, be, ka = plan_coefficients(plan.t1_s, plan.t2_s, V[1:], A, wp[1:])
    _, w = _lateral(t, plan.t1_s, plan.t2_s, V[1:], A, al, be, ka)
    vz = w[0, :, 1]
    assert -vz.min() <= VERTICAL_RATE_FRACTION * cfg.climb_rate_max_m_s + 0.05, "climb"
    assert vz.max() <= VERTICAL_RATE_FRACTION * cfg.descent_rate_max_m_s + 0.05, "descent"
    # the paper's (20): the nearer tangent point, nearly straight up
    aim = collision_cone(X, V, cfg.d_eff_m).aim_rel
    climb = -float(aim[2]) / (float(aim[0]) / U)
    assert climb > VERTICAL_RATE_FRACTION * cfg.climb_rate_max_m_s, f"(20): {climb:.2f} m/s up"


def test_the_plan_through_the_aim_clears_every_sphere():
    """The chosen plan, sampled finely and independently of the search's own samples,
    keeps (1 - CLEARANCE_TOL)·D from the critical sphere and its neighbours."""
    D = AvoiderConfig().d_eff_m
    X = np.array([150.0, 5.0, 3.0])
    others = np.array([[170.0, -20.0, 0.0], [180.0, 30.0, -5.0]])
    V, wp = np.array([U, 0.5, 0.1]), np.array([480.0, 0.0, 0.0])
    plan = search_aim(X, others, V, wp, 480.0 / U, D, 4.0, 4.0, 3.0)
    assert plan is not None and plan.clear
    t = np.linspace(0.0, plan.t1_s + plan.t2_s, 4000)
    A = plan.aim_rel_m[None, 1:]
    p, _ = _lateral(t, plan.t1_s, plan.t2_s, V[1:], A,
                    *plan_coefficients(plan.t1_s, plan.t2_s, V[1:], A, wp[1:]))  # fmt: skip
    path = np.column_stack([U * t, p[0]])
    for c in np.vstack([X, others]):
        gap = float(np.linalg.norm(path - c, axis=1).min())
        assert gap >= (1.0 - CLEARANCE_TOL) * D - 0.05, f"{gap:.2f} m from {c}"


def test_the_critical_obstacle_is_the_first_along_the_leg_and_is_released_when_clear():
    av = Avoider(AvoiderConfig(), CAM)
    V = np.array([U, 0.0, 0.0])
    wp = np.array([490.0, 0.0, 0.0])
    inject(av, [[55.0, 3.0, 0.0], [40.0, -4.0, 1.0], [300.0, 0.0, 0.0]])
    out = av.step(_own(0.0, np.zeros(3), V), [], wp)
    assert out.critical_track_id == 1 and out.mode == "meg"
    # the direct plan to the waypoint clears a track far aside: not critical
    assert direct_clearance_m(np.array([[100.0, 80.0, 0.0]]), V, wp, 490.0 / U, 33.5) > 0
    av2 = Avoider(AvoiderConfig(), CAM)
    inject(av2, [[60.0, 0.5, 0.0]])
    assert av2.step(_own(0.0, np.zeros(3), V), [], wp).critical_track_id == 0
    inject(av2, [[59.5, 90.0, 0.0]])  # the estimate moved far aside: released
    assert av2.step(_own(1 / 30, V / 30, V), [], wp).critical_track_id is None


def test_a_later_obstacle_beyond_the_cluster_window_decides_the_side():
    """An obstacle dead ahead, and a second one 135 m (4 D) further on, 25 m to one side:
    the plan passes the first on the other side, so that the way on to the waypoint is
    clear (FAR_WINDOW_D); with no second obstacle the defined side (right) is taken."""
    D = AvoiderConfig().d_eff_m
    X, V, wp = np.array([120.0, 0.0, 0.0]), np.array([U, 0.0, 0.0]), np.array([330.0, 0.0, 0.0])

    def side(others) -> float:
        plan = search_aim(X, np.array(others).reshape(-1, 3), V, wp, 330.0 / U, D, 4.0, 4.0, 3.0)
        assert plan is not None and plan.clear and plan.flyable
        return float(np.sign(plan.aim_rel_m[1]))

    assert side([]) == 1.0
    assert side([[255.0, 25.0, 0.0]]) == -1.0, "a later obstacle on the right: pass left"
    assert side([[255.0, -25.0, 0.0]]) == 1.0, "a later obstacle on the left: pass right"
