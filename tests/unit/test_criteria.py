"""Collision cone (15)-(20), time-to-go (21), gate (22), degenerate cases (errata 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visavoid.core.criteria import assess, collision_cone, ray_enters_sphere


def paper_u(X, V, d):
    """Eq. (16) exactly as printed."""
    r2 = X @ X
    c = math.sqrt((r2 - d * d) / (r2 * (V @ V) - (X @ V) ** 2))
    u1 = -(1.0 / r2) * (c * (X @ V) + d) * X + c * V
    u2 = (1.0 / r2) * (c * (X @ V) - d) * X - c * V
    return u1, u2, c


def paper_ab(X, V, d, c):
    """Eq. (18) exactly as printed."""
    k = (X @ V) / (X @ X - d * d)
    return 0.5 * (k + 1.0 / (c * d)), 0.5 * (k - 1.0 / (c * d))


def random_case(rng):
    d = rng.uniform(5.0, 50.0)
    X = rng.normal(size=3)
    X *= rng.uniform(1.05 * d, 20.0 * d) / np.linalg.norm(X)
    V = rng.normal(size=3) * rng.uniform(0.5, 30.0)
    return X, V, d


def test_tangent_vectors_match_the_paper_and_are_tangent():
    rng = np.random.default_rng(1)
    for _ in range(500):
        X, V, d = random_case(rng)
        cone = collision_cone(X, V, d)
        assert cone.kind == "regular"
        u1, u2, c = paper_u(X, V, d)
        np.testing.assert_allclose(cone.u1, u1, atol=1e-9)
        np.testing.assert_allclose(cone.u2, u2, atol=1e-9)
        for u, p in ((cone.u1, cone.p1), (cone.u2, cone.p2)):
            assert abs(np.linalg.norm(u) - 1.0) < 1e-12  # unit
            assert abs(X @ u + d) < 1e-9 * np.linalg.norm(X)  # tangent: X·u = -d
            np.testing.assert_allclose(p, X + d * u)  # (15)
            assert abs(p @ u) < 1e-9 * np.linalg.norm(X)  # p ⟂ radius at the tangent point
        a, b = paper_ab(X, V, d, c)
        assert cone.a == pytest.approx(a, rel=1e-9, abs=1e-12)
        assert cone.b == pytest.approx(b, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(a * cone.p1 + b * cone.p2, V, atol=1e-9 * np.linalg.norm(V))


def test_cone_criterion_agrees_with_brute_force_on_10000_cases():
    rng = np.random.default_rng(2024)
    agree = inside = 0
    for _ in range(10_000):
        X, V, d = random_case(rng)
        if rng.random() < 0.5:  # aim roughly at it, so both outcomes are common
            V = np.linalg.norm(V) * (
                X / np.linalg.norm(X) + rng.uniform(0, 0.3) * rng.normal(size=3)
            )
        # keep away from the exact boundary where both sides are a rounding decision
        t = (X @ V) / (V @ V)
        miss = np.linalg.norm(X - t * V)
        if abs(miss - d) < 1e-9 * d:
            continue
        cone = collision_cone(X, V, d)
        expect = ray_enters_sphere(X, V, d)
        assert cone.in_cone == expect, (X, V, d)
        agree += 1
        inside += expect
    assert agree > 9_990 and 1_500 < inside < 8_500  # both outcomes well represented


def test_aiming_point_is_the_nearer_tangent_point():
    X, V, d = np.array([100.0, 10.0, 0.0]), np.array([15.0, 0.0, 0.0]), 30.0
    cone = collision_cone(X, V, d)
    assert cone.in_cone and cone.a > cone.b > 0
    # V leans to the west of X, so the nearer tangent point is on the west side (eq. 20: p2 if a<b)
    np.testing.assert_array_equal(cone.aim_rel, cone.p1)
    assert cone.aim_rel[1] < X[1]


def test_degenerate_parallel_passes_on_the_right():
    X, V, d = np.array([200.0, 0.0, 0.0]), np.array([15.0, 0.0, 0.0]), 30.0
    cone = collision_cone(X, V, d)
    assert cone.kind == "parallel" and cone.in_cone
    assert np.isfinite(np.r_[cone.u1, cone.u2, cone.p1, cone.p2, cone.a, cone.b]).all()
    for u in (cone.u1, cone.u2):
        assert abs(np.linalg.norm(u) - 1) < 1e-12 and abs(X @ u + d) < 1e-9
    assert cone.a == pytest.approx(cone.b)
    np.testing.assert_allclose(cone.a * cone.p1 + cone.b * cone.p2, V, atol=1e-9)
    assert cone.aim_rel[1] > 0 and abs(cone.aim_rel[2]) < 1e-12  # right of the velocity, level
    # flying away from it: parallel but not in the cone
    assert not collision_cone(X, -V, d).in_cone
    # through assess: critical when the gate holds
    c = assess(X, np.zeros(3), V, d, T_s=20.0, t_f_rel_s=100.0)
    assert c.critical and c.t_go_rel_s == pytest.approx(cone.aim_rel[0] / 15.0)


def test_degenerate_inside_is_critical_and_aims_at_the_nearest_exit():
    d = 30.0
    X, V = np.array([10.0, 5.0, -2.0]), np.array([15.0, 0.0, 0.0])
    c = assess(X, np.array([1.0, 2.0, 3.0]), V, d, T_s=4.0, t_f_rel_s=100.0)
    assert c.cone.kind == "inside" and c.critical and c.t_go_rel_s == 0.0
    exit_point = c.aiming_point_ned_m - np.array([1.0, 2.0, 3.0])  # relative to vehicle
    assert np.linalg.norm(exit_point - X) == pytest.approx(d)  # on the sphere
    assert np.linalg.norm(exit_point) == pytest.approx(d - np.linalg.norm(X))  # nearest
    # even when flying away or with a tiny T it stays critical
    assert assess(X, np.zeros(3), -V, d, T_s=1e-3, t_f_rel_s=1.0).critical


def test_gate_22():
    X, V, d = np.array([100.0, 10.0, 0.0]), np.array([15.0, 0.0, 0.0]), 30.0
    c = assess(X, np.zeros(3), V, d, T_s=10.0, t_f_rel_s=100.0)
    t_go = c.cone.aim_rel[0] / 15.0  # eq. (21) relative to t_k
    assert c.critical and c.t_go_rel_s == pytest.approx(t_go)
    assert not assess(X, np.zeros(3), V, d, T_s=0.9 * t_go, t_f_rel_s=100.0).critical  # T
    assert not assess(X, np.zeros(3), V, d, T_s=10.0, t_f_rel_s=0.9 * t_go).critical  # t_f
    assert not assess(X, np.zeros(3), V, d, 10.0, 100.0, t_min_s=1.1 * t_go).critical  # hand-over
    # no north speed: time-to-go undefined -> not critical, and no NaN
    c = assess(X, np.zeros(3), np.array([0.0, 0.0, 2.0]), d, 10.0, 100.0)
    assert not c.critical and np.isfinite(c.aiming_point_ned_m).all()
    # hovering
    c = assess(X, np.zeros(3), np.zeros(3), d, 10.0, 100.0)
    assert c.cone.kind == "no_speed" and not c.critical


def test_nearly_dead_ahead_uses_the_defined_side():
    """0.3° above the velocity: the paper's nearer tangent is below, the side the velocity
    leans to (at 0.3°, estimation noise decides that);
    within dead_ahead_rad the degenerate answer is used: level, on the right."""
    V, d = np.array([15.0, 0.0, 0.0]), 30.0
    X = 150.0 * np.array([1.0, 0.0, -np.tan(np.radians(0.3))])
    paper = assess(X, np.zeros(3), V, d, T_s=20.0, t_f_rel_s=100.0)
    assert paper.critical and paper.cone.kind == "regular" and paper.cone.aim_rel[2] > 20.0
    defined = assess(X, np.zeros(3), V, d, 20.0, 100.0, dead_ahead_rad=np.radians(1.0))
    assert defined.critical and defined.cone.kind == "parallel"
    assert defined.cone.aim_rel[1] > 20.0  # right of the velocity
    # tangent to the sphere around the estimate, in the horizontal plane through X
    np.testing.assert_allclose(np.linalg.norm(defined.cone.aim_rel - X), d, rtol=1e-12)
    assert abs(defined.cone.aim_rel[2] - X[2] * (defined.cone.aim_rel[0] / X[0])) < 1e-9
    # 3° off is not "dead ahead": the nearer side stands
    X3 = 150.0 * np.array([1.0, 0.0, -np.tan(np.radians(3.0))])
    c3 = assess(X3, np.zeros(3), V, d, 20.0, 100.0, dead_ahead_rad=np.radians(1.0))
    assert c3.cone.kind == "regular" and c3.cone.aim_rel[2] > 20.0
