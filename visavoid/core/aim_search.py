"""Aiming points searched against every track (clutter; not in the paper).

The paper aims at the nearer tangent point of the most critical obstacle's cone (20) and
looks at no other obstacle. In clutter that point can lead into a neighbour, flip side
with the estimate from frame to frame, or ask for a climb the autopilot cannot fly. Here
the aiming point is chosen among candidates on rings around the critical obstacle, by
the path that minimum-effort guidance would fly through each:

* candidates: points abeam the obstacle's centre (same along-leg x), at distance ρ from
  it across the leg, ρ = RING_FACTORS · D (D = d + margin), in N_DIRECTIONS directions
  in the leg's y-z plane (0 = right, 90° = down);
* each candidate's plan is the exact MEG of :func:`visavoid.core.guidance.meg_accel` through
  the candidate and on to the waypoint: per lateral axis the acceleration is linear in
  time on [0, t1] and on [t1, t1 + t2], continuous at t1 and 0 at the end (free final
  velocity), so the whole path is known in closed form (:func:`plan_coefficients`);
* a plan is *clear* if, sampled around each nearby track's along-leg position, it stays
  at least (1 - CLEARANCE_TOL) · D from every track; *flyable* if its peak lateral
  acceleration is within the limit and its vertical speed within the autopilot's limits
  (with VERTICAL_RATE_FRACTION to spare for the vehicle's lag);
* of the clear and flyable plans the one of least effort ∫|a|² dt wins, vertical effort
  weighted by VERTICAL_EFFORT_WEIGHT (the vertical speed limits are far tighter than
  the lateral ones) and a change of side from the previous frame's choice penalised by
  SIDE_SWITCH_PENALTY (estimates of an obstacle near the line of flight move the
  nearer side from frame to frame).

Everything is relative to the vehicle, in the leg frame F_L (x along the leg, y right,
z down on a level leg), SI units. The vehicle holds its along-leg speed U (a_x = 0).

Moving obstacles (constant velocity W, not in the paper). An obstacle at X moving at W
is at X + W·τ after τ; the vehicle, at U·τ along the leg, draws level with it at
τ* = X_x / (U - W_x) (its *encounter*; τ* = X_x / U for a static one). The critical
obstacle's candidates stand beside its predicted position X + W·t1 at t1 = τ*, and
every plan is checked against each track's predicted position around its own encounter.
The plan through such a moving aiming point is still :func:`~visavoid.core.guidance.meg_accel`
through the point where it will be at t1: the constraint is on the vehicle's y, z at
the fixed time t1, whose value the obstacle's motion sets, so the static law is the
exact minimiser (tests check it against a discretised least-effort solution). With
W = 0 everything reduces to the static search exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: rings around the critical obstacle, in units of D = d + margin
RING_FACTORS = (1.0, 1.12, 1.3, 1.6, 2.0, 2.6, 3.4)
#: directions around each ring (in the leg's y-z plane)
N_DIRECTIONS = 12
#: a plan may dip this fraction of D inside a safety sphere (the path curves between
#: samples and around the aiming point; the margin in D absorbs it)
CLEARANCE_TOL = 0.03
#: samples of the path around each track's along-leg position, over ±SAMPLE_SPAN_D · D
N_SAMPLES = 9
SAMPLE_SPAN_D = 1.5
#: tracks up to this many D further along the leg than the critical one must be cleared
#: (a cluster's members are within 2 D of one another) ...
WINDOW_D = 3.0
#: ... and those up to FAR_WINDOW_D further that lie less than WAYPOINT_ROOM_D before the
#: waypoint should be: a plan that leads into one costs FAR_PENALTY times its effort. An
#: obstacle close before the waypoint leaves no room to pass it and come back to the
#: waypoint if the vehicle arrives on its wrong side (at 15 m/s, 4 D is 8.8 s: a return
#: from d + margin aside at 1.3 m/s²); one further back is avoided when it is critical.
FAR_WINDOW_D = 8.0
WAYPOINT_ROOM_D = 4.0
FAR_PENALTY = 4.0
#: a plan's vertical speed must stay within this fraction of the autopilot's limits
VERTICAL_RATE_FRACTION = 0.8
#: weight of the vertical axis in the effort
VERTICAL_EFFORT_WEIGHT = 3.0
#: cost factor for a candidate on the other side (more than 60° round the obstacle) of
#: the previous frame's choice
SIDE_SWITCH_PENALTY = 3.0
SIDE_SWITCH_COS = 0.5
#: with no clear plan, a change of side must gain this many D of clearance
SWITCH_CLEARANCE_D = 0.1
#: a tiny preference for the right, then level, so that symmetric cases are decided
RIGHT_BIAS = 1e-3
#: moving critical obstacle: cost factor for a candidate on the side it moves towards,
#: across the leg (pass behind a crossing intruder, not ahead of it), where it crosses
#: at more than BEHIND_MIN_SPEED_M_S
AHEAD_PENALTY = 3.0
BEHIND_MIN_SPEED_M_S = 1.0


_ANG = np.arange(N_DIRECTIONS) * (2.0 * math.pi / N_DIRECTIONS)
#: per candidate: its direction across the leg (y, z), its ring (units of D), the offset
_DIRS = np.repeat(np.stack([np.cos(_ANG), np.sin(_ANG)], axis=1), len(RING_FACTORS), axis=0)
_RING_ARRAY = np.asarray(RING_FACTORS)
_RINGS = np.tile(_RING_ARRAY, N_DIRECTIONS)
_OFFSETS = _RINGS[:, None] * _DIRS
_SPAN = np.linspace(-SAMPLE_SPAN_D, SAMPLE_SPAN_D, N_SAMPLES)
_UNIT17 = np.linspace(0.0, 1.0, 17)
_EFFORT_WEIGHTS = np.array([1.0, VERTICAL_EFFORT_WEIGHT])


@dataclass(frozen=True)
class AimPlan:
    """The chosen aiming point and the plan through it.

    aim_rel_m (3,): aiming point relative to the vehicle (m, F_L). t1_s: time to it,
    t2_s: from it to the waypoint (s). direction_yz (2,): unit offset of the aiming point
    from the obstacle across the leg (y, z). ring_m: its distance ρ from the obstacle's
    centre across the leg (m). effort: weighted ∫|a|² dt (m²/s³). peak_accel_m_s2:
    largest lateral acceleration of the plan. demand: the largest of the peak acceleration
    and the vertical speeds as fractions of their limits (flyable: <= 1). clearance_m:
    smallest sampled distance to a near track minus D (m; < 0 inside a safety sphere).
    clear, flyable: see the module docstring. n_candidates: how many were weighed.
    """

    aim_rel_m: np.ndarray
    t1_s: float
    t2_s: float
    direction_yz: np.ndarray
    ring_m: float
    effort: float
    peak_accel_m_s2: float
    demand: float
    clearance_m: float
    clear: bool
    flyable: bool
    n_candidates: int


def _plan_matrix(t1: float, t2: float) -> np.ndarray:
    """The plan's conditions on (α, β, κ): position at t1, a continuous at t1, position
    at t1 + t2 (see plan_coefficients)."""
    return np.array(
        [
            [0.5 * t1 * t1, t1**3 / 6.0, 0.0],
            [1.0, t1, -t2],
            [t1 * t2, 0.5 * t1 * t1 * t2, t2**3 / 3.0],
        ]
    )


def plan_coefficients(
    t1: float, t2: float, v0: np.ndarray, A: np.ndarray, B: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact two-point MEG plan per lateral axis, batched.

    t1, t2 > 0 (s); v0 (2,) lateral velocity now (m/s); A (N, 2) aiming points and B (2,)
    the waypoint, lateral, relative to the vehicle (m). On [0, t1] a(t) = α + β·t, on
    [t1, t1 + t2] a = κ·(t1 + t2 - t): position A at t1, B at t1 + t2, a continuous at
    t1. Returns α, β, κ, each (N, 2). α is :func:`visavoid.core.guidance.meg_accel`'s command.
    """
    Minv = np.linalg.inv(_plan_matrix(t1, t2))
    r1 = A - v0 * t1  # (N, 2)
    r3 = B - A - v0 * t2
    # coefficients = Minv @ [r1, 0, r3] per candidate and axis
    alpha = Minv[0, 0] * r1 + Minv[0, 2] * r3
    beta = Minv[1, 0] * r1 + Minv[1, 2] * r3
    kappa = Minv[2, 0] * r1 + Minv[2, 2] * r3
    return alpha, beta, kappa


