"""Collision criteria (paper Sec. IV): 3-D collision cone, aiming point, time-to-go, gate.

All vectors in F_L (NED, m, m/s); X = X_obs - X_v is the obstacle's relative position,
V the vehicle velocity, d the safety radius (m).

The cone is computed in the plane of X and V with an orthonormal basis
(x̂ = X/|X|, ŵ ⟂ x̂ towards V). With r = |X|, s = sqrt(r² - d²):
u1,2 = -(d/r)·x̂ ± (s/r)·ŵ, p_i = X + d·u_i, and V = a·p1 + b·p2 with
a,b = ½(r·v_x/s² ± r·v_w/(s·d)); this is algebraically the paper's (16)-(18)
(tests check it against the printed formulas) but stays finite when X ∥ V.

Degenerate cases (DESIGN errata 4), defined as:
* X ∥ V (obstacle dead ahead, c → ∞ in (16)): the plane is the one through X and the
  horizontal direction ŵ = unit(down × V) (to the right of the velocity); then a = b
  and (20) picks p1, i.e. pass the obstacle on the right. If V is vertical, ŵ = east.
  :func:`assess` extends this to "nearly" dead ahead (``dead_ahead_rad``), where the
  plane of X and V is set by estimation noise.
* r ≤ d (already inside the safety sphere): always critical, urgency first (time-to-go
  0), aiming point = the nearest exit point X_v + (r - d)·x̂ on the sphere; the
  guidance escapes laterally away from the obstacle, up to the full acceleration
  limit depending on how deep inside (see :func:`visavoid.core.guidance.escape_accel`).
* |V| ≈ 0: no cone (not critical unless inside).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_DOWN = np.array([0.0, 0.0, 1.0])
_EAST = np.array([0.0, 1.0, 0.0])
PARALLEL_TOL = 1e-9  # |V ⟂ X| / |V| below which X ∥ V is the exact degenerate case
# Nearly dead ahead (within ~1°) the X-V plane is set by estimation noise and can point
# anywhere, e.g. into a climb the vehicle cannot fly (engineer E saw it in the SITL
# dead_ahead flight and first widened this tolerance to 0.02). That choice now lives in
# assess(dead_ahead_rad=...): the cone itself stays exact, so (19) still agrees with the
# brute-force ray test, and only the aiming side uses the degenerate answer.
MIN_SPEED_M_S = 1e-6


@dataclass(frozen=True)
class Cone:
    """The collision cone of one obstacle.

    kind: "regular" | "parallel" (X ∥ V) | "inside" (|X| <= d) | "no_speed" (|V| ≈ 0).
    u1, u2 (3,): unit vectors obstacle -> tangent points; p1, p2 (3,): tangent points
    relative to the vehicle (m) (for "inside": both the nearest exit point);
    a, b: eq. (18) coefficients (NaN-free; 0 for "inside"/"no_speed");
    in_cone: eq. (19) a > 0 and b > 0 (True for "inside"); aim_rel (3,): eq. (20)'s
    choice, relative to the vehicle (m).
    """

    kind: str
    u1: np.ndarray
    u2: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    a: float
    b: float
    in_cone: bool
    aim_rel: np.ndarray


def _right_of(V: np.ndarray) -> np.ndarray:
    w = np.cross(_DOWN, V)
    n = math.sqrt(float(w @ w))
    return w / n if n > 1e-12 * math.sqrt(float(V @ V)) else _EAST.copy()


def collision_cone(X: np.ndarray, V: np.ndarray, d: float) -> Cone:
    """Eqs. (15)-(20) for relative position X (3,) m, vehicle velocity V (3,) m/s, radius d m."""
    # scalar float math: this runs for every track every frame
    X0, X1, X2 = float(X[0]), float(X[1]), float(X[2])
    V0, V1, V2 = float(V[0]), float(V[1]), float(V[2])
    r2 = X0 * X0 + X1 * X1 + X2 * X2
    r = math.sqrt(r2)
    speed = math.sqrt(V0 * V0 + V1 * V1 + V2 * V2)
    if r <= d:
        if r > 0.0:
            xh = np.array([X0 / r, X1 / r, X2 / r])
        else:
            xh = _right_of(np.array([V0, V1, V2])) if speed > MIN_SPEED_M_S else _EAST.copy()
        exit_rel = (r - d) * xh
        u = -xh
        return Cone("inside", u, u, exit_rel, exit_rel, 0.0, 0.0, True, exit_rel)
    x0, x1, x2 = X0 / r, X1 / r, X2 / r
    s = math.sqrt(r2 - d * d)
    vx = V0 * x0 + V1 * x1 + V2 * x2
    w0, w1, w2 = V0 - vx * x0, V1 - vx * x1, V2 - vx * x2
    vw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    kind = "regular"
    if speed <= MIN_SPEED_M_S or vw <= PARALLEL_TOL * speed:
        xh = np.array([x0, x1, x2])
        if speed <= MIN_SPEED_M_S:
            kind = "no_speed"
            wh = _right_of(xh)
        else:
            kind = "parallel"
            wh = _right_of(np.array([V0, V1, V2]))
        wh = wh - float(wh @ xh) * xh  # make it exactly ⟂ x̂
        wh /= math.sqrt(float(wh @ wh))
        h0, h1, h2 = float(wh[0]), float(wh[1]), float(wh[2])
        vw = 0.0
    else:
        h0, h1, h2 = w0 / vw, w1 / vw, w2 / vw
    cx, cw = -d / r, s / r
    u1 = np.array([cx * x0 + cw * h0, cx * x1 + cw * h1, cx * x2 + cw * h2])
    u2 = np.array([cx * x0 - cw * h0, cx * x1 - cw * h1, cx * x2 - cw * h2])
    Xv = np.array([X0, X1, X2])
    p1 = Xv + d * u1
    p2 = Xv + d * u2
    if kind == "no_speed":
        return Cone(kind, u1, u2, p1, p2, 0.0, 0.0, False, p1)
    a = 0.5 * (r * vx / (s * s) + r * vw / (s * d))
    b = 0.5 * (r * vx / (s * s) - r * vw / (s * d))
    in_cone = a > 0.0 and b > 0.0  # eq. (19); for "parallel" a = b, so: flying towards it
    aim = p1 if b <= a else p2
    return Cone(kind, u1, u2, p1, p2, a, b, in_cone, aim)


@dataclass(frozen=True)
class Criticality:
    """Collision criteria of one obstacle at time t_k.

    cone: the :class:`Cone`; aiming_point_ned_m (3,): X_v + aim_rel (absolute, F_L);
    t_go_rel_s: eq. (21) minus t_k, i.e. seconds to the aiming point's north coordinate
    (inf if the vehicle has no north speed; 0 when inside the sphere); critical: (19)
    and (22) both hold (always True when inside).
    """

    cone: Cone
    aiming_point_ned_m: np.ndarray
    t_go_rel_s: float
    critical: bool
    #: the urgency threshold the gate (22) used (s): T, or the manoeuvre's time if larger
    urgency_s: float = math.nan


def assess(
    X_rel: np.ndarray,
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    d_m: float,
    T_s: float,
    t_f_rel_s: float,
    t_min_s: float = 0.0,
    d_stay_m: float | None = None,
    dead_ahead_rad: float = 0.0,
    T_stay_s: float | None = None,
    manoeuvre_accel_m_s2: float | None = None,
    manoeuvre_lag_s: float = 0.0,
) -> Criticality:
    """Cone (19) AND gate (22) for one obstacle.

    X_rel (3,) estimated relative position (m); vehicle position/velocity (3,) in F_L;
    d_m: safety radius incl. margin; T_s: urgency threshold T; t_f_rel_s: t_f - t_k;
    t_min_s: hand-over time — an aiming point closer than this in time is treated as
    reached (the vehicle is at the tangent point; guidance hands back to PN).
    Gate (22) as implemented: t_min < t_go - t_k < T and t_go < t_f (the printed
    "0 < t_go" mixes absolute and relative time; relative is meant).
    d_stay_m (> d_m): hysteresis for an obstacle that was critical at the previous frame:
    it stays critical while the velocity is inside the cone of this larger radius, so a
    vehicle riding the d-cone's boundary towards the aiming point does not flip between
    MEG and PN every frame. The aiming point and time-to-go are always those of d_m.
    T_stay_s (> T_s): the same hysteresis for the urgency threshold (a time-to-go that
    wanders back above T as the range estimate converges).
    dead_ahead_rad: an obstacle in the cone less than this angle off the velocity is
    treated as dead ahead (the X ∥ V case): the side is then a coin toss of estimation
    noise (seen in a SITL run: noise picked "up", which the climb-rate limit could not
    follow), so the defined degenerate answer is used — pass on the right, level.
    manoeuvre_accel_m_s2: if given, the urgency threshold is at least the time the
    manoeuvre to the aiming point needs: its offset Δ from the current line of flight,
    flown on a smooth profile at up to this acceleration, sqrt(3Δ/a), plus
    ``manoeuvre_lag_s`` (the vehicle's response and the processing latency). The paper's
    fixed T = 4 s leaves a 0.5 g vehicle too little time for an obstacle on its path: it
    must move d + margin = 33.5 m sideways, which takes 5.2 s on such a profile.
    """
    cone = collision_cone(X_rel, velocity_ned_m_s, d_m)
    if cone.kind == "regular" and cone.in_cone and dead_ahead_rad > 0.0:
        V = velocity_ned_m_s
        r2, vv = float(X_rel @ X_rel), float(V @ V)
        cos_a = float(X_rel @ V) / math.sqrt(r2 * vv)
        if cos_a > math.cos(dead_ahead_rad):
            cone = collision_cone(X_rel, X_rel * math.sqrt(vv / r2), d_m)  # V along X
    aim = position_ned_m + cone.aim_rel
    if cone.kind == "inside":
        return Criticality(cone, aim, 0.0, True)
    U = float(velocity_ned_m_s[0])
    t_go_rel = float(cone.aim_rel[0]) / U if U > MIN_SPEED_M_S else math.inf
    in_cone = cone.in_cone
    if not in_cone and d_stay_m is not None and d_stay_m > d_m:
        in_cone = collision_cone(X_rel, velocity_ned_m_s, d_stay_m).in_cone
    T = T_s if T_stay_s is None else max(T_s, T_stay_s)
    speed = math.sqrt(float(velocity_ned_m_s @ velocity_ned_m_s))
    if manoeuvre_accel_m_s2 is not None and manoeuvre_accel_m_s2 > 0.0 and speed > MIN_SPEED_M_S:
        v = velocity_ned_m_s / speed
        off = cone.aim_rel - float(cone.aim_rel @ v) * v
        delta = float(np.linalg.norm(off))
        T = max(T, math.sqrt(3.0 * delta / manoeuvre_accel_m_s2) + manoeuvre_lag_s)
    critical = bool(in_cone and t_min_s < t_go_rel < T and t_go_rel < t_f_rel_s)
    return Criticality(cone, aim, t_go_rel, critical, T)


def ray_enters_sphere(X: np.ndarray, V: np.ndarray, d: float) -> bool:
    """Brute-force oracle: does the ray X_v + t·V, t > 0, come closer than d to the obstacle?

    Closest approach at t* = X·V/|V|²; enters iff t* > 0 and |X - t*V| < d (vehicle outside).
    """
    vv = float(V @ V)
    t = float(X @ V) / vv
    if t <= 0.0:
        return False
    m = X - t * V
    return float(m @ m) < d * d
