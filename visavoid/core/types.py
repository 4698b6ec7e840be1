"""State and measurement types shared by the avoidance core and its callers.

Frames (see ../shared/DESIGN.md): F_L is local NED (m, m/s, m/s²); body is FRD;
``R_LB`` maps body vectors into F_L. Time is the vehicle clock in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Default pixel noise of a detector measurement, 1σ per axis (px).
DEFAULT_SIGMA_PX = 3.0


class InputError(ValueError):
    """Bad input to the avoidance core; the message names the field that was wrong."""


def as_vec3(value: object, name: str) -> np.ndarray:
    """Return ``value`` as a finite float (3,) array, or raise :class:`InputError` naming it."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric 3-vector ({exc})") from None
    if arr.shape != (3,):
        raise InputError(f"{name}: expected shape (3,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: non-finite value {arr.tolist()}")
    return arr


_EYE3 = np.eye(3)


def as_rotation(value: object, name: str, tol: float = 1e-6) -> np.ndarray:
    """Return ``value`` as a finite proper rotation (3,3) array, or raise :class:`InputError`."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric 3x3 matrix ({exc})") from None
    if arr.shape != (3, 3):
        raise InputError(f"{name}: expected shape (3, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: non-finite entries")
    err = float(np.abs(arr @ arr.T - _EYE3).max())
    (a, b, c), (d, e, f), (g, h, i) = arr.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)  # np.linalg.det: 5x
    if err > tol or det < 0.0:
        raise InputError(
            f"{name}: not a proper rotation matrix (|R Rᵀ - I| = {err:.2e}, det = {det:.3g})"
        )
    return arr


@dataclass(frozen=True)
class OwnShipState:
    """Own-ship navigation state at one instant (from the own-ship navigation filter).

    time_s: vehicle clock (s). position_ned_m, velocity_ned_m_s, accel_ned_m_s2: (3,)
    in F_L (NED). R_LB: (3,3) rotation, body FRD -> F_L.
    Construction validates shapes and finiteness and raises :class:`InputError`
    naming the field; the arrays are stored as read-only float copies.
    """

    time_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    R_LB: np.ndarray

    def __post_init__(self) -> None:
        try:
            t = float(self.time_s)
        except (TypeError, ValueError):
            raise InputError(f"OwnShipState.time_s: not a number ({self.time_s!r})") from None
        if not math.isfinite(t):
            raise InputError(f"OwnShipState.time_s: non-finite value {t}")
        object.__setattr__(self, "time_s", t)
        for name in ("position_ned_m", "velocity_ned_m_s", "accel_ned_m_s2"):
            arr = as_vec3(getattr(self, name), f"OwnShipState.{name}").copy()
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        R = as_rotation(self.R_LB, "OwnShipState.R_LB").copy()
        R.flags.writeable = False
        object.__setattr__(self, "R_LB", R)

    @classmethod
    def derived(
        cls,
        time_s: float,
        position_ned_m: np.ndarray,
        velocity_ned_m_s: np.ndarray,
        accel_ned_m_s2: np.ndarray,
        R_LB: np.ndarray,
    ) -> OwnShipState:
        """A state computed from a validated one (the same state in another frame: a
        rotation and a shift of finite vectors), built without repeating the checks,
        which cost 50 µs a frame. Arrays are taken as they are (float (3,) and (3,3)) and
        made read-only."""
        self = object.__new__(cls)
        for name, v in (
            ("position_ned_m", position_ned_m),
            ("velocity_ned_m_s", velocity_ned_m_s),
            ("accel_ned_m_s2", accel_ned_m_s2),
            ("R_LB", R_LB),
        ):
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        object.__setattr__(self, "time_s", float(time_s))
        return self


@dataclass(frozen=True)
class PixelMeasurement:
    """One detected obstacle centre in one camera frame.

    u_px, v_px: raw (distorted) image coordinates as the detector gives them
    (u to the right, v down, origin at the centre of the top-left pixel).
    sigma_px: 1σ detection noise per axis (px) for this measurement, or None to use
    the avoider's configured ``AvoiderConfig.sigma_px``. The tracker's R = σ²·I (px²).
    radius_px: the blob's radius (px; the detector's equivalent diameter / 2), or None
    (unknown, or a blob cut by the border). The tracker uses it to see two tracks
    predicted inside one blob (``Tracker``'s depth order).
    """

    u_px: float
    v_px: float
    sigma_px: float | None = None
    radius_px: float | None = None