def _lateral(
    t: np.ndarray,
    t1: float,
    t2: float,
    v0: np.ndarray,
    A: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray,
    kappa: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Plan positions and velocities at times t (S,) for N candidates: (N, S, 2) each."""
    t = np.asarray(t, dtype=float)[None, :, None]
    a_, b_, k_ = alpha[:, None, :], beta[:, None, :], kappa[:, None, :]
    v0_ = v0[None, None, :]
    p1 = v0_ * t + a_ * t * t / 2.0 + b_ * t**3 / 6.0
    w1 = v0_ + a_ * t + b_ * t * t / 2.0
    s = np.clip(t - t1, 0.0, t2)
    v1 = v0_ + a_ * t1 + b_ * t1 * t1 / 2.0
    p2 = A[:, None, :] + v1 * s + k_ * (t2 * s * s / 2.0 - s**3 / 6.0)
    w2 = v1 + k_ * (t2 * s - s * s / 2.0)
    first = t <= t1
    return np.where(first, p1, p2), np.where(first, w1, w2)


def search_aim(
    X_crit_m: np.ndarray,
    X_others_m: np.ndarray,
    velocity_m_s: np.ndarray,
    waypoint_rel_m: np.ndarray,
    t_f_rel_s: float,
    D_m: float,
    accel_limit_m_s2: float,
    climb_rate_max_m_s: float | None,
    descent_rate_max_m_s: float | None,
    previous_direction_yz: np.ndarray | None = None,
    W_crit_m_s: np.ndarray | None = None,
    W_others_m_s: np.ndarray | None = None,
) -> AimPlan | None:
    """The aiming point for the critical obstacle, weighed against every track.

    X_crit_m (3,): the critical obstacle relative to the vehicle (m, F_L); X_others_m
    (K, 3): the other tracks likewise; velocity_m_s (3,): the vehicle's, x > 0 (U);
    waypoint_rel_m (3,): the waypoint relative to the vehicle; t_f_rel_s: seconds to it;
    D_m: safety radius d + margin; accel_limit_m_s2: lateral limit; climb/descent rate
    limits (m/s, along -z / +z; None = unlimited); previous_direction_yz (2,): the side
    chosen at the previous frame for this obstacle, or None. W_crit_m_s (3,), W_others_m_s
    (K, 3): the obstacles' velocities (m/s, F_L; None = static). Returns None when no plan
    is defined (no along-leg speed or closing speed, the obstacle abeam or behind, or its
    encounter beyond the waypoint).
    """
    U = float(velocity_m_s[0])
    if U <= 1e-6:
        return None
    X_crit = np.asarray(X_crit_m, dtype=float)
    W_crit = np.zeros(3) if W_crit_m_s is None else np.asarray(W_crit_m_s, dtype=float)
    closing = U - float(W_crit[0])
    if closing <= 1e-6:
        return None
    t1 = float(X_crit[0]) / closing
    t2 = float(t_f_rel_s) - t1
    if not (t1 > 1e-3 and t2 > 1e-3):
        return None
    X_enc = X_crit + W_crit * t1  # where the critical obstacle will be at t1
    v0 = np.asarray(velocity_m_s[1:], dtype=float)
    B = np.asarray(waypoint_rel_m[1:], dtype=float)
    # the ring points, and on each ring the two at the vehicle's own height (level)
    Xz = float(X_enc[2])
    half = np.sqrt(np.maximum(_RING_ARRAY**2 - (Xz / D_m) ** 2, 0.0))
    level = np.concatenate([np.column_stack([half, np.full_like(half, -Xz / D_m)]),
                            np.column_stack([-half, np.full_like(half, -Xz / D_m)])])  # fmt: skip
    ok = np.concatenate([half > 0.0, half > 0.0])
    offsets = np.vstack([_OFFSETS, level[ok]])  # (N, 2), units of D
    rho = D_m * np.sqrt((offsets * offsets).sum(axis=1))
    dir_c = offsets / np.sqrt((offsets * offsets).sum(axis=1))[:, None]
    A = X_enc[1:][None, :] + D_m * offsets  # (N, 2)
    # A plan is affine in its aiming point A, with one scalar gain for both axes (the
    # matrix of plan_coefficients depends on t1, t2 only): x = x0 + g·A for α, β, κ and
    # for the position and velocity at any time. So every candidate costs a few array
    # operations, not a plan of its own.
    Minv = np.linalg.inv(_plan_matrix(t1, t2))
    r1_0, r3_0 = -v0 * t1, B - v0 * t2  # right-hand sides for A = 0; A enters as +A, -A
    alpha0 = Minv[0, 0] * r1_0 + Minv[0, 2] * r3_0
    beta0 = Minv[1, 0] * r1_0 + Minv[1, 2] * r3_0
    kappa0 = Minv[2, 0] * r1_0 + Minv[2, 2] * r3_0
    g_a, g_b, g_k = (float(Minv[r, 0] - Minv[r, 2]) for r in range(3))
    alpha = alpha0 + g_a * A
    beta = beta0 + g_b * A
    kappa = kappa0 + g_k * A
    v1_0 = v0 + alpha0 * t1 + beta0 * t1 * t1 / 2.0  # velocity at t1
    g_v1 = g_a * t1 + g_b * t1 * t1 / 2.0

    def position(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plan position at times tau (M,): P (M, 2) and gain G (M,), position P + G·A."""
        s = np.clip(tau - t1, 0.0, t2)
        c = t2 * s * s / 2.0 - s**3 / 6.0
        first = (tau <= t1)[:, None]
        p1 = v0 * tau[:, None] + alpha0 * (tau * tau / 2.0)[:, None]
        p1 = p1 + beta0 * (tau**3 / 6.0)[:, None]
        P = np.where(first, p1, v1_0 * s[:, None] + kappa0 * c[:, None])
        G = np.where(
            first[:, 0], g_a * tau * tau / 2.0 + g_b * tau**3 / 6.0, 1.0 + g_v1 * s + g_k * c
        )
        return P, G

    # ---- clearance from every track near the critical one (the critical one included),
    # and from those further on (soft); "near" and "far" by where along the leg the
    # vehicle will meet them (their current x for a static one)
    x_lo = -D_m
    x_near, x_far = float(U * t1) + WINDOW_D * D_m, float(U * t1) + FAR_WINDOW_D * D_m
    others = np.asarray(X_others_m, dtype=float).reshape(-1, 3)
    W_oth = (
        np.zeros_like(others)
        if W_others_m_s is None
        else np.asarray(W_others_m_s, dtype=float).reshape(-1, 3)
    )
    ox = _encounter_x(others, W_oth, U)
    wp_x = float(waypoint_rel_m[0])
    sel_near = (ox > x_lo) & (ox < x_near)
    sel_far = (ox >= x_near) & (ox < x_far) & (ox > wp_x - WAYPOINT_ROOM_D * D_m)
    near, far = others[sel_near], others[sel_far]
    T = np.vstack([X_crit[None, :], near, far])  # (K, 3)
    W = np.vstack([W_crit[None, :], W_oth[sel_near], W_oth[sel_far]])
    tau = _sample_times(T, W, U, D_m, t1 + t2).ravel()
    T_m = np.repeat(T, N_SAMPLES, axis=0)  # the track each sample is for, (M, 3)
    W_m = np.repeat(W, N_SAMPLES, axis=0)
    P, G = position(tau)
    E = P - T_m[:, 1:] - W_m[:, 1:] * tau[:, None]
    dx = U * tau - T_m[:, 0] - W_m[:, 0] * tau
    # |P + G·A - T|² + dx² = |E|² + dx² + 2·G·(E·A) + G²·|A|²
    dist2 = (
        ((E * E).sum(axis=1) + dx * dx)[None, :]
        + 2.0 * (A @ (E * G[:, None]).T)
        + (A * A).sum(axis=1)[:, None] * (G * G)[None, :]
    )  # (N, M)
    n_near = (1 + len(near)) * N_SAMPLES
    clearance = np.sqrt(np.maximum(dist2[:, :n_near].min(axis=1), 0.0)) - D_m  # (N,)
    clear = clearance >= -CLEARANCE_TOL * D_m
    far_clear = np.ones(len(A), dtype=bool)
    if len(far):
        far_gap = np.sqrt(np.maximum(dist2[:, n_near:].min(axis=1), 0.0)) - D_m
        far_clear = far_gap >= -CLEARANCE_TOL * D_m

    # ---- demand: the plan's peak lateral acceleration (at 0 or t1: a is piecewise
    # linear) and vertical speeds, as fractions of what the vehicle can fly; flyable <= 1
    a_t1 = kappa * t2
    peak = np.sqrt(np.maximum((alpha * alpha).sum(axis=1), (a_t1 * a_t1).sum(axis=1)))
    demand = peak / accel_limit_m_s2
    if climb_rate_max_m_s is not None or descent_rate_max_m_s is not None:
        tv = _UNIT17 * (t1 + t2)
        s = np.clip(tv - t1, 0.0, t2)
        q = t2 * s - s * s / 2.0
        first = tv <= t1
        Pv = np.where(
            first, v0[1] + alpha0[1] * tv + beta0[1] * tv * tv / 2.0, v1_0[1] + kappa0[1] * q
        )
        Gv = np.where(first, g_a * tv + g_b * tv * tv / 2.0, g_v1 + g_k * q)
        vz = Pv[None, :] + A[:, 1:2] * Gv[None, :]  # (N, 17)
        if descent_rate_max_m_s is not None:
            lim = VERTICAL_RATE_FRACTION * descent_rate_max_m_s
            demand = np.maximum(demand, vz.max(axis=1) / lim)
        if climb_rate_max_m_s is not None:
            lim = VERTICAL_RATE_FRACTION * climb_rate_max_m_s
            demand = np.maximum(demand, -vz.min(axis=1) / lim)
    flyable = demand <= 1.0

    # ---- effort ∫|a|² dt, weighted, and the side preference
    w = _EFFORT_WEIGHTS
    effort = ((alpha * alpha * t1 + alpha * beta * t1 * t1 + beta * beta * t1**3 / 3.0) * w).sum(
        axis=1
    ) + ((kappa * kappa) * (t2**3 / 3.0) * w).sum(axis=1)
    bias = 1.0 + RIGHT_BIAS * (1.0 - dir_c[:, 0]) + RIGHT_BIAS * np.abs(dir_c[:, 1])
    switch = np.zeros(len(A), dtype=bool)
    if previous_direction_yz is not None:
        switch = dir_c @ np.asarray(previous_direction_yz, dtype=float) < SIDE_SWITCH_COS
    W_yz = W_crit[1:]
    if float(W_yz @ W_yz) > BEHIND_MIN_SPEED_M_S**2:
        # ahead of a crossing obstacle the plan must outrun it, and an error in its
        # velocity (the least observable part of the estimate) carries it into the plan;
        # behind it, the obstacle moves away from the aiming point. A side chosen before
        # the velocity was known does not hold a plan ahead: changing to behind is free.
        ahead = dir_c @ W_yz > 0.0
        switch = switch & ahead
        side_factor = np.where(ahead, AHEAD_PENALTY, 1.0)
    else:
        side_factor = np.ones(len(A))
    factor = np.where(switch, SIDE_SWITCH_PENALTY, 1.0) * np.where(far_clear, 1.0, FAR_PENALTY)
    factor = factor * bias * side_factor

    good = clear & flyable
    if good.any():
        k = int(np.argmin(np.where(good, effort * factor, np.inf)))
    elif clear.any():  # none flyable: the clear plan asking least of the vehicle
        k = int(np.argmin(np.where(clear, demand * factor, np.inf)))
    else:  # none clear: the one furthest from every sphere (the side kept if nearly so)
        k = int(np.argmax(clearance - np.where(switch, SWITCH_CLEARANCE_D * D_m, 0.0)))
    aim = np.array([float(X_enc[0]), float(A[k, 0]), float(A[k, 1])])
    return AimPlan(
        aim_rel_m=aim,
        t1_s=t1,
        t2_s=t2,
        direction_yz=dir_c[k].copy(),
        ring_m=float(rho[k]),
        effort=float(effort[k]),
        peak_accel_m_s2=float(peak[k]),
        demand=float(demand[k]),
        clearance_m=float(clearance[k]),
        clear=bool(clear[k]),
        flyable=bool(flyable[k]),
        n_candidates=len(A),
    )


def _encounter_x(X: np.ndarray, W: np.ndarray, U: float) -> np.ndarray:
    """Where along the leg (m, relative) the vehicle at U draws level with obstacles at
    X (K, 3) moving at W (K, 3): U·X_x / (U - W_x); X_x itself (as static) for one not
    closing along the leg."""
    closing = U - W[:, 0]
    ok = (closing > 1e-6) & (W[:, 0] != 0.0)  # W_x = 0: X_x exactly, as static
    return np.where(ok, U * X[:, 0] / np.where(ok, closing, 1.0), X[:, 0])


def _sample_times(X: np.ndarray, W: np.ndarray, U: float, D_m: float, t_end: float) -> np.ndarray:
    """(K, N_SAMPLES) times (s) around each obstacle's encounter (X (K, 3) moving at W
    (K, 3)), over the time it takes the relative motion to cover ±SAMPLE_SPAN_D·D along
    the leg, stretched by its speed across the leg; clipped to [0, t_end]. For a static
    obstacle: X_x/U ± SAMPLE_SPAN_D·D/U."""
    closing = U - W[:, 0]
    ok = closing > 1e-6
    c = np.where(ok, closing, U)
    t_enc = np.where(ok, X[:, 0] / c, 0.0)
    stretch = np.sqrt(1.0 + (W[:, 1] ** 2 + W[:, 2] ** 2) / (c * c))
    span = (D_m / c) * stretch
    return np.clip(t_enc[:, None] + _SPAN[None, :] * span[:, None], 0.0, t_end)


def direct_clearance_m(
    X_tracks_m: np.ndarray,
    velocity_m_s: np.ndarray,
    waypoint_rel_m: np.ndarray,
    t_f_rel_s: float,
    D_m: float,
    W_tracks_m_s: np.ndarray | None = None,
) -> float:
    """Smallest sampled distance (m) minus D of the direct plan to the waypoint (PN (25):
    a = κ·(t_f - t), free final velocity) from the tracks X_tracks_m (K, 3) (moving at
    W_tracks_m_s (K, 3) m/s; None = static) that the vehicle meets ahead of it before the
    waypoint; +inf if there are none."""
    U = float(velocity_m_s[0])
    T = np.asarray(X_tracks_m, dtype=float).reshape(-1, 3)
    if U <= 1e-6 or t_f_rel_s <= 1e-3 or len(T) == 0:
        return math.inf
    W = np.zeros_like(T) if W_tracks_m_s is None else np.asarray(W_tracks_m_s, float).reshape(-1, 3)
    ex = _encounter_x(T, W, U)
    sel = (ex > -D_m) & (ex < float(waypoint_rel_m[0]) + D_m)
    T, W = T[sel], W[sel]
    if len(T) == 0:
        return math.inf
    tf = float(t_f_rel_s)
    v0 = np.asarray(velocity_m_s[1:], dtype=float)
    B = np.asarray(waypoint_rel_m[1:], dtype=float)
    kappa = 3.0 * (B - v0 * tf) / tf**3  # a(t) = κ (tf - t): reaches B at tf
    t = _sample_times(T, W, U, D_m, tf)  # (K, S)
    p = v0 * t[..., None] + kappa * (tf * t[..., None] ** 2 / 2.0 - t[..., None] ** 3 / 6.0)
    dx = U * t - T[:, 0, None] - W[:, 0, None] * t
    dyz = p - T[:, None, 1:] - W[:, None, 1:] * t[..., None]
    dist = np.sqrt(dx * dx + (dyz * dyz).sum(axis=2))
    return float(dist.min()) - D_m
