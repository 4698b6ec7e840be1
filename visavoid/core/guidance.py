"""Guidance (paper Sec. V): PN to the waypoint (25), exact minimum-effort guidance through
an aiming point (DESIGN errata 1), lateral acceleration limit (errata 5).

Vectors in F_L (NED, m, m/s, m/s²). As in the paper a_x = 0: the north speed is held and
only the east (y) and down (z) accelerations are commanded; times are relative to t_k.
"""

from __future__ import annotations

import math

import numpy as np


def pn_accel(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    target_ned_m: np.ndarray,
    t_go_s: float,
) -> np.ndarray:
    """Eq. (25): a = 3·(Δ/t² - v/t) on the y, z axes, with Δ = target - position, t = t_go_s > 0.

    The minimiser of ½∫|a|² dt that reaches target's y, z at t_go with a_x = 0. Returns (3,).
    """
    t = float(t_go_s)
    out = np.zeros(3)
    out[1:] = 3.0 * ((target_ned_m[1:] - position_ned_m[1:]) / (t * t) - velocity_ned_m_s[1:] / t)
    return out


def meg_accel(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    aiming_point_ned_m: np.ndarray,
    waypoint_ned_m: np.ndarray,
    t1_s: float,
    t2_s: float,
) -> np.ndarray:
    """Exact minimum-effort guidance (DESIGN errata 1): the minimiser of (23) subject to
    passing the aiming point's y, z after t1 = t_go - t_k (26) and the waypoint's y, z a
    further t2 = t_f - t_go later (3). Per axis, y1 = aim - pos, y2 = wp - pos, v0 = vel:

        a = 6/(3·t1 + 4·t2) · [ (t1+t2)(t1+2·t2)/(t1²·t2)·y1 - y2/t2 - 2(t1+t2)/t1·v0 ]

    t1, t2 > 0 (s). Returns (3,) with a_x = 0. Tends to PN towards the aiming point as t2 → ∞.
    """
    t1, t2 = float(t1_s), float(t2_s)
    y1 = aiming_point_ned_m[1:] - position_ned_m[1:]
    y2 = waypoint_ned_m[1:] - position_ned_m[1:]
    v0 = velocity_ned_m_s[1:]
    k = 6.0 / (3.0 * t1 + 4.0 * t2)
    out = np.zeros(3)
    out[1:] = k * (
        (t1 + t2) * (t1 + 2.0 * t2) / (t1 * t1 * t2) * y1 - y2 / t2 - 2.0 * (t1 + t2) / t1 * v0
    )
    return out


def meg_accel_printed_eq27(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    aiming_point_ned_m: np.ndarray,
    waypoint_ned_m: np.ndarray,
    t1_s: float,
    t2_s: float,
) -> np.ndarray:
    """Eq. (27) exactly as printed in the paper (PN (25) to the waypoint plus a correction).

    Kept only so a test can show it is NOT the minimiser (DESIGN errata 1); never flown.
    """
    t1, t2 = float(t1_s), float(t2_s)
    a_star = pn_accel(position_ned_m, velocity_ned_m_s, waypoint_ned_m, t1 + t2)
    out = np.zeros(3)
    out[1:] = (3.0 / (3.0 * t1 + 4.0 * t2)) * (
        3.0 / t1 * (aiming_point_ned_m[1:] - position_ned_m[1:])
        - 2.0 / t2 * (waypoint_ned_m[1:] - aiming_point_ned_m[1:])
        - velocity_ned_m_s[1:]
    )
    return a_star + out


def limit_lateral(accel_ned_m_s2: np.ndarray, limit_m_s2: float) -> tuple[np.ndarray, bool]:
    """Scale the (y, z) part of a (3,) command so its norm is <= limit_m_s2, keeping its
    direction (errata 5). Returns (command, saturated)."""
    ay, az = float(accel_ned_m_s2[1]), float(accel_ned_m_s2[2])
    n = math.hypot(ay, az)
    if n <= limit_m_s2:
        return accel_ned_m_s2, False
    out = np.zeros(3)
    out[0] = accel_ned_m_s2[0]
    out[1] = ay * limit_m_s2 / n
    out[2] = az * limit_m_s2 / n
    return out, True


def escape_accel(
    rel_obstacle_ned_m: np.ndarray, limit_m_s2: float, depth_m: float, band_m: float
) -> np.ndarray:
    """Inside the safety sphere (errata 4): lateral acceleration away from the obstacle.

    rel_obstacle_ned_m (3,) = X_obs - X_v; depth_m = d - |X| >= 0, how far inside;
    the magnitude is limit · min(1, depth/band): full limit once band_m deep, gentle when
    merely grazing the boundary (an estimate a few cm inside the margin sphere should not
    throw a full-authority manoeuvre). Direction = -(y, z) of the relative position; if
    the obstacle is exactly ahead (zero lateral part), escape east (right of northward flight).
    """
    mag = limit_m_s2 * min(1.0, max(0.0, depth_m) / band_m) if band_m > 0 else limit_m_s2
    ly, lz = -float(rel_obstacle_ned_m[1]), -float(rel_obstacle_ned_m[2])
    n = math.hypot(ly, lz)
    out = np.zeros(3)
    if n < 1e-9:
        out[1] = mag
    else:
        out[1] = mag * ly / n
        out[2] = mag * lz / n
    return out


def return_speed_m_s(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    waypoint_ned_m: np.ndarray,
    accel_m_s2: float,
    speed_max_m_s: float,
    speed_min_m_s: float,
    vz_limits_m_s: tuple[float, float] | None = None,
) -> float:
    """The fastest along-leg speed U (m/s) in [speed_min, speed_max] at which PN to the
    waypoint (25), flown over t = (waypoint x - x)/U, starts at no more than accel_m_s2 of
    lateral acceleration: the smallest t >= (waypoint x - x)/speed_max with
    |3·(Δ - v·t)|/t² <= accel_m_s2 (Δ, v the y, z of waypoint - position and of the
    velocity, F_L), searched on a 2 % grid of t. PN's command falls linearly to zero
    from that start, so it is the return's peak. speed_max if the waypoint is not ahead;
    speed_min if no speed in the range suffices. Not in the paper (a_x = 0 there): a
    return from far aside late in a leg cannot be flown in the time the cruise speed
    leaves (moving obstacles, issue 21).

    vz_limits_m_s: (up, down) vertical speed limits (m/s, both > 0): PN's return must
    also end within them. Flown over t it ends at v_z = 1.5·Δz/t − 0.5·v_z0, its
    fastest, so a return from far above or below late in a leg would otherwise be held
    to the autopilot's vertical limit and cross the waypoint off it."""
    x_left = float(waypoint_ned_m[0]) - float(position_ned_m[0])
    if x_left <= 0.0 or speed_max_m_s <= 0.0:
        return float(speed_max_m_s)
    d = np.asarray(waypoint_ned_m[1:], dtype=float) - np.asarray(position_ned_m[1:], dtype=float)
    v = np.asarray(velocity_ned_m_s[1:], dtype=float)
    t, t_max = x_left / speed_max_m_s, x_left / max(speed_min_m_s, 1e-3)
    up, down = vz_limits_m_s if vz_limits_m_s is not None else (math.inf, math.inf)
    while t < t_max:
        vz_end = 1.5 * float(d[1]) / t - 0.5 * float(v[1])
        if 3.0 * float(np.linalg.norm(d - v * t)) <= accel_m_s2 * t * t and -up <= vz_end <= down:
            return x_left / t
        t *= 1.02
    return float(speed_min_m_s)
