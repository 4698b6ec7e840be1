"""EKF tracks of obstacles from one camera (paper Sec. III) + z-test association.

State of a track: the obstacle's position relative to the vehicle, X = X_obs - X_v, in
F_L (NED, m), with covariance P (m²) — the paper's stationary model (``"static"``). The
``"constant_velocity"`` model (moving obstacles, not in the paper) adds the obstacle's
own velocity V_o (F_L, m/s): state s = [X, V_o] (6,), full covariance C (6,6), of
which P is the position block. Measurements are undistorted ideal pixels
(see :mod:`visavoid.core.camera`), noise R = σ_px²·I; they see the position only, so the
z-test (13) is the same for both models.

Observability of a moving obstacle. From bearings alone, with the vehicle flying
straight at constant velocity, a constant-velocity obstacle's range is not observable:
X(t) = k·X_true(t), V_o = V + k·(V_o,true - V) fits the same bearings for every k > 0.
Only the velocity prior (σ_v, the mission's) picks k until the vehicle accelerates
across the line of sight, which the avoidance manoeuvre itself does. The avoider handles
the time before that conservatively: its criteria use the position pulled towards the
vehicle by its range σ (:attr:`visavoid.core.avoider.AvoiderConfig.range_sigma_k`), and the
C of an unobservable track keeps that σ large, so the manoeuvre starts early and the
range then converges.

Camera-mount error (``mount_sigma_rad`` > 0, static model). A mount calibrated to about a
degree is off by a fixed rotation δ (3,) rad of F_C about its own axes, the same in every
frame: the camera's true attitude is E(δ)·R_CL, E(δ) = exp(-[δ]×). Carried as white pixel
noise it is averaged away as if it were noise, and a track converges on a position that
explains the bias (seen on the paper flight with the mount 1 deg off in pitch and yaw,
stated as 1 deg: a track failed its z-test once the manoeuvre's parallax disagreed with
that position, was never updated again, and was 36 m off at closest). So each track
carries δ as three more states, prior σ = mount_sigma_rad per axis, no process noise (a
mount does not move), and the first measurement's direction is correlated with δ from the
start. δ becomes observable through the parallax of the vehicle's motion, as the range
does.

With δ free, the Cartesian EKF above is not consistent: the bearing bias and the range
trade off along a weakly observable direction, re-linearised at each new estimate (the
EKF-SLAM inconsistency), and over 100 seeded weaving passes its mean position NEES grew to
~4e4 with one pass in ten more than 20 m off. These tracks are therefore in inverse-depth
form (Civera, Davison & Montiel, 2008), in which a bearing and its bias are nearly
linear: y = [θ, φ, ρ, δ] (6,), azimuth and elevation of the obstacle from an anchor point
(where the vehicle was at the track's first measurement, in the anchor frame F_A, the
camera's attitude then), ρ the inverse of its distance from there; X = A + R_LA·m(θ, φ)/ρ,
with A the anchor relative to the vehicle (moved by the own-ship motion, exactly as X of
a static obstacle is). A static obstacle's y is constant. Over 200 such passes the mean
NEES is within its 95 % bounds and the worst error about 2 m (tests/unit/test_mount_states.py).
Each track estimates its own δ (not shared across tracks, which keeps each track's filter
consistent by itself). The avoider sees x, P = X and its covariance J·C·Jᵀ as always.

Why not filterpy's ``ExtendedKalmanFilter``: the z-test (13) needs the innovation
covariance of every measurement x track pair *before* any update, a track update
must be all-or-nothing (bad input or an estimate pushed behind the camera leaves the
track unchanged), and the per-frame budget (≤ 200 µs for the whole avoider with two
tracks) does not leave room for filterpy's per-call overhead. The equations are the
same; they are written out below with 3x3 numpy math, the update in Joseph form.

Why this EKF, not filterpy's UnscentedKalmanFilter, is the default (``estimator``; the UKF
is :mod:`visavoid.core.ukf_track`, compared in docs/estimators.md with ``visavoid bench
estimators``): on the same seeded kinematic flights the two give the same NEES and the
same separations on the paper flight (h is nearly linear over a track's uncertainty at
those ranges), the UKF lost more tracks over the clutter set (15 vs 6 of 120 flights: its
slightly larger innovation covariance keeps a track born at a far-off r0 under the birth
gate longer), and it costs 4.6x the tracker time per frame (filterpy's per-sigma-point
Python loops), which the budget above does not allow.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from visavoid.core.camera import MIN_DEPTH_M, CameraModel
from visavoid.core.types import InputError

ASSIGNMENTS = ("one_to_one", "greedy")
#: a track's motion model: the paper's stationary obstacle, or constant velocity
MOTION_MODELS = ("static", "constant_velocity")
_GATED_COST = 1.0e9  # cost of a pair that fails the gate (one_to_one assignment)
_I3 = np.eye(3)


# --------------------------------------------------------------------------- EKF steps
def ekf_predict(
    x: np.ndarray,
    P: np.ndarray,
    dt_s: float,
    V_ned_m_s: np.ndarray,
    a_ned_m_s2: np.ndarray,
    sigma_X: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (10)-(11): x (3,) m, P (3,3) m² -> predicted (x, P) after dt_s with the own-ship
    velocity V (3,) m/s and acceleration a (3,) m/s² in F_L; Φ = I, Q = σ_X²·dt·I."""
    xp = x - V_ned_m_s * dt_s - (0.5 * dt_s * dt_s) * a_ned_m_s2
    Pp = P + (sigma_X * sigma_X * dt_s) * _I3
    return xp, Pp


