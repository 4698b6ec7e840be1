"""A short own-ship history on the vehicle clock, interpolated at a frame's capture time.

The autopilot streams position/velocity (LOCAL_POSITION_NED, ~30 Hz) and
attitude (ATTITUDE_QUATERNION, ~50 Hz) stamped with its time since boot. A
camera frame carries its own capture time on the same clock, which falls
between (or just after) those samples. :meth:`OwnShipHistory.at` gives the
state at that instant:

- position: cubic Hermite between the bracketing samples (uses both positions
  and velocities, so it is exact for constant acceleration);
- velocity: linear between the bracketing samples;
- acceleration: the velocity difference across the bracketing samples' wider
  neighbourhood (``accel_window_s``, default 0.1 s) — the EKF prediction needs
  only its order of magnitude (½·a·Δt² over a 33 ms frame), and differencing
  works unchanged against a real PX4, whose HIGHRES_IMU rates vary;
- attitude: quaternion slerp between the bracketing samples.

Past the newest sample the state is extrapolated (constant velocity and
acceleration; attitude integrated with the newest body rates) for at most
``max_extrapolation_s``; further out,
or before the oldest sample kept, :class:`StaleOwnShipError` is raised.
Samples older than ``horizon_s`` behind the newest are dropped. A sample whose
time goes backwards (vehicle reboot) clears the history.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from visavoid.types import OwnShipState

#: strict mode ignores samples stamped this close before the requested time (s)
STRICT_GUARD_S = 0.0015


class StaleOwnShipError(RuntimeError):
    """No own-ship state can be given for the requested time."""


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion [w, x, y, z] (body FRD -> F_L) -> (3, 3) R_LB."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions [w,x,y,z], s in [0, 1] -> (4,) unit."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, dot))
    q = (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


def _bracket(times: list[float], t: float) -> int:
    """Index i with times[i] <= t < times[i+1] (clamped to [0, len-2])."""
    i = bisect.bisect_right(times, t) - 1
    return max(0, min(i, len(times) - 2))


class OwnShipHistory:
    """Own-ship samples on the vehicle clock; see the module docstring."""

    def __init__(
        self,
        horizon_s: float = 3.0,
        max_extrapolation_s: float = 0.25,
        accel_window_s: float = 0.1,
    ):
        self.horizon_s = horizon_s
        self.max_extrapolation_s = max_extrapolation_s
        self.accel_window_s = accel_window_s
        self.clear()

    def clear(self) -> None:
        """Forget every sample."""
        self._pt: list[float] = []
        self._pos: list[np.ndarray] = []
        self._vel: list[np.ndarray] = []
        self._qt: list[float] = []
        self._q: list[np.ndarray] = []
        self._w: list[np.ndarray] = []

    @property
    def latest_time_s(self) -> float:
        """Newest sample time (s, vehicle clock) of either stream; -inf if empty."""
        return max(self._pt[-1] if self._pt else -math.inf, self._qt[-1] if self._qt else -math.inf)

    @property
    def latest_position_time_s(self) -> float:
        """Newest position sample time (s, vehicle clock); -inf if none."""
        return self._pt[-1] if self._pt else -math.inf

    def ready(self) -> bool:
        """True once both a position and an attitude sample are held."""
        return bool(self._pt) and bool(self._qt)

    def add_position(self, time_s: float, position_ned_m, velocity_ned_m_s) -> None:
        """Add a position/velocity sample (F_L NED, m and m/s) at vehicle time ``time_s``.

        Non-finite samples are ignored; a time earlier than the newest clears the history
        (reboot); a repeated time replaces the sample.
        """
        p = np.asarray(position_ned_m, dtype=float).reshape(3)
        v = np.asarray(velocity_ned_m_s, dtype=float).reshape(3)
        if not (math.isfinite(time_s) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return
        if self._pt and time_s < self._pt[-1] - 1.0:
            self.clear()
        if self._pt and time_s <= self._pt[-1]:
            if time_s == self._pt[-1]:
                self._pos[-1], self._vel[-1] = p, v
            return
        self._pt.append(float(time_s))
        self._pos.append(p)
        self._vel.append(v)
        self._trim(self._pt, self._pos, self._vel)

    def add_attitude(self, time_s: float, q_LB, rates_frd_rad_s=(0.0, 0.0, 0.0)) -> None:
        """Add an attitude sample: q_LB (4,) [w,x,y,z] rotating body FRD into F_L, and the
        body rates (3,) FRD rad/s (used only to extrapolate past the newest sample)."""
        q = np.asarray(q_LB, dtype=float).reshape(4)
        w = np.asarray(rates_frd_rad_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(w)):
            w = np.zeros(3)
        n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
        if not math.isfinite(time_s) or n < 0.5:
            return
        q = q / n
        if self._qt and time_s < self._qt[-1] - 1.0:
            self.clear()
        if self._qt and time_s <= self._qt[-1]:
            if time_s == self._qt[-1]:
                self._q[-1], self._w[-1] = q, w
            return
        self._qt.append(float(time_s))
        self._q.append(q)
        self._w.append(w)
        self._trim(self._qt, self._q, self._w)

    def _trim(self, times: list[float], *series: list) -> None:
        cut = bisect.bisect_left(times, times[-1] - self.horizon_s)
        if cut > 0:
            del times[:cut]
            for s in series:
                del s[:cut]

    def _check(self, times: list[float], t: float, what: str) -> None:
        if not times:
            raise StaleOwnShipError(f"no {what} sample yet")
        if t < times[0] - 1e-9:
            raise StaleOwnShipError(f"t={t:.3f} s is before the oldest {what} sample {times[0]}")
        if t > times[-1] + self.max_extrapolation_s:
            raise StaleOwnShipError(
                f"newest {what} sample is {t - times[-1]:.3f} s older than t={t:.3f} s"
            )

    def _accel(self, t: float) -> np.ndarray:
        times = self._pt
        if len(times) < 2:
            return np.zeros(3)
        lo = bisect.bisect_left(times, t - self.accel_window_s)
        hi = bisect.bisect_right(times, t + self.accel_window_s) - 1
        lo = max(0, min(lo, len(times) - 2))
        hi = max(lo + 1, min(hi, len(times) - 1))
        dt = times[hi] - times[lo]
        return (self._vel[hi] - self._vel[lo]) / dt if dt > 0 else np.zeros(3)

    def at(self, time_s: float, strict: bool = False) -> OwnShipState:
        """Own-ship state at vehicle time ``time_s`` (s) -> OwnShipState (F_L NED, SI, R_LB).

        strict: use only samples stamped more than STRICT_GUARD_S before ``time_s``
        (extrapolating from them). In lockstep the samples sent in the same physics step
        as a frame (stamped at its capture time, or up to 1 ms before it since
        time_boot_ms is truncated to whole ms) may or may not have been read when the
        frame is processed; strict makes the answer independent of that race, so
        repeated flights are identical.
        """
        if strict:
            return self._strict_view(time_s - STRICT_GUARD_S).at(time_s)
        self._check(self._pt, time_s, "position")
        self._check(self._qt, time_s, "attitude")
        a = self._accel(time_s)
        pt = self._pt
        if len(pt) == 1 or time_s >= pt[-1]:
            dt = time_s - pt[-1]
            p = self._pos[-1] + self._vel[-1] * dt + 0.5 * a * dt * dt
            v = self._vel[-1] + a * dt
        else:
            i = _bracket(pt, time_s)
            h = pt[i + 1] - pt[i]
            s = (time_s - pt[i]) / h
            p0, p1, v0, v1 = self._pos[i], self._pos[i + 1], self._vel[i], self._vel[i + 1]
            h00 = 2 * s**3 - 3 * s**2 + 1
            h10 = s**3 - 2 * s**2 + s
            h01 = -2 * s**3 + 3 * s**2
            h11 = s**3 - s**2
            p = h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1
            v = (1 - s) * v0 + s * v1
        qt = self._qt
        if len(qt) == 1 or time_s >= qt[-1]:
            q = _integrate_rates(self._q[-1], self._w[-1], time_s - qt[-1])
        else:
            j = _bracket(qt, time_s)
            s = (time_s - qt[j]) / (qt[j + 1] - qt[j])
            q = slerp(self._q[j], self._q[j + 1], min(1.0, max(0.0, s)))
        return OwnShipState(
            time_s=float(time_s),
            position_ned_m=p,
            velocity_ned_m_s=v,
            accel_ned_m_s2=a,
            R_LB=quat_to_R(q),
        )

    def _strict_view(self, time_s: float) -> OwnShipHistory:
        v = OwnShipHistory(self.horizon_s, self.max_extrapolation_s, self.accel_window_s)
        i = bisect.bisect_left(self._pt, time_s)
        j = bisect.bisect_left(self._qt, time_s)
        v._pt, v._pos, v._vel = self._pt[:i], self._pos[:i], self._vel[:i]
        v._qt, v._q, v._w = self._qt[:j], self._q[:j], self._w[:j]
        return v


def _integrate_rates(q: np.ndarray, w_frd: np.ndarray, dt: float) -> np.ndarray:
    """q_LB advanced by body rates w (rad/s) over dt (s): q ⊗ exp(½·w·dt)."""
    ang = float(np.linalg.norm(w_frd)) * dt
    if ang < 1e-12:
        return q
    axis = w_frd / np.linalg.norm(w_frd)
    dq = np.concatenate(([math.cos(ang / 2)], math.sin(ang / 2) * axis))
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = dq
    out = np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )
    return out / np.linalg.norm(out)
