"""Guidance: PN (25), exact minimum-effort law (DESIGN errata 1), the printed (27), limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visavoid.core.guidance import (
    escape_accel,
    limit_lateral,
    meg_accel,
    meg_accel_printed_eq27,
    pn_accel,
)

N_FIRST = 2000  # segments before the first constraint time


def least_effort_first_accel(v0: float, constraints: list[tuple[float, float]]) -> float:
    """Direct numerical solution of min ½∫a² dt for ÿ = a, y(0) = 0, ẏ(0) = v0, with
    position constraints y(t_i) = y_i: a piecewise-constant on a fine grid, minimum-norm
    solution of the linear constraints. Returns the first segment's acceleration."""
    t_first = constraints[0][0]
    h = t_first / N_FIRST
    n = round(constraints[-1][0] / h)
    tk = np.arange(n) * h
    A, b = [], []
    for t_i, y_i in constraints:
        m = round(t_i / h)
        row = np.zeros(n)
        row[:m] = h * (m * h - tk[:m] - h / 2)  # effect of a_k on y(t_m)
        A.append(row)
        b.append(y_i - v0 * m * h)
    A = np.array(A)
    a = A.T @ np.linalg.solve(A @ A.T, np.array(b))
    # a(t) is piecewise linear; the first segment's value is a(h/2): extrapolate to t=0
    return float(a[0] - 0.5 * (a[1] - a[0]))


def random_geometry(rng):
    pos = rng.normal(size=3) * 20
    vel = np.r_[15.0, rng.normal(size=2) * 3]
    aim = pos + np.r_[0.0, rng.normal(size=2) * 30]
    wp = pos + np.r_[0.0, rng.normal(size=2) * 30]
    # t1 and t2 on the grid of the discretised solver
    t1 = rng.uniform(0.5, 5.0)
    h = t1 / N_FIRST
    t2 = round(rng.uniform(0.5, 10.0) / h) * h
    return pos, vel, aim, wp, t1, t2


def test_meg_equals_discretised_least_effort_solution():
    rng = np.random.default_rng(7)
    for _ in range(25):
        pos, vel, aim, wp, t1, t2 = random_geometry(rng)
        a = meg_accel(pos, vel, aim, wp, t1, t2)
        assert a[0] == 0.0  # a_x = 0
        for ax in (1, 2):
            ref = least_effort_first_accel(
                vel[ax], [(t1, aim[ax] - pos[ax]), (t1 + t2, wp[ax] - pos[ax])]
            )
            assert a[ax] == pytest.approx(ref, rel=0.01, abs=1e-3 * (abs(ref) + 1e-3)), (ax, t1, t2)


def test_printed_eq27_is_not_the_minimiser():
    rng = np.random.default_rng(8)
    rel_err = []
    for _ in range(25):
        pos, vel, aim, wp, t1, t2 = random_geometry(rng)
        printed = meg_accel_printed_eq27(pos, vel, aim, wp, t1, t2)
        exact = meg_accel(pos, vel, aim, wp, t1, t2)
        rel_err.append(np.linalg.norm(printed - exact) / np.linalg.norm(exact))
    # typically off by tens of percent or more, never within the 1% that the exact law meets
    assert np.median(rel_err) > 0.2 and min(rel_err) > 0.01