def ekf_init(
    z_px: np.ndarray,
    sigma_px: float,
    r0_m: float,
    sigma_r_m: float,
    camera: CameraModel,
    R_CL: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (28) with DESIGN errata 2: first ideal-pixel measurement z (2,) -> (x (3,), P (3,3)).

    r0 is the guessed depth along the optical axis (m), X0_C = r0·[1, n1, n2] with n the
    normalised coordinates. P0 is the covariance of that map,
    P0_C = J·diag(σ_r², σ_n1², σ_n2²)·Jᵀ, J = [[1,0,0],[n1,r0,0],[n2,0,r0]], σ_n = σ_px/f,
    rotated to F_L: P0 = R_LC P0_C R_LCᵀ.
    """
    n1 = (z_px[0] - camera.cx) / camera.fx
    n2 = (z_px[1] - camera.cy) / camera.fy
    R_LC = R_CL.T
    x = R_LC @ np.array([r0_m, r0_m * n1, r0_m * n2])
    J = np.array([[1.0, 0.0, 0.0], [n1, r0_m, 0.0], [n2, 0.0, r0_m]])
    s = np.array([sigma_r_m**2, (sigma_px / camera.fx) ** 2, (sigma_px / camera.fy) ** 2])
    P_C = (J * s) @ J.T
    P = R_LC @ P_C @ R_LC.T
    return x, 0.5 * (P + P.T)


#: cos(75°): estimates further off the optical axis are not measurable (see innovation)
MIN_COS_OFF_AXIS = 0.2588


def measurable(x: np.ndarray, R_CL: np.ndarray) -> bool:
    """Whether an estimated relative position x (3,) m in F_L can be measured: in front of
    the camera and within 75° of its optical axis (R_CL (3,3): F_L -> F_C).

    Not far off the axis: as x_c -> 0, h and H blow up and H P Hᵀ grows without bound, so
    the z-test would accept any measurement for an obstacle that is passing abeam (seen
    in the paper flight: obstacle 1 at 89° took obstacle 2's measurement). No camera here
    sees beyond 75° off axis."""
    return bool(R_CL[0] @ x > max(MIN_DEPTH_M, MIN_COS_OFF_AXIS * float(np.sqrt(x @ x))))


def innovation(
    x: np.ndarray, P: np.ndarray, camera: CameraModel, R_CL: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Predicted measurement z_hat (2,) px, H (2,3) and H P Hᵀ (2,2) px², or None if the
    estimate is not in front of the camera (then it cannot be measured)."""
    if not measurable(x, R_CL):
        return None
    z, H, _ = camera.h_and_H(x, R_CL)
    return z, H, H @ P @ H.T


def ztest_value(r: np.ndarray, HPHt: np.ndarray, sigma_px: float) -> float:
    """Eq. (13): rᵀ (H P Hᵀ + σ²I)⁻¹ r for a residual r (2,) px; explicit 2x2 inverse."""
    s2 = sigma_px * sigma_px
    a = HPHt[0, 0] + s2
    b = HPHt[0, 1]
    c = HPHt[1, 0]
    d = HPHt[1, 1] + s2
    det = a * d - b * c
    if not det > 0.0:
        return math.inf
    r0, r1 = float(r[0]), float(r[1])
    return (d * r0 * r0 - (b + c) * r0 * r1 + a * r1 * r1) / det


#: bearing_ztest: axes to build its plane from (one of them is never along the line of sight)
_E_X = np.array([1.0, 0.0, 0.0])
_E_Z = np.array([0.0, 0.0, 1.0])


def bearing_ztest(x: np.ndarray, P: np.ndarray, ray: np.ndarray, sigma_rad: float) -> float:
    """The z-test of eq. (13) in the plane through the predicted relative position x (3,) m
    (F_L, covariance P (3,3) m²) normal to its line of sight, for a measurement whose unit
    ray (3,) in F_L has angular noise σ sigma_rad: e = where the ray crosses that plane,
    less x; S = T P Tᵀ + (|x| σ)² I with T (2,3) the plane's axes. inf if the ray points
    away from x.

    The pixel z-test linearises h at the prediction: fine where the prediction is in the
    image (there the two agree to first order), but for a track predicted far outside it
    H P Hᵀ is huge and its gate takes blobs 40° from its line of sight (Tracker, "Out of
    the image")."""
    r = math.sqrt(float(x @ x))
    c = float(x @ ray) / r if r > 0.0 else 0.0
    if not c > 0.0:
        return math.inf
    u = x / r
    a = _E_Z if abs(float(u[2])) < 0.9 else _E_X
    e1 = np.cross(u, a)
    e1 /= math.sqrt(float(e1 @ e1))
    T = np.array([e1, np.cross(u, e1)])
    e = (T @ ray) * (r / c)
    s = r * sigma_rad
    return ztest_value(e, T @ P @ T.T, s)


def _innovation_inverse(HPHt: np.ndarray, s2: float) -> np.ndarray | None:
    """(H P Hᵀ + s2·I)⁻¹ (2,2) by the explicit 2x2 inverse, or None if not positive."""
    a = HPHt[0, 0] + s2
    b = HPHt[0, 1]
    c = HPHt[1, 0]
    d = HPHt[1, 1] + s2
    det = a * d - b * c
    if not det > 0.0:
        return None
    return np.array([[d, -b], [-c, a]]) / det


def ekf_update(
    x: np.ndarray,
    P: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    camera: CameraModel,
    R_CL: np.ndarray,
    pre: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Eqs. (6)-(8) with P in Joseph form. Returns the updated (x, P), or None if the update
    is unusable (estimate behind the camera before or after, non-finite, or P not SPD),
    in which case the caller keeps the prediction. ``pre``: :func:`innovation` of (x, P)
    if already computed (the z-test did)."""
    return _joseph_update(x, P, z_px, sigma_px, camera, R_CL, pre)


def _joseph(
    s: np.ndarray, C: np.ndarray, H: np.ndarray, r: np.ndarray, HCHt: np.ndarray, s2: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The Kalman update of a state s (n,) with covariance C (n,n), n = 3 or 6, by a
    residual r (2,) px of a measurement with Jacobian H (2,n), H C Hᵀ (2,2) and noise
    variance s2 (px²): eqs. (6)-(8), C in Joseph form (symmetrised). None if the
    innovation covariance is not positive or the result not finite."""
    S_inv = _innovation_inverse(HCHt, s2)
    if S_inv is None:
        return None
    K = (C @ H.T) @ S_inv  # eq. (8)
    sn = s + K @ r  # eq. (6)
    IKH = (_I3 if len(s) == 3 else _I6) - K @ H
    Cn = IKH @ C @ IKH.T + s2 * (K @ K.T)  # Joseph form of eq. (7)
    Cn = 0.5 * (Cn + Cn.T)
    if not math.isfinite(float(sn.sum()) + float(Cn.sum())):
        return None
    return sn, Cn


def _joseph_update(
    s: np.ndarray,
    C: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    camera: CameraModel,
    R_CL: np.ndarray,
    pre: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Eqs. (6)-(8) for a state s (n,) whose first three entries are the relative position
    (m) and the rest unmeasured (the constant-velocity model's obstacle velocity), with
    covariance C (n,n) in Joseph form: H = [H_x, 0]. None if unusable: non-finite, a
    position variance not > 0 (an unmeasured one may be 0), or the estimate behind the
    camera before or after. ``pre``: :func:`innovation` of (s[:3], C[:3, :3])."""
    n = len(s)
    if pre is None:
        pre = innovation(s[:3], C[:3, :3], camera, R_CL)
        if pre is None:
            return None
    z_hat, H_x, HPHt = pre
    H = H_x if n == 3 else np.hstack([H_x, np.zeros((2, n - 3))])
    res = _joseph(s, C, H, z_px - z_hat, HPHt, sigma_px * sigma_px)
    if res is None:
        return None
    sn, Cn = res
    dg = np.diag(Cn)
    if not ((dg[:3] > 0.0).all() and (dg[3:] >= 0.0).all()):  # σ_v = 0 is allowed
        return None
    if not R_CL[0] @ sn[:3] > MIN_DEPTH_M:  # the update put the obstacle behind the camera
        return None
    return sn, Cn


# ----------------------------------------------------- constant-velocity model (6 states)
_I6 = np.eye(6)


def cv_process_noise(dt_s: float, sigma_X: float, sigma_v: float) -> np.ndarray:
    """The constant-velocity model's Q (6,6) over dt_s (s) for [x, v]: σ_X²·dt on the
    position (as the static model) plus a white acceleration of the obstacle of density
    σ_v² (m²/s³): σ_v²·[[dt³/3, dt²/2], [dt²/2, dt]] ⊗ I."""
    q = sigma_v * sigma_v
    Q = np.zeros((6, 6))
    Q[:3, :3] = (sigma_X * sigma_X * dt_s + q * dt_s**3 / 3.0) * _I3
    Q[:3, 3:] = Q[3:, :3] = (q * dt_s * dt_s / 2.0) * _I3
    Q[3:, 3:] = (q * dt_s) * _I3
    return Q


def cv_predict(
    x: np.ndarray,
    v: np.ndarray,
    C: np.ndarray,
    dt_s: float,
    V_ned_m_s: np.ndarray,
    a_ned_m_s2: np.ndarray,
    sigma_X: float,
    sigma_v: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-velocity prediction over dt_s: relative position x (3,) m, obstacle
    velocity v (3,) m/s, covariance C (6,6) of [x, v] -> predicted (x, v, C).

    x' = x + (v - V)·dt - ½·a·dt² with the own-ship V, a (3,) in F_L; v' = v;
    Φ = [[I, dt·I], [0, I]]; Q = σ_X²·dt on the position (as the static model) plus a
    white acceleration of the obstacle of density σ_v² (m²/s³):
    σ_v²·[[dt³/3, dt²/2], [dt²/2, dt]] ⊗ I."""
    xp = x + (v - V_ned_m_s) * dt_s - (0.5 * dt_s * dt_s) * a_ned_m_s2
    Phi = _I6.copy()
    Phi[:3, 3:] = dt_s * _I3
    return xp, v, Phi @ C @ Phi.T + cv_process_noise(dt_s, sigma_X, sigma_v)


def cv_init(x: np.ndarray, P: np.ndarray, sigma_v_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A new constant-velocity track from the static initialisation (x, P) of
    :func:`ekf_init`: obstacle velocity 0 with σ_v (m/s) per axis, uncorrelated.
    Returns (v (3,), C (6,6))."""
    C = np.zeros((6, 6))
    C[:3, :3] = P
    C[3:, 3:] = (sigma_v_m_s * sigma_v_m_s) * _I3
    return np.zeros(3), C


def cv_update(
    x: np.ndarray,
    v: np.ndarray,
    C: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    camera: CameraModel,
    R_CL: np.ndarray,
    pre: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Eqs. (6)-(8) for the state [x, v]: H = [H_x, 0], C in Joseph form. Returns the
    updated (x, v, C) or None (unusable, as :func:`ekf_update`). ``pre``: the
    :func:`innovation` of (x, C[:3, :3]) if already computed."""
    res = _joseph_update(np.concatenate([x, v]), C, z_px, sigma_px, camera, R_CL, pre)
    if res is None:
        return None
    sn, Cn = res
    return sn[:3], sn[3:], Cn


# --------------------------------- inverse-depth tracks with camera-mount error states
def mount_states_supported(motion_model: str, estimator: str) -> bool:
    """Whether tracks of this motion model and estimator can carry mount states: the
    static model's inverse-depth tracks, with this module's EKF."""
    return motion_model == "static" and estimator == "ekf"


def skew(p: np.ndarray) -> np.ndarray:
    """[p]× (3,3): skew(p) @ q = p × q."""
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def mount_rotation(delta_rad: np.ndarray) -> np.ndarray:
    """E(δ) = exp(-[δ]×) (3,3): the camera's true attitude is E(δ)·R_CL for a mount error
    δ (3,) rad about F_C's own axes (Rodrigues' formula)."""
    th = math.sqrt(float(delta_rad @ delta_rad))
    if th < 1e-12:
        return _I3.copy()
    K = skew(delta_rad / th)
    return _I3 - math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _direction(th: float, ph: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """m(θ, φ) (3,) in F_A (x along θ = φ = 0, y at θ = 90°, z at φ = 90°) and its
    derivatives in θ and φ."""
    ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ph), math.sin(ph)
    return (
        np.array([cp * ct, cp * st, sp]),
        np.array([-cp * st, cp * ct, 0.0]),
        np.array([-sp * ct, -sp * st, cp]),
    )


def idp_cartesian(
    y: np.ndarray, A_m: np.ndarray, R_LA: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """An inverse-depth state y (6,) = [θ, φ, ρ (1/m), δ (3,)] with anchor A_m (3,) m (F_L,
    relative to the vehicle) and anchor frame R_LA (3,3): X = A + R_LA·m(θ, φ)/ρ (3,) m in
    F_L, and J = ∂X/∂(θ, φ, ρ) (3,3)."""
    m, m_t, m_p = _direction(float(y[0]), float(y[1]))
    rho = float(y[2])
    X = A_m + R_LA @ (m / rho)
    D = np.empty((3, 3))
    D[:, 0] = m_t / rho
    D[:, 1] = m_p / rho
    D[:, 2] = -m / (rho * rho)
    return X, R_LA @ D


#: X and J of :func:`idp_cartesian` for a track's current (y, A), computed once a frame
XJ = tuple[np.ndarray, np.ndarray]


def idp_init(
    z_px: np.ndarray,
    sigma_px: float,
    r0_m: float,
    sigma_r_m: float,
    camera: CameraModel,
    R_CL: np.ndarray,
    sigma_mount_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A new inverse-depth track from its first ideal-pixel measurement z (2,), anchored at
    the vehicle with F_A = the camera's F_C then (R_LA = R_CLᵀ). Returns (y (6,), C (6,6)).

    The ray n = [1, n1, n2] (the same depth guess r0 along the optical axis as (28),
    ρ0 = 1/(r0·|n|), σ_ρ = σ_r/(r0²·|n|)) seen through the true camera is E(δ)ᵀ·n ≈
    n - [n]×·δ in F_A, so (θ, φ) = g(n) takes σ_px from z and, through G = -∂g/∂n·[n]×, the
    mount's σ, correlated with δ: C_aa = J_z Σ_z J_zᵀ + G Σ_δ Gᵀ, C_aδ = G Σ_δ."""
    n = np.array([1.0, (z_px[0] - camera.cx) / camera.fx, (z_px[1] - camera.cy) / camera.fy])
    nn = math.sqrt(float(n @ n))
    h2 = float(n[0] * n[0] + n[1] * n[1])
    th = math.atan2(float(n[1]), float(n[0]))
    ph = math.asin(float(n[2]) / nn)
    # ∂(θ, φ)/∂n
    d_th = np.array([-n[1], n[0], 0.0]) / h2
    u = n / nn
    d_ph = (np.array([0.0, 0.0, 1.0]) - u[2] * u) / (nn * math.cos(ph))
    g = np.vstack([d_th, d_ph])
    J_z = g[:, 1:] @ np.diag([1.0 / camera.fx, 1.0 / camera.fy])
    G = -g @ skew(n)
    q = sigma_mount_rad * sigma_mount_rad
    C = np.zeros((6, 6))
    C[:2, :2] = (sigma_px * sigma_px) * (J_z @ J_z.T) + q * (G @ G.T)
    C[:2, 3:] = q * G
    C[3:, :2] = q * G.T
    C[2, 2] = (sigma_r_m / (r0_m * r0_m * nn)) ** 2
    C[3:, 3:] = q * _I3
    y = np.array([th, ph, 1.0 / (r0_m * nn), 0.0, 0.0, 0.0])
    return y, 0.5 * (C + C.T)


def idp_predict(
    y: np.ndarray,
    C: np.ndarray,
    A_m: np.ndarray,
    R_LA: np.ndarray,
    dt_s: float,
    V_ned_m_s: np.ndarray,
    a_ned_m_s2: np.ndarray,
    sigma_X: float,
) -> tuple[np.ndarray, np.ndarray, XJ]:
    """Prediction over dt_s: the anchor moves as a static X does (eq. 10), A' = A - V·dt -
    ½·a·dt²; y is constant; the position process noise σ_X²·dt·I (eq. 11) is mapped into
    (θ, φ, ρ) through J⁻¹: J's columns are orthogonal (∂m/∂θ, ∂m/∂φ, m), so
    J⁻¹J⁻ᵀ = (JᵀJ)⁻¹ = diag(ρ²/cos²φ, ρ², ρ⁴). Returns (A' (3,), C' (6,6),
    :func:`idp_cartesian` at A')."""
    A = A_m - V_ned_m_s * dt_s - (0.5 * dt_s * dt_s) * a_ned_m_s2
    xj = idp_cartesian(y, A, R_LA)
    if sigma_X <= 0.0:
        return A, C, xj
    q = sigma_X * sigma_X * dt_s
    rho2 = float(y[2]) * float(y[2])
    cp = math.cos(float(y[1]))
    Cn = C.copy()
    Cn[0, 0] += q * rho2 / (cp * cp)
    Cn[1, 1] += q * rho2
    Cn[2, 2] += q * rho2 * rho2
    return A, Cn, xj


def idp_innovation(
    y: np.ndarray,
    C: np.ndarray,
    A_m: np.ndarray,
    R_LA: np.ndarray,
    camera: CameraModel,
    R_CL: np.ndarray,
    xj: XJ | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The predicted measurement z_hat (2,) px, H (2,6) and H C Hᵀ (2,2) px² of an
    inverse-depth track, or None if its X is not measurable through the corrected camera
    attitude R = E(δ̂)·R_CL. H = [J_p·R·J, J_p·[p_C]×], J_p the projection's Jacobian in
    F_C, p_C = R·X (E(δ̂+ε) ≈ (I - [ε]×)·E(δ̂): p_C moves by p_C × ε). ``xj``:
    :func:`idp_cartesian` of (y, A_m, R_LA) if already computed."""
    X, J = xj if xj is not None else idp_cartesian(y, A_m, R_LA)
    R = mount_rotation(y[3:]) @ R_CL
    if not (y[2] > 0.0 and measurable(X, R)):
        return None
    z, H_x, _ = camera.h_and_H(X, R)
    H = np.empty((2, 6))
    H[:, :3] = H_x @ J
    H[:, 3:] = (H_x @ R.T) @ skew(R @ X)  # J_p = H_x·Rᵀ
    return z, H, H @ C @ H.T


def idp_update(
    y: np.ndarray,
    C: np.ndarray,
    A_m: np.ndarray,
    R_LA: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    camera: CameraModel,
    R_CL: np.ndarray,
    pre: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, XJ] | None:
    """Eqs. (6)-(8) in Joseph form for an inverse-depth track -> (y, C, :func:`idp_cartesian`
    of the new y), or None if unusable (not measurable, non-finite, a variance not > 0, ρ
    not > 0 or the obstacle behind the camera after). ``pre``: :func:`idp_innovation` if
    already computed."""
    if pre is None:
        pre = idp_innovation(y, C, A_m, R_LA, camera, R_CL)
        if pre is None:
            return None
    z_hat, H, HCHt = pre
    res = _joseph(y, C, H, z_px - z_hat, HCHt, sigma_px * sigma_px)
    if res is None:
        return None
    yn, Cn = res
    if not (np.diag(Cn) > 0.0).all():
        return None
    if not yn[2] > 0.0:
        return None
    xj = idp_cartesian(yn, A_m, R_LA)
    if not R_CL[0] @ xj[0] > MIN_DEPTH_M:
        return None
    return yn, Cn, xj


def idp_position(
    y: np.ndarray, C: np.ndarray, A_m: np.ndarray, R_LA: np.ndarray, xj: XJ | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The relative position x (3,) m and its covariance P = J·C_θφρ·Jᵀ (3,3) m² of an
    inverse-depth track (what the avoider reads). ``xj``: :func:`idp_cartesian` of (y,
    A_m, R_LA) if already computed."""
    X, J = xj if xj is not None else idp_cartesian(y, A_m, R_LA)
    P = J @ C[:3, :3] @ J.T
    return X, 0.5 * (P + P.T)


# ------------------------------------------------------------- the estimator seam
#: the per-track estimators: this module's EKF (default) or filterpy's UKF
#: (:mod:`visavoid.core.ukf_track`)
ESTIMATORS = ("ekf", "ukf")

#: what :meth:`TrackEstimator.innovation` returns: the predicted measurement z_hat (2,) px,
#: an estimator-private term (the EKF's H (2,3); the UKF's sigma points) and the
#: innovation covariance without the measurement noise (2,2) px² (the EKF's H P Hᵀ), to
#: which the z-test (13) adds σ²·I
Innovation = tuple[np.ndarray, np.ndarray, np.ndarray]


class TrackEstimator(Protocol):
    """The steps :class:`Tracker` asks of a per-track estimator. Stateless: each takes a
    track's state and covariance and returns new ones (the tracker commits them at the
    end of a frame, and a track re-expressed in a new frame just rotates its arrays).

    Static model: x (3,) relative position (m) in F_L, P (3,3). Constant velocity: x, the
    obstacle's velocity v (3,) m/s and C (6,6) of [x, v]; its innovation is asked of the
    position block (x, C[:3, :3]). ``pre``: the innovation already computed for the z-test
    (the tracker passes it for the first update of a track in a frame). None from an
    update = unusable (the caller keeps the prediction); from innovation = not measurable.
    """

    name: str

    def predict(
        self, x: np.ndarray, P: np.ndarray, dt_s: float, V_ned_m_s: np.ndarray,
        a_ned_m_s2: np.ndarray, sigma_X: float,
    ) -> tuple[np.ndarray, np.ndarray]: ...  # fmt: skip

    def innovation(
        self, x: np.ndarray, P: np.ndarray, camera: CameraModel, R_CL: np.ndarray
    ) -> Innovation | None: ...

    def update(
        self, x: np.ndarray, P: np.ndarray, z_px: np.ndarray, sigma_px: float,
        camera: CameraModel, R_CL: np.ndarray, pre: Innovation | None = None,
    ) -> tuple[np.ndarray, np.ndarray] | None: ...  # fmt: skip

    def cv_predict(
        self, x: np.ndarray, v: np.ndarray, C: np.ndarray, dt_s: float,
        V_ned_m_s: np.ndarray, a_ned_m_s2: np.ndarray, sigma_X: float, sigma_v: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # fmt: skip

    def cv_update(
        self, x: np.ndarray, v: np.ndarray, C: np.ndarray, z_px: np.ndarray,
        sigma_px: float, camera: CameraModel, R_CL: np.ndarray,
        pre: Innovation | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None: ...  # fmt: skip


class EkfEstimator:
    """This module's EKF as a :class:`TrackEstimator`: the functions above, unchanged."""

    name = "ekf"
    predict = staticmethod(ekf_predict)
    innovation = staticmethod(innovation)
    update = staticmethod(ekf_update)
    cv_predict = staticmethod(cv_predict)
    cv_update = staticmethod(cv_update)


def make_estimator(name: str, camera: CameraModel) -> TrackEstimator:
    """The estimator called ``name`` (one of :data:`ESTIMATORS`). The UKF's module (and
    filterpy, about a second to import) is loaded only when asked for."""
    if name == "ekf":
        return EkfEstimator()
    if name == "ukf":
        from visavoid.core.ukf_track import UkfEstimator

        return UkfEstimator(camera)
    raise InputError(f"estimator: must be one of {ESTIMATORS}, got {name!r}")


# --------------------------------------------------------------------------- tracks
#: miss deletion (Tracker): how far inside the image a prediction must be, and the
#: radius around it within which a measurement or another track explains its absence (px)
MISS_MARGIN_PX = 10.0
MISS_NEAR_PX = 40.0
#: tracks with this many updates are established: kept, as the paper keeps them
MISS_MAX_UPDATES = 10


def _within(z: np.ndarray, camera: CameraModel, margin_px: float) -> bool:
    """Is ideal pixel z (2,) at least margin_px inside the image?"""
    m = margin_px
    return m <= z[0] <= camera.width_px - m and m <= z[1] <= camera.height_px - m


@dataclass
class Track:
    """One obstacle track (mutable, owned by :class:`Tracker`).

    track_id: unique int, in creation order. x: (3,) relative position in F_L (m);
    P: (3,3) its covariance (m²). created_s / last_update_s: vehicle clock (s).
    n_updates: measurement updates so far (the initialising one counts). r0_m: its range
    guess. v: (3,) the obstacle's velocity in F_L (m/s; zero for the static model);
    C: (6,6) covariance of [x, v] for the constant-velocity model (None for static), of
    which P is the position block; or, for an inverse-depth track with mount states, of
    its state y. moving: whether the state has the velocity (``C[3:6, 3:6]``).
    Inverse-depth tracks (mount states, module docstring): y (6,) = [θ, φ, ρ, δ], anchor_m
    (3,) the anchor relative to the vehicle in F_L (m), R_LA (3,3) its frame; x and P are
    derived from them each frame. mount_rad: δ (3,) rad (zero without mount states).
    """

    track_id: int
    x: np.ndarray
    P: np.ndarray
    created_s: float
    last_update_s: float
    n_updates: int
    r0_m: float
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    C: np.ndarray | None = None
    moving: bool = False
    y: np.ndarray | None = None
    anchor_m: np.ndarray | None = None
    R_LA: np.ndarray | None = None
    #: frames in a row in which a measurement fell just outside this idle track's gate
    #: (an outlier, see Tracker's re-opening)
    outlier_frames: int = 0
    missed_frames: int = 0

    @property
    def mount_rad(self) -> np.ndarray:
        """The estimated camera-mount error δ (3,) rad (zeros without mount states)."""
        return self.y[3:] if self.y is not None else np.zeros(3)

    @property
    def velocity_cov(self) -> np.ndarray | None:
        """The covariance (3,3) of the obstacle-velocity estimate, or None if the track
        has no velocity states (static model)."""
        return self.C[3:6, 3:6] if self.moving and self.C is not None else None

    def rotate(self, R_new_old: np.ndarray) -> None:
        """Re-express the track in a new frame: R_new_old (3,3) maps old-frame vectors to
        new-frame ones (x, v rotate; P and C rotate as covariances; an inverse-depth
        track's anchor and anchor frame rotate, its y and C do not)."""
        R = R_new_old
        self.x = R @ self.x
        self.v = R @ self.v
        if self.y is not None:
            assert self.anchor_m is not None and self.R_LA is not None
            self.anchor_m = R @ self.anchor_m
            self.R_LA = R @ self.R_LA
            self.P = R @ self.P @ R.T
        elif self.C is None:
            self.P = R @ self.P @ R.T
        else:
            R6 = np.zeros((6, 6))
            R6[:3, :3] = R
            R6[3:, 3:] = R
            self.C = R6 @ self.C @ R6.T
            self.P = self.C[:3, :3]


@dataclass(frozen=True)
class AssociationResult:
    """What one frame did. ztest: (n_meas, n_tracks) z-test values against the predicted
    tracks (inf where a track cannot be measured); ztest_track_ids: the columns' ids;
    measurement_track_ids: per measurement, the track it updated or started (None if
    none: an outlier, a refused birth or an unusable update); born_ids: tracks started
    this frame; updated_ids: tracks that took a measurement update this frame;
    outliers: measurements dropped as outliers of an idle track (see Tracker);
    dropped_ids: tracks deleted this frame, tentative ones and those the view no longer
    shows (see Tracker); shadowed: measurements neither used nor born because a near
    confirmed track stands on their line of sight."""

    ztest: np.ndarray
    ztest_track_ids: tuple[int, ...]
    measurement_track_ids: tuple[int | None, ...]
    born_ids: tuple[int, ...]
    updated_ids: tuple[int, ...]
    outliers: tuple[int, ...] = ()
    dropped_ids: tuple[int, ...] = ()
    #: measurements in the shadow of a near confirmed track (see Tracker): no birth
    shadowed: tuple[int, ...] = ()
    #: tracks whose covariance was scaled up this frame (see Tracker's re-opening)
    reopened_ids: tuple[int, ...] = ()
    #: measurements of a blob two tracks are predicted inside: used by neither, no birth
    #: (see Tracker's depth order)
    shared: tuple[int, ...] = ()


#: the shadow of a near track is at most this wide (tangent of its half angle, ~27 deg)
SHADOW_HALF_ANGLE_TAN = 0.5
#: depth_order: the nearer track takes a blob unless the far one's z-test is lower by
#: more than this (a likelihood ratio of e): a far sphere larger in the image than a near
#: one nearly in front of it shows as its own disc, and its track explains the blob better
DEPTH_ORDER_MAX_DZ = 2.0
#: re-opening a track scales its covariance by at most this
REOPEN_MAX_SCALE = 100.0


def range_and_sigma(x: np.ndarray, P: np.ndarray) -> tuple[float, float]:
    """The range |x| (m) of a relative position x (3,) and its σ along the line of sight,
    sqrt(x̂ᵀ P x̂) (m), P (3,3) m²; σ is 0 at the origin."""
    r = math.sqrt(float(x @ x))
    xh = x / r if r > 0.0 else x
    return r, math.sqrt(max(0.0, float(xh @ P @ xh)))


#: depth_order: a track's range is known when its σ is at most this fraction of it (σ_r / r,
#: the relative depth σ, as of an inverse depth); a track of a sphere seen without
#: parallax keeps about its prior (163 +- 101 m against the truth's 400). Only a track whose
#: range is known counts as the nearer (the front rule), and such a track takes a blob from
#: one whose range is not (known range first; the class docstring)
KNOWN_RANGE_MAX_RELATIVE_SIGMA = 0.25


def _range_known(rs: tuple[float, float]) -> bool:
    """Is a track's (range m, σ m) known (KNOWN_RANGE_MAX_RELATIVE_SIGMA)?"""
    return rs[1] <= KNOWN_RANGE_MAX_RELATIVE_SIGMA * rs[0]


def _surely_nearer(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Is a (range m, σ m) surely nearer than b: its range plus σ below b's less σ?"""
    return a[0] + a[1] < b[0] - b[1]


def _reopen(tr: Track, scale: float) -> None:
    """Scale a track's covariance by ``scale`` (its position P and, where it has one, the
    full C of its velocity or inverse-depth states); x, y and v stay."""
    if tr.y is not None and tr.C is not None:  # inverse depth: P follows from C
        assert tr.anchor_m is not None and tr.R_LA is not None
        tr.C = tr.C * scale
        tr.x, tr.P = idp_position(tr.y, tr.C, tr.anchor_m, tr.R_LA)
    elif tr.C is not None:  # constant velocity: P is C's position block
        tr.C = tr.C * scale
        tr.P = tr.C[:3, :3]
    else:
        tr.P = tr.P * scale
    tr.x.flags.writeable = False
    tr.P.flags.writeable = False
    tr.outlier_frames = 0


class Tracker:
    """The set of EKF tracks plus z-test association (paper Sec. III.C).

    Parameters (SI): ztest_threshold (gate on eq. 13), sigma_X (process noise, m/√s),
    sigma_r_m (range σ at initialisation), r0_guess_m (one value, or a sequence used in
    track-creation order; beyond its end the last value is reused), assignment
    "one_to_one" (gated linear_sum_assignment on the z-test matrix) or "greedy" (the
    paper's rule (14): each measurement to its least-z-test track, even if another
    measurement already went there), max_tracks (a birth beyond it evicts the track
    updated longest ago), ztest_birth (birth gate, below).

    Births. A measurement that no track takes starts a track (28) — unless its z-test
    with some track that took no measurement this frame is above the gate but at most
    ``ztest_birth`` (default 25; 0, or anything <= the gate, gives the paper's rule).
    Such a measurement is an outlier of that track (a correct pair exceeds the gate of
    3 with probability e^-1.5 ≈ 22% when σ matches the noise, e^-6 ≈ 0.25% at 2x) and
    is dropped: neither update nor birth. Without this, every noise outlier started a
    duplicate track, and the duplicate — with its large covariance — then competed with
    the original for its measurements (seen in the generic scenarios: 5 tracks for 3
    obstacles). A second obstacle seen next to a tracked one still starts its track:
    the tracked one took its own measurement, so it does not shield the other.

    Shadow of a near track (``shadow_range_m`` > 0). A measurement no track takes does not
    start a track either if its line of sight passes within ``shadow_radius_m`` of a
    confirmed track that took no measurement this frame and is nearer than
    ``shadow_range_m``. Close up, a sphere sweeps across the image faster than a converged
    track's prediction follows, and its measurements failed the z-test frame after frame:
    each started a track at r0, far away, and such a duplicate then guided the vehicle
    (seen: 19 tracks of one sphere in one flight, passed at 20 ft). The near track is kept
    and predicted (exact for a static obstacle). Off by default (0); the avoider sets it
    to twice and once its d + margin.

    Front first (``depth_order``). A sphere behind a nearer one shows no blob of its own
    while it is hidden: the one blob there is the near sphere's. When the assignment gives
    a measurement to a track and a confirmed track that took no measurement this frame
    also gates it and is surely nearer (its range plus one σ below the other's range less
    one σ, σ² = x̂ᵀPx̂) and its range known (σ at most KNOWN_RANGE_MAX_RELATIVE_SIGMA of
    it), the nearer track takes it and the far one coasts — unless the far
    track's z-test is lower by more than DEPTH_ORDER_MAX_DZ (a far sphere larger in the
    image than the near one, nearly concentric, shows as its own disc). Without this the
    far track, its prediction a hair closer or its covariance larger, took the near
    sphere's measurements (random layouts: 4-54 association errors a flight, a track
    dragged from one sphere to another). But when the blob's radius is known and both
    tracks are predicted inside it (the other track's z-test within the birth gate: its
    own narrow gate may just miss) at ranges surely apart (by more than their σ summed:
    two spheres, not two tracks of one), the blob is the two spheres' together and neither
    takes it, nor does it start a track (``shared``); both coast. Its centre is then where the
    larger disc is, not the near sphere: under noisy_nav a near sphere in front of a far one
    larger in the image (6 px apart) took 13 of the far one's blobs, and a far sphere wholly
    behind a near one took the near one's blob whenever the near track's gate just missed
    it. Known range first: a blob the assignment gives to a track whose range is not known
    goes to a confirmed idle track whose range is, if that one gates it too (within
    DEPTH_ORDER_MAX_DZ of the first's z-test), the nearer of several first. A young track of
    a sphere hidden behind a tracked one, or merged into its blob, still at its prior
    range with σ 60-300 m, gated the tracked sphere's blob at a z a hair lower than the
    tracked one's and took it (seed 16's layouts 0166 under noisy_nav, 0179 under
    distractors, 0192 miscalibrated, 0221 noisy_nav: one association error each; z
    0.18 against 0.36, 0.20 against 0.33). Two young tracks, neither range known, are
    left to the assignment. Off by default; the avoider turns it on.

    Re-opening (``reopen_frames`` > 0). A confirmed track whose prediction is confidently
    wrong (a range estimate from a short baseline, frozen while the sphere was hidden)
    sees its sphere's measurements land just outside its gate frame after frame: each is
    an outlier, neither update nor birth, so the track never recovers (seen: a sphere 408 m
    ahead estimated at 370 m with σ 8 m, its measurements at z 3-16 for 25 s). After
    ``reopen_frames`` such frames in a row the track's covariance is scaled by
    λ = min(REOPEN_MAX_SCALE, 2 z / gate) for the smallest such z, so that the next
    measurement gates and the estimate moves. 0 = never.

    Tentative tracks. A track with fewer than ``confirm_updates`` measurement updates
    (its birth counts as one) is tentative; one not updated for ``tentative_timeout_s``
    is deleted (a false detection). The avoider does not let a tentative track be
    critical. Confirmed tracks are never deleted (only evicted at max_tracks): the paper
    keeps predicting obstacles that left the view, which is how obstacle 1 is passed.

    Deleting what the view no longer shows (``miss_delete_frames`` > 0). A confirmed track
    with fewer than MISS_MAX_UPDATES updates, predicted at least MISS_MARGIN_PX inside the
    image (ideal pixels, in front of the camera) with no measurement and no other track's
    prediction within MISS_NEAR_PX of its pixel, that many frames in a row, is deleted (in
    ``dropped_ids``): a false detection that reached confirmation. So is such a track
    predicted outside the image (or behind the camera) that many frames in a row: a glimpse
    at the border, too short to say where along its line of sight it is, that the view
    will not tell more of (the distractors preset: a ground box's track, 3 updates in 0.1 s
    at the bottom border, σ 76-90 m along its line of sight, coasted below the view and
    became critical 4-6 s later; waypoint misses of 6-67 ft) -- unless the glimpse did
    place it: a track out of view whose position σ (the largest of P's axes) is at most
    ``miss_keep_sigma_m`` is an obstacle there, and is kept (layout 0189 of seed 16: a
    sphere seen for 1.3 s, σ 6.4 m, left the view during a companion restart's Hold and was
    deleted; passed at 94 ft). A track with more updates is
    an obstacle that was there, kept out of view as the paper keeps obstacle 1; near a
    measurement or another track it may share a blob or hide behind a sphere, and within
    MISS_MARGIN_PX of the border a sphere half out of the image is not measured at its
    predicted centre: those are kept.

    Out of the image. A track predicted outside the image has its z-test with a
    measurement taken also in the plane normal to its line of sight (:func:`bearing_ztest`),
    and the larger of the two counts. The pixel z-test linearises h at the prediction; far
    off the axis H P Hᵀ grows without bound and the gate opened on blobs nowhere near the
    track's bearing (layout 0189 under companion_restart: a track 73° off axis, σ 6.4 m,
    gated a blob 42° from its line of sight at z 2.7 -- 32 in its own plane -- and, the
    nearer track, took another sphere's measurement). In the image the two tests agree
    to first order, and the pixel one is kept alone.

    Motion model (``motion_model``): "static" (the paper's, 3 states) or
    "constant_velocity" (6 states, the module docstring): a new track's velocity is 0
    with σ ``sigma_v_m_s`` (m/s) per axis, and it may change as a white acceleration of
    density ``sigma_accel`` (m/s per √s).

    Estimator (``estimator``): "ekf" (this module's, the default) or "ukf" (filterpy's
    UnscentedKalmanFilter, :mod:`visavoid.core.ukf_track`): same state, models and noise;
    the z-test uses the estimator's own innovation covariance.

    Mount states (``mount_sigma_rad`` > 0; static model, EKF): every track is an
    inverse-depth track that also carries the camera mount's error δ (module docstring),
    prior σ mount_sigma_rad per axis.
    """

    def __init__(
        self,
        camera: CameraModel,
        *,
        ztest_threshold: float,
        sigma_X: float,
        sigma_r_m: float,
        r0_guess_m: float | Sequence[float],
        assignment: str = "one_to_one",
        max_tracks: int = 32,
        ztest_birth: float = 25.0,
        confirm_updates: int = 3,
        tentative_timeout_s: float = 1.0,
        shadow_range_m: float = 0.0,
        shadow_radius_m: float = 0.0,
        motion_model: str = "static",
        sigma_v_m_s: float = 0.0,
        sigma_accel: float = 0.0,
        estimator: str = "ekf",
        mount_sigma_rad: float = 0.0,
        depth_order: bool = False,
        reopen_frames: int = 0,
        miss_delete_frames: int = 0,
        miss_keep_sigma_m: float = 0.0,
    ) -> None:
        if assignment not in ASSIGNMENTS:
            raise InputError(f"assignment: must be one of {ASSIGNMENTS}, got {assignment!r}")
        if motion_model not in MOTION_MODELS:
            raise InputError(f"motion_model: must be one of {MOTION_MODELS}, got {motion_model!r}")
        for name, val in (("sigma_v_m_s", sigma_v_m_s), ("sigma_accel", sigma_accel)):
            if not (math.isfinite(float(val)) and float(val) >= 0.0):
                raise InputError(f"{name}: must be finite and >= 0, got {val}")
        if not (math.isfinite(float(mount_sigma_rad)) and 0.0 <= mount_sigma_rad < 0.2):
            raise InputError(f"mount_sigma_rad: must be within [0, 0.2) rad, got {mount_sigma_rad}")
        if mount_sigma_rad > 0.0 and not mount_states_supported(motion_model, estimator):
            raise InputError(
                "mount_sigma_rad: mount states are the static model's, with the ekf "
                f"(got {motion_model!r}, {estimator!r})"
            )
        #: the per-track steps (:class:`TrackEstimator`): the EKF, or filterpy's UKF
        self.estimator: TrackEstimator = make_estimator(estimator, camera)
        #: σ (rad) of the camera-mount error each track carries as states; > 0 makes every
        #: track an inverse-depth track (module docstring), 0 carries none
        self.mount_sigma_rad = float(mount_sigma_rad)
        self.motion_model = motion_model
        self.moving = motion_model == "constant_velocity"
        self.sigma_v_m_s = float(sigma_v_m_s)
        self.sigma_accel = float(sigma_accel)
        self.camera = camera
        self.ztest_threshold = float(ztest_threshold)
        self.sigma_X = float(sigma_X)
        self.sigma_r_m = float(sigma_r_m)
        r0 = np.atleast_1d(np.asarray(r0_guess_m, dtype=float)).ravel()
        if r0.size == 0 or not (np.isfinite(r0).all() and (r0 > 0).all()):
            raise InputError(f"r0_guess_m: range guesses must be finite and > 0, got {r0_guess_m}")
        self.r0_guess_m = tuple(float(v) for v in r0)
        self.assignment = assignment
        self.max_tracks = int(max_tracks)
        self.ztest_birth = float(ztest_birth)
        self.confirm_updates = int(confirm_updates)
        self.tentative_timeout_s = float(tentative_timeout_s)
        self.miss_delete_frames = int(miss_delete_frames)
        self.miss_keep_sigma_m = float(miss_keep_sigma_m)
        self.shadow_range_m = float(shadow_range_m)
        self.shadow_radius_m = float(shadow_radius_m)
        #: a measurement two tracks gate goes to the surely nearer idle one (class doc)
        self.depth_order = bool(depth_order)
        #: px per rad on the axis (the bearing z-test's measurement noise: σ_px / f)
        self._f = float(min(camera.fx, camera.fy))
        #: outlier frames in a row after which a confirmed track is re-opened (class doc)
        self.reopen_frames = int(reopen_frames)
        self.tracks: list[Track] = []
        self.n_created = 0

    def r0_for_next(self) -> float:
        """The range guess the next new track will get (m)."""
        return self.r0_guess_m[min(self.n_created, len(self.r0_guess_m) - 1)]

    def step(
        self,
        time_s: float,
        dt_s: float,
        V_ned_m_s: np.ndarray,
        a_ned_m_s2: np.ndarray,
        z_px: np.ndarray,
        sigma_px: np.ndarray,
        R_CL: np.ndarray,
        radius_px: np.ndarray | None = None,
    ) -> AssociationResult:
        """Predict every track by dt_s (eqs. 10-11) with the previous own-ship V, a; then
        associate the (N,2) ideal-pixel measurements (σ (N,) px) taken with camera attitude
        R_CL, update matched tracks (6-8), start tracks from unmatched ones (28).
        radius_px (N,): each measurement's blob radius (px; NaN: unknown), or None.

        Inputs must already be validated (the avoider does it). All new states are
        computed on copies and committed at the end, so an exception leaves the tracker
        unchanged.
        """
        n_meas = z_px.shape[0]
        rad = np.full(n_meas, math.nan) if radius_px is None else np.asarray(radius_px, float)
        col_ids = tuple(tr.track_id for tr in self.tracks)
        # ---- prediction (10-11)
        pred: list[tuple[np.ndarray, np.ndarray]] = []
        #: constant-velocity model: the predicted (v, C) of each track
        pred_cv: list[tuple[np.ndarray, np.ndarray]] = []
        est = self.estimator
        mount = self.mount_sigma_rad > 0.0
        #: inverse-depth tracks (mount states): the predicted anchor, C and X, J of each track
        pred_idp: list[tuple[np.ndarray, np.ndarray, XJ]] = []
        for tr in self.tracks:
            if mount:
                assert tr.y is not None and tr.C is not None and tr.anchor_m is not None
                assert tr.R_LA is not None
                if dt_s > 0.0:
                    A, C, xj = idp_predict(
                        tr.y, tr.C, tr.anchor_m, tr.R_LA, dt_s, V_ned_m_s, a_ned_m_s2,
                        self.sigma_X,
                    )  # fmt: skip
                else:
                    A, C = tr.anchor_m, tr.C
                    xj = idp_cartesian(tr.y, A, tr.R_LA)
                pred_idp.append((A, C, xj))
                pred.append(idp_position(tr.y, C, A, tr.R_LA, xj))
            elif self.moving:
                assert tr.C is not None
                if dt_s > 0.0:
                    x, v, C = est.cv_predict(
                        tr.x, tr.v, tr.C, dt_s, V_ned_m_s, a_ned_m_s2, self.sigma_X,
                        self.sigma_accel,
                    )  # fmt: skip
                else:
                    x, v, C = tr.x, tr.v, tr.C
                pred.append((x, C[:3, :3]))
                pred_cv.append((v, C))
            elif dt_s > 0.0:
                pred.append(est.predict(tr.x, tr.P, dt_s, V_ned_m_s, a_ned_m_s2, self.sigma_X))
            else:
                pred.append((tr.x, tr.P))
        n_tr = len(pred)
        # ---- z-test matrix (12-13)
        zt = np.full((n_meas, n_tr), math.inf)
        innovations: list[Innovation | None] = [None] * n_tr
        rays: np.ndarray | None = None  # the measurements' unit rays in F_L, when needed
        if n_meas and n_tr:
            for j, (x, P) in enumerate(pred):
                if mount:
                    tr = self.tracks[j]
                    A, C, xj = pred_idp[j]
                    inn = idp_innovation(tr.y, C, A, tr.R_LA, self.camera, R_CL, xj)
                else:
                    inn = est.innovation(x, P, self.camera, R_CL)
                innovations[j] = inn
                if inn is None:
                    continue
                z_hat, _, HPHt = inn
                outside = not _within(z_hat, self.camera, 0.0)
                for i in range(n_meas):
                    z = ztest_value(z_px[i] - z_hat, HPHt, float(sigma_px[i]))
                    if outside and z <= self.ztest_birth:  # "Out of the image" (class doc)
                        if rays is None:
                            rays = self._rays(z_px, R_CL)
                        z = max(z, bearing_ztest(x, P, rays[i], float(sigma_px[i]) / self._f))
                    zt[i, j] = z
        # ---- assignment
        thr = self.ztest_threshold
        pairs: list[tuple[int, int]] = []  # (measurement, track column), in update order
        if n_meas and n_tr:
            if self.assignment == "one_to_one":
                cost = np.where(zt <= thr, zt, _GATED_COST)
                rows, cols = linear_sum_assignment(cost)
                pairs = [
                    (int(i), int(j)) for i, j in zip(rows, cols, strict=True) if zt[i, j] <= thr
                ]
                pairs.sort()
            else:  # greedy, eq. (14)
                for i in range(n_meas):
                    j = int(np.argmin(zt[i]))
                    if zt[i, j] <= thr:
                        pairs.append((i, j))
        shared: list[int] = []
        if self.depth_order and pairs:
            pairs, shared = self._front_first(pairs, zt, pred, innovations, z_px, rad)
        # ---- updates (6-8); greedy may update one track several times, sequentially
        new_state = list(pred)
        new_cv = list(pred_cv)
        #: inverse-depth tracks: the new (y, C)
        new_idp = (
            [(tr.y, C) for tr, (_, C, _) in zip(self.tracks, pred_idp, strict=True)]
            if mount
            else []
        )
        meas_track: list[int | None] = [None] * n_meas
        matched = [False] * n_meas
        updated: list[int] = []
        fresh = [True] * n_tr  # the stored innovation is still that of new_state[j]
        for i, j in pairs:
            matched[i] = True
            x, P = new_state[j]
            pre = innovations[j] if fresh[j] else None
            fresh[j] = False
            if mount:
                tr = self.tracks[j]
                A = pred_idp[j][0]
                res_i = idp_update(*new_idp[j], A, tr.R_LA, z_px[i], float(sigma_px[i]),
                                   self.camera, R_CL, pre)  # fmt: skip
                if res_i is None:
                    continue
                new_idp[j] = res_i[:2]
                new_state[j] = idp_position(res_i[0], res_i[1], A, tr.R_LA, res_i[2])
            elif self.moving:
                v, C = new_cv[j]
                res_cv = est.cv_update(x, v, C, z_px[i], float(sigma_px[i]), self.camera, R_CL, pre)
                if res_cv is None:
                    continue
                new_state[j] = (res_cv[0], res_cv[2][:3, :3])
                new_cv[j] = (res_cv[1], res_cv[2])
            else:
                res = est.update(x, P, z_px[i], float(sigma_px[i]), self.camera, R_CL, pre)
                if res is None:
                    continue
                new_state[j] = res
            meas_track[i] = self.tracks[j].track_id
            if self.tracks[j].track_id not in updated:
                updated.append(self.tracks[j].track_id)
        # ---- births (28) from unmatched measurements, outliers of idle tracks excepted
        births: list[tuple[int, np.ndarray, np.ndarray, float]] = []
        n_created = self.n_created
        busy = {j for _, j in pairs}
        idle = [j for j in range(n_tr) if j not in busy]
        outliers: list[int] = []
        shadowed: list[int] = []
        near = [
            pred[j][0]
            for j in idle
            if self.tracks[j].n_updates >= self.confirm_updates
            and float(pred[j][0] @ pred[j][0]) < self.shadow_range_m**2
        ]
        #: per idle track column, the smallest z of a measurement dropped as its outlier
        outlier_z: dict[int, float] = {}
        for i in range(n_meas):
            if matched[i] or i in shared:
                continue
            zmin, jmin = min(((zt[i, j], j) for j in idle), default=(math.inf, -1))
            if thr < zmin <= self.ztest_birth and zmin < math.inf:
                outliers.append(i)
                outlier_z[jmin] = min(outlier_z.get(jmin, math.inf), float(zmin))
                continue
            if near and self._in_shadow(z_px[i], R_CL, near):
                shadowed.append(i)
                continue
            r0 = self.r0_guess_m[min(n_created, len(self.r0_guess_m) - 1)]
            x, P = ekf_init(z_px[i], float(sigma_px[i]), r0, self.sigma_r_m, self.camera, R_CL)
            if not (np.isfinite(x).all() and np.isfinite(P).all()):
                continue
            births.append((i, x, P, r0))
            n_created += 1
        # ---- commit
        reopened: list[int] = []
        counts = {tid: 0 for tid in updated}
        for i, _ in pairs:
            tid = meas_track[i]
            if tid is not None:
                counts[tid] += 1
        for k, (tr, (x, P)) in enumerate(zip(self.tracks, new_state, strict=True)):
            if x is not tr.x:  # committed state is read-only: diagnostics hand it out as is
                x.flags.writeable = False
                P.flags.writeable = False
            tr.x, tr.P = x, P
            if mount:
                tr.y, tr.C = new_idp[k]
                tr.anchor_m = pred_idp[k][0]
            elif self.moving:
                tr.v, tr.C = new_cv[k]
            if tr.track_id in counts:
                tr.n_updates += counts[tr.track_id]
                tr.last_update_s = time_s
            tr.outlier_frames = tr.outlier_frames + 1 if k in outlier_z else 0
            if (
                self.reopen_frames > 0
                and tr.outlier_frames >= self.reopen_frames
                and tr.n_updates >= self.confirm_updates
            ):
                _reopen(tr, min(REOPEN_MAX_SCALE, 2.0 * outlier_z[k] / thr))
                reopened.append(tr.track_id)
        # tentative tracks (fewer than confirm_updates updates) not seen for a while are
        # dropped: a false detection or a one-frame glint must not linger as an obstacle
        dropped = [
            tr.track_id
            for tr in self.tracks
            if tr.n_updates < self.confirm_updates
            and time_s - tr.last_update_s > self.tentative_timeout_s
        ]
        # confirmed tracks of few updates predicted well inside the view with no measurement
        # and no other track near their predicted pixel, or outside the view, for
        # miss_delete_frames frames in a row: a false detection confirmed (say a box the
        # detector took for a sphere in three frames), or a glimpse that left the view --
        # deleted (see the class docstring)
        if self.miss_delete_frames > 0:
            dropped += self._misses(counts, z_px, R_CL)
        if dropped:
            self.tracks = [tr for tr in self.tracks if tr.track_id not in dropped]
        born_ids = []
        for i, x, P, r0 in births:
            tid = self.n_created
            self.n_created += 1
            if len(self.tracks) >= self.max_tracks:
                oldest = min(range(len(self.tracks)), key=lambda k: self.tracks[k].last_update_s)
                del self.tracks[oldest]
            x.flags.writeable = False
            P.flags.writeable = False
            track = Track(tid, x, P, time_s, time_s, 1, r0, moving=self.moving)
            if self.moving:
                track.v, track.C = cv_init(x, P, self.sigma_v_m_s)
            if mount:  # an inverse-depth track anchored here (module docstring)
                zi, si = z_px[i], float(sigma_px[i])
                track.y, track.C = idp_init(zi, si, r0, self.sigma_r_m, self.camera, R_CL,
                                            self.mount_sigma_rad)  # fmt: skip
                track.anchor_m, track.R_LA = np.zeros(3), R_CL.T.copy()
                track.x, track.P = idp_position(track.y, track.C, track.anchor_m, track.R_LA)
            self.tracks.append(track)
            meas_track[i] = tid
            born_ids.append(tid)
        return AssociationResult(
            ztest=zt,
            ztest_track_ids=col_ids,
            measurement_track_ids=tuple(meas_track),
            born_ids=tuple(born_ids),
            updated_ids=tuple(updated),
            outliers=tuple(outliers),
            dropped_ids=tuple(dropped),
            shadowed=tuple(shadowed),
            reopened_ids=tuple(reopened),
            shared=tuple(shared),
        )

    def _front_first(
        self,
        pairs: list[tuple[int, int]],
        zt: np.ndarray,
        pred: list[tuple[np.ndarray, np.ndarray]],
        innovations: list,
        z_px: np.ndarray,
        rad: np.ndarray,
    ) -> tuple[list[tuple[int, int]], list[int]]:
        """depth_order (class doc) -> (pairs, the measurements used by neither). ``pairs``
        (measurement, track column); zt (n_meas, n_tracks) z-tests; pred: each track's
        predicted (x (3,) m, P (3,3) m²) in F_L; innovations: each track's (ẑ, H, HPHᵀ) or
        None; z_px (n_meas, 2) ideal px and rad (n_meas,) px (NaN: unknown): the
        measurements and their blobs' radii."""
        rs = [range_and_sigma(x, P) for x, P in pred]
        out: list[tuple[int, int] | None] = list(pairs)
        shared: list[int] = []
        # confirmed tracks whose z-test may still be their own measurement's (an outlier:
        # at most the birth gate)
        reach = max(self.ztest_threshold, self.ztest_birth)
        for n, pair in enumerate(out):
            assert pair is not None
            i, j = pair
            busy = {p[1] for p in out if p is not None}
            others = [
                k
                for k in range(len(pred))
                if k not in busy
                and zt[i, k] <= reach
                and self.tracks[k].n_updates >= self.confirm_updates
            ]
            if not others:
                continue
            if self._inside(j, i, z_px, rad, innovations) and any(
                self._inside(k, i, z_px, rad, innovations)
                and (_surely_nearer(rs[k], rs[j]) or _surely_nearer(rs[j], rs[k]))
                for k in others
            ):  # one blob, two spheres (one surely before the other): the measurement of neither
                out[n] = None
                shared.append(i)
                continue
            nearer = []  # the front rule, and known range first (class doc)
            for k in others:
                if (
                    zt[i, k] <= self.ztest_threshold
                    and _range_known(rs[k])
                    and (_surely_nearer(rs[k], rs[j]) or not _range_known(rs[j]))
                    and zt[i, k] <= zt[i, j] + DEPTH_ORDER_MAX_DZ
                ):
                    nearer.append((rs[k][0], k))
            if nearer:
                out[n] = (i, min(nearer)[1])
        return [p for p in out if p is not None], shared

    def _rays(self, z_px: np.ndarray, R_CL: np.ndarray) -> np.ndarray:
        """Ideal pixels z_px (N,2) -> their unit rays (N,3) in F_L (R_CL (3,3): F_L -> F_C)."""
        n = self.camera.ideal_px_to_normalised(z_px)
        rays_C = np.column_stack([np.ones(len(n)), n])
        rays_C /= np.linalg.norm(rays_C, axis=1, keepdims=True)
        return rays_C @ R_CL

    @staticmethod
    def _inside(j: int, i: int, z_px: np.ndarray, rad: np.ndarray, innovations: list) -> bool:
        """Is track column j predicted inside measurement i's blob (within rad[i] px of
        z_px[i])? False if the blob's radius is not known."""
        inn = innovations[j]
        if inn is None or not math.isfinite(rad[i]):
            return False
        return float(np.linalg.norm(np.asarray(inn[0]) - z_px[i])) < float(rad[i])

    def _misses(self, updated: dict[int, int], z_px: np.ndarray, R_CL: np.ndarray) -> list[int]:
        """Count this frame's misses (class docstring: deleting what the view no longer
        shows) -> the ids of tracks that reached ``miss_delete_frames``. ``updated``: the
        ids updated this frame; z_px (N, 2) ideal px: this frame's measurements."""
        cam = self.camera
        candidate = [
            tr.track_id not in updated and self.confirm_updates <= tr.n_updates < MISS_MAX_UPDATES
            for tr in self.tracks
        ]
        if not any(candidate):  # the usual frame: every track established or just measured
            for tr in self.tracks:
                tr.missed_frames = 0
            return []
        preds = [cam.h(tr.x, R_CL) if measurable(tr.x, R_CL) else None for tr in self.tracks]
        out = []
        for k, tr in enumerate(self.tracks):
            z = preds[k]
            if not candidate[k]:
                tr.missed_frames = 0
                continue
            if z is not None and _within(z, cam, 0.0):
                inside = _within(z, cam, MISS_MARGIN_PX)
                others = [zo for j, zo in enumerate(preds) if j != k and zo is not None]
                near = any(float(np.hypot(*(zo - z))) < MISS_NEAR_PX for zo in (*z_px, *others))
                if not inside or near:  # at the border (half a sphere) or sharing a blob
                    tr.missed_frames = 0
                    continue
            elif self._placed(tr):  # out of view, but placed: an obstacle, kept
                tr.missed_frames = 0
                continue
            tr.missed_frames += 1
            if tr.missed_frames >= self.miss_delete_frames:
                out.append(tr.track_id)
        return out

    def _placed(self, tr: Track) -> bool:
        """Is the track's position σ (the square root of P's largest eigenvalue, m) at most
        ``miss_keep_sigma_m``? (False when that is 0: every glimpse out of view is deleted.)"""
        if self.miss_keep_sigma_m <= 0.0:
            return False
        return float(np.linalg.eigvalsh(tr.P)[-1]) <= self.miss_keep_sigma_m**2

    def _in_shadow(self, z_px: np.ndarray, R_CL: np.ndarray, near: list[np.ndarray]) -> bool:
        """Does the line of sight of ideal pixel z_px (camera attitude R_CL) pass within
        shadow_radius_m of one of the ``near`` relative positions (F_L, m), ahead, and within
        about 27 deg of its bearing (SHADOW_HALF_ANGLE_TAN: a track within d of the
        vehicle would otherwise shadow the whole view)?"""
        cam = self.camera
        ray_C = np.array([1.0, (z_px[0] - cam.cx) / cam.fx, (z_px[1] - cam.cy) / cam.fy])
        ray = R_CL.T @ ray_C
        ray /= math.sqrt(float(ray @ ray))
        for x in near:
            along = float(x @ ray)
            if along <= 0.0:
                continue
            off = x - along * ray
            radius = min(self.shadow_radius_m, SHADOW_HALF_ANGLE_TAN * math.sqrt(float(x @ x)))
            if float(off @ off) < radius * radius:
                return True
        return False
