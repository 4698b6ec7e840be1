"""filterpy's UnscentedKalmanFilter as a per-track estimator (``estimator = "ukf"``).

The same state, process model, measurement model and noise as the EKF of
:mod:`visavoid.core.tracker` (which stays the default; see its module docstring and
docs/estimators.md for the comparison): the relative position x (3,) in F_L (static
model) or [x, v] (6,) (constant velocity), the prediction of eqs. (10)-(11) or
:func:`~visavoid.core.tracker.cv_predict` with the same Q, the pinhole projection h of
eq. (5) through the :class:`~visavoid.core.camera.CameraModel` and R = σ_px²·I.

Sigma points: :class:`filterpy.kalman.MerweScaledSigmaPoints` with α = 1, β = 2,
κ = 3 - n (Julier's choice: the points sit at ±√3 σ for either model). The processes are
linear, so the UKF's prediction is the EKF's (to rounding); only the measurement step
differs. With κ = 3 - n and the position first in the state, the 6-state sigma points'
positions are the 3-state ones plus points at the mean whose weights cancel, so the
innovation (z-test) asked of the position block (x, C[:3, :3]) is the one the 6-state
update uses.

The tracker needs of an estimator (:class:`~visavoid.core.tracker.TrackEstimator`):
predictions and innovations of every track before any update (for the z-test), and an
all-or-nothing update (a bad one leaves the track at its prediction). So this is
stateless: one filterpy filter per state size is loaded with a track's (x, P) for each
step and read back, and the tracker commits the results as it does the EKF's.
Measurability: as the EKF's (the mean within 75° of the optical axis), and every sigma
point in front of the camera (h is undefined behind it).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from visavoid.core.camera import MIN_DEPTH_M, CameraModel
from visavoid.core.tracker import Innovation, cv_process_noise, measurable

#: MerweScaledSigmaPoints parameters (module docstring); κ = 3 - n
ALPHA = 1.0
BETA = 2.0


def _sqrt_rows(A: np.ndarray) -> np.ndarray:
    """A matrix U with UᵀU = A (rows: the sigma points' offsets), the transposed lower
    Cholesky factor; for a positive semi-definite A that has none (a constant-velocity
    track with σ_v = 0 has a zero velocity block), the symmetric square root."""
    try:
        return np.linalg.cholesky(A).T
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        if not w.min() >= -1e-9 * max(float(w.max()), 1.0):
            raise
        return (V * np.sqrt(np.clip(w, 0.0, None))).T


def _fx_static(x: np.ndarray, dt: float, V: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Eq. (10): the stationary obstacle seen from the moving vehicle."""
    return x - V * dt - (0.5 * dt * dt) * a


def _fx_cv(s: np.ndarray, dt: float, V: np.ndarray, a: np.ndarray) -> np.ndarray:
    """:func:`~visavoid.core.tracker.cv_predict`'s mean: [x + (v - V)·dt - ½·a·dt², v]."""
    out = s.copy()
    out[:3] = s[:3] + (s[3:] - V) * dt - (0.5 * dt * dt) * a
    return out


def _h(s: np.ndarray, camera: CameraModel, R_CL: np.ndarray) -> np.ndarray:
    """Eq. (5) for one state (its first three entries the relative position): ideal px."""
    return camera.h(s[:3], R_CL)


class UkfEstimator:
    """filterpy's UKF as a :class:`~visavoid.core.tracker.TrackEstimator` (module doc)."""

    name = "ukf"

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera
        self._points = {
            n: MerweScaledSigmaPoints(n, ALPHA, BETA, 3.0 - n, sqrt_method=_sqrt_rows)
            for n in (3, 6)
        }
        self._ukf = {
            n: UnscentedKalmanFilter(
                dim_x=n,
                dim_z=2,
                dt=0.0,
                hx=_h,
                fx=fx,
                points=self._points[n],
                sqrt_fn=_sqrt_rows,
            )
            for n, fx in ((3, _fx_static), (6, _fx_cv))
        }

    # ------------------------------------------------------------------ prediction
    def _predict(self, n, s, C, dt_s, Q, V, a):
        f = self._ukf[n]
        f.x, f.P, f.Q = np.array(s, dtype=float), np.array(C, dtype=float), Q
        f.predict(dt=dt_s, V=V, a=a)
        return f.x.copy(), 0.5 * (f.P + f.P.T)

    def predict(
        self,
        x: np.ndarray,
        P: np.ndarray,
        dt_s: float,
        V_ned_m_s: np.ndarray,
        a_ned_m_s2: np.ndarray,
        sigma_X: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Eqs. (10)-(11) through the unscented transform (exact: the model is linear)."""
        Q = (sigma_X * sigma_X * dt_s) * np.eye(3)
        return self._predict(3, x, P, dt_s, Q, V_ned_m_s, a_ned_m_s2)

    def cv_predict(
        self,
        x: np.ndarray,
        v: np.ndarray,
        C: np.ndarray,
        dt_s: float,
        V_ned_m_s: np.ndarray,
        a_ned_m_s2: np.ndarray,
        sigma_X: float,
        sigma_v: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The constant-velocity prediction through the unscented transform."""
        Q = cv_process_noise(dt_s, sigma_X, sigma_v)
        s, Cp = self._predict(6, np.concatenate([x, v]), C, dt_s, Q, V_ned_m_s, a_ned_m_s2)
        return s[:3], s[3:], Cp

    # ------------------------------------------------------------------ measurement
    def _sigmas(self, n: int, s: np.ndarray, C: np.ndarray, R_CL: np.ndarray):
        """Sigma points of (s, C), or None if the mean is not measurable (as the EKF's) or
        a point is behind the camera, or C has no square root."""
        if not measurable(s[:3], R_CL):
            return None
        try:
            sig = self._points[n].sigma_points(s, C)
        except (np.linalg.LinAlgError, ValueError):
            return None
        if not ((sig[:, :3] @ R_CL[0]) > MIN_DEPTH_M).all():
            return None
        return sig

    def innovation(
        self, x: np.ndarray, P: np.ndarray, camera: CameraModel, R_CL: np.ndarray
    ) -> Innovation | None:
        """(z_hat (2,) px, the sigma points (7,3), P_zz - R (2,2) px²) or None."""
        sig = self._sigmas(3, x, P, R_CL)
        if sig is None:
            return None
        Z = np.array([_h(p, camera, R_CL) for p in sig])
        pts = self._points[3]
        z_hat, Pzz = unscented_transform(Z, pts.Wm, pts.Wc)
        return z_hat, sig, Pzz

    def _update(self, n, s, C, z_px, sigma_px, camera, R_CL, sig):
        f = self._ukf[n]
        f.x, f.P, f.sigmas_f = np.array(s, dtype=float), np.array(C, dtype=float), sig
        try:
            f.update(np.asarray(z_px, dtype=float), R=sigma_px * sigma_px, camera=camera, R_CL=R_CL)
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError):
            return None
        sn, Cn = f.x.copy(), 0.5 * (f.P + f.P.T)
        # the same acceptance as the EKF's Joseph update, and a square root for the next
        # step's sigma points (filterpy's P - K S Kᵀ is not the Joseph form)
        if not math.isfinite(float(sn.sum()) + float(Cn.sum())):
            return None
        dg = np.diag(Cn)
        if not ((dg[:3] > 0.0).all() and (dg[3:] >= 0.0).all()):
            return None
        if not R_CL[0] @ sn[:3] > MIN_DEPTH_M:
            return None
        try:
            _sqrt_rows(Cn)
        except np.linalg.LinAlgError:
            return None
        return sn, Cn

    def update(
        self,
        x: np.ndarray,
        P: np.ndarray,
        z_px: np.ndarray,
        sigma_px: float,
        camera: CameraModel,
        R_CL: np.ndarray,
        pre: Innovation | None = None,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """filterpy's UKF update with R = σ²·I; None if unusable (as the EKF's)."""
        sig = pre[1] if pre is not None else self._sigmas(3, x, P, R_CL)
        if sig is None:
            return None
        return self._update(3, x, P, z_px, sigma_px, camera, R_CL, sig)

    def cv_update(
        self,
        x: np.ndarray,
        v: np.ndarray,
        C: np.ndarray,
        z_px: np.ndarray,
        sigma_px: float,
        camera: CameraModel,
        R_CL: np.ndarray,
        pre: Innovation | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The update of [x, v] (the 6-state sigma points; ``pre``, of the position block,
        is not reused)."""
        s = np.concatenate([x, v])
        sig = self._sigmas(6, s, C, R_CL)
        if sig is None:
            return None
        res = self._update(6, s, C, z_px, sigma_px, camera, R_CL, sig)
        if res is None:
            return None
        sn, Cn = res
        return sn[:3], sn[3:], Cn