def test_meg_tends_to_pn_towards_the_aiming_point_as_t2_grows():
    rng = np.random.default_rng(9)
    pos, vel, aim, wp, t1, _ = random_geometry(rng)
    pn = pn_accel(pos, vel, aim, t1)
    errs = [np.linalg.norm(meg_accel(pos, vel, aim, wp, t1, t2) - pn) for t2 in (1e2, 1e4, 1e6)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-4 * np.linalg.norm(pn)


def test_pn_equals_its_closed_form_and_the_least_effort_solution():
    rng = np.random.default_rng(10)
    for _ in range(10):
        pos, vel, _, wp, t_f, _ = random_geometry(rng)
        a = pn_accel(pos, vel, wp, t_f)
        closed = 3.0 * ((wp - pos) / t_f**2 - vel / t_f)
        np.testing.assert_allclose(a[1:], closed[1:], rtol=1e-12)
        assert a[0] == 0.0
        for ax in (1, 2):
            ref = least_effort_first_accel(vel[ax], [(t_f, wp[ax] - pos[ax])])
            assert a[ax] == pytest.approx(ref, rel=0.01, abs=1e-6)


def test_lateral_limit_keeps_direction_and_bounds_norm():
    a, sat = limit_lateral(np.array([0.0, 30.0, -40.0]), 5.0)
    assert sat and np.hypot(a[1], a[2]) == pytest.approx(5.0)
    np.testing.assert_allclose(a[1:] / 5.0, [0.6, -0.8])
    b, sat = limit_lateral(np.array([0.0, 1.0, 1.0]), 5.0)
    assert not sat and np.allclose(b, [0.0, 1.0, 1.0])


def test_escape_points_away_from_the_obstacle_scaled_by_depth():
    a = escape_accel(np.array([5.0, 3.0, -4.0]), 4.0, depth_m=5.0, band_m=3.0)  # east, above
    np.testing.assert_allclose(a, [0.0, -4.0 * 0.6, 4.0 * 0.8])  # full limit: west and down
    half = escape_accel(np.array([5.0, 3.0, -4.0]), 4.0, depth_m=1.5, band_m=3.0)
    np.testing.assert_allclose(half, 0.5 * a)  # grazing the boundary: gentle
    np.testing.assert_allclose(escape_accel(np.array([5.0, 0, 0]), 4.0, 3.0, 3.0), [0, 4.0, 0])


def test_return_speed_is_the_fastest_at_which_pn_needs_at_most_the_acceleration():
    # oracle: with no lateral velocity PN starts at 3·|Δ|/t², so the time needed is
    # sqrt(3·|Δ|/a) and the speed x_left / that; the search is on a 2 % grid of t
    from visavoid.core.guidance import return_speed_m_s

    pos, wp = np.zeros(3), np.array([100.0, 60.0, -20.0])
    a = 2.4
    u = return_speed_m_s(pos, np.array([15.0, 0.0, 0.0]), wp, a, 15.24, 3.81)
    u_exact = 100.0 / math.sqrt(3.0 * math.hypot(60.0, 20.0) / a)
    assert u_exact / 1.02 <= u <= u_exact, f"speed {u:.3f} m/s, exact {u_exact:.3f} m/s"
    t = 100.0 / u
    assert 3.0 * math.hypot(60.0, 20.0) / t**2 <= a + 1e-12, "PN at that speed exceeds a"
    # near the route, or with the lateral velocity already carrying it home: the cruise
    assert return_speed_m_s(pos, np.array([15.0, 0.0, 0.0]), np.array([500.0, 1.0, 0.0]),
                            a, 15.24, 3.81) == 15.24  # fmt: skip
    home = np.array([15.0, 60.0 / (100.0 / 15.24), -20.0 / (100.0 / 15.24)])
    assert return_speed_m_s(pos, home, wp, a, 15.24, 3.81) == 15.24
    # nothing in range suffices: the floor; the waypoint behind: the cruise
    assert return_speed_m_s(pos, np.zeros(3), np.array([5.0, 200.0, 0.0]), a, 15.24, 3.81) == 3.81
    assert return_speed_m_s(pos, np.zeros(3), np.array([-5.0, 50.0, 0.0]), a, 15.24, 3.81) == 15.24


def test_return_speed_keeps_pn_within_the_vertical_limits_when_asked():
    # oracle: PN (25) flown from the start over t, integrated numerically, ends at its
    # fastest vertical speed; the speed returned lets it end within the limit, 2 % more
    # would not. Layout 0191 under noisy_nav: 25 m above the waypoint, still climbing
    # at 3 m/s, 198 m to go: at the cruise speed PN ends sinking at 4.4 m/s
    from visavoid.core.guidance import pn_accel, return_speed_m_s

    pos, wp = np.zeros(3), np.array([198.0, 0.0, 25.0])  # NED: the waypoint is below
    vel = np.array([15.24, 0.0, -3.0])
    limits = (4.0, 3.0)  # up, down (m/s)

    def vz_end(speed: float) -> float:
        t_go, dt = (wp[0] - pos[0]) / speed, 1e-3
        p, v = pos.copy(), vel.copy()
        v[0] = speed
        for k in range(round(t_go / dt) - 1):
            v = v + pn_accel(p, v, wp, t_go - k * dt) * dt
            p = p + v * dt
        return float(v[2])

    assert return_speed_m_s(pos, vel, wp, math.inf, 15.24, 3.81) == 15.24  # not asked
    assert vz_end(15.24) > 4.0, vz_end(15.24)
    u = return_speed_m_s(pos, vel, wp, math.inf, 15.24, 3.81, vz_limits_m_s=limits)
    assert u < 15.24
    assert vz_end(u) <= limits[1] + 0.02, f"at {u:.2f} m/s PN ends sinking at {vz_end(u):.2f}"
    assert vz_end(u * 1.02) > limits[1] - 0.05, (
        "not the fastest: 2 % faster ends well within the limit too"
    )
    # climbing back up to a waypoint above: the up limit
    up = return_speed_m_s(pos, np.array([15.24, 0.0, 0.0]), np.array([100.0, 0.0, -40.0]),
                          math.inf, 15.24, 3.81, vz_limits_m_s=limits)  # fmt: skip
    assert 1.5 * 40.0 / (100.0 / up) <= limits[0] + 1e-9
