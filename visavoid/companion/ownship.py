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
- attitude: quaternion slerp between the bracketing samples. A noisy attitude stream
  (its samples scatter about what the body rates predict: ``attitude_noise_rad``) is
  first fused with the rates (a complementary filter, ATT_FILTER_GAIN); the attitude
  error left after it is ``attitude_error_rad``, which the companion adds to its
  measurement noise.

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

from mavlink_bridge.rotations import quat_mul_unit, quat_to_R
from visavoid.core.types import OwnShipState

#: strict mode ignores samples stamped this close before the requested time (s)
STRICT_GUARD_S = 0.0015
#: attitude noise: the samples' scatter about the body rates' prediction is tracked (an
#: exponential mean of the squared residual angle, this weight per sample); once the
#: per-axis noise it gives exceeds ATT_NOISE_MIN_RAD the samples are fused with the rates
#: (a complementary filter of gain ATT_FILTER_GAIN), which cuts white attitude noise to
#: sqrt(k / (2 - k)) = 23 % of it. A clean stream (residuals ~1e-5 rad) is kept as sent.
ATT_NOISE_EMA = 0.05
ATT_NOISE_MIN_RAD = math.radians(0.05)
ATT_FILTER_GAIN = 0.1
#: attitude samples (rate-predicted residuals) before the stream's noise is known
ATT_NOISE_MIN_SAMPLES = 10
#: longest gap between attitude samples (s) across which the filter predicts with rates
ATT_FILTER_MAX_GAP_S = 0.2


class StaleOwnShipError(RuntimeError):
    """No own-ship state can be given for the requested time."""


def _bracket(times: list[float], t: float, n: int | None = None) -> int:
    """Index i with times[i] <= t < times[i+1] among the first n times (default all),
    clamped to [0, n-2]."""
    n = len(times) if n is None else n
    i = bisect.bisect_right(times, t, 0, n) - 1
    return max(0, min(i, n - 2))


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _vec(value, n: int, what: str) -> tuple[float, ...]:
    """A sample's vector as n plain floats (ValueError if it has another length)."""
    out = tuple(float(x) for x in value)
    if len(out) != n:
        raise ValueError(f"{what}: expected {n} values, got {len(out)}")
    return out


class OwnShipHistory:
    """Own-ship samples on the vehicle clock; see the module docstring. Samples are kept
    as plain float tuples (a few dozen a second, read once a frame: numpy's per-call
    overhead would be most of the work)."""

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
        self._pos: list[Vec3] = []
        self._vel: list[Vec3] = []
        self._qt: list[float] = []
        self._q: list[Quat] = []
        self._w: list[Vec3] = []
        self._q_raw: Quat | None = None
        self._att_res2 = 0.0
        self._att_n = 0
        #: attitude_error_rad after each attitude sample (parallel to _qt)
        self._att_err: list[float] = []

    @property
    def attitude_noise_rad(self) -> float:
        """Estimated per-axis noise (1 sigma, rad) of the attitude samples as received."""
        return math.sqrt(self._att_res2 / 6.0) if self._att_n >= ATT_NOISE_MIN_SAMPLES else 0.0

    @property
    def attitude_error_rad(self) -> float:
        """Per-axis attitude error (1 sigma, rad) left in what :meth:`at` gives: the noise
        after the rate fusion, 0 for a clean stream."""
        sig = self.attitude_noise_rad
        if sig <= ATT_NOISE_MIN_RAD:
            return 0.0
        return sig * math.sqrt(ATT_FILTER_GAIN / (2.0 - ATT_FILTER_GAIN))

    def attitude_error_at(self, t_s: float) -> float:
        """attitude_error_rad as it stood after the last attitude sample at or before
        ``t_s`` (vehicle clock): a function of the samples up to a frame's capture time
        only, not of how many later ones have arrived by the time it is processed
        (lockstep determinism). 0 before any sample; NaN while the stream's noise is not
        yet known (fewer than ATT_NOISE_MIN_SAMPLES residuals): a noisy stream's first
        samples are neither measured nor fused, and a frame taken with one carried its
        whole error (seen: 0.5 deg, 5 px, at a track's birth, which then failed every
        z-test)."""
        k = bisect.bisect_right(self._qt, t_s + 1e-9)
        return self._att_err[k - 1] if k > 0 else 0.0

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
        (reboot); a repeated time replaces the sample. ValueError if a vector is not 3 long.
        """
        p = _vec(position_ned_m, 3, "position_ned_m")
        v = _vec(velocity_ned_m_s, 3, "velocity_ned_m_s")
        if not math.isfinite(time_s + sum(p) + sum(v)):
            return
        if self._pt and time_s < self._pt[-1] - 1.0:
            self.clear()
        if self._pt and time_s <= self._pt[-1]:
            if time_s == self._pt[-1]:
                self._pos[-1], self._vel[-1] = p, v  # type: ignore[assignment]
            return
        self._pt.append(float(time_s))
        self._pos.append(p)  # type: ignore[arg-type]
        self._vel.append(v)  # type: ignore[arg-type]
        self._trim(self._pt, self._pos, self._vel)

    def add_attitude(self, time_s: float, q_LB, rates_frd_rad_s=(0.0, 0.0, 0.0)) -> None:
        """Add an attitude sample: q_LB (4,) [w,x,y,z] rotating body FRD into F_L, and the
        body rates (3,) FRD rad/s (used only to extrapolate past the newest sample)."""
        q = _vec(q_LB, 4, "q_LB")
        w = _vec(rates_frd_rad_s, 3, "rates_frd_rad_s")
        if not math.isfinite(sum(w)):
            w = (0.0, 0.0, 0.0)
        n = math.sqrt(sum(c * c for c in q)) if math.isfinite(sum(q)) else 0.0
        if not math.isfinite(time_s) or n < 0.5:
            return
        q = tuple(c / n for c in q)
        if self._qt and time_s < self._qt[-1] - 1.0:
            self.clear()
        if self._qt and time_s <= self._qt[-1]:
            if time_s == self._qt[-1]:
                self._q[-1], self._w[-1] = q, w  # type: ignore[assignment]
            return
        q_store = q
        if self._qt and self._q_raw is not None and time_s - self._qt[-1] <= ATT_FILTER_MAX_GAP_S:
            dt = time_s - self._qt[-1]
            w0 = self._w[-1]
            w_mid = tuple(0.5 * (w0[k] + w[k]) for k in range(3))
            pred_raw = _integrate_rates(self._q_raw, w_mid, dt)  # type: ignore[arg-type]
            res = _angle_between(pred_raw, q)  # type: ignore[arg-type]
            self._att_res2 += ATT_NOISE_EMA * (res * res - self._att_res2)
            self._att_n += 1
            if self.attitude_noise_rad > ATT_NOISE_MIN_RAD:
                pred = _integrate_rates(self._q[-1], w_mid, dt)  # type: ignore[arg-type]
                q_store = slerp(pred, q, ATT_FILTER_GAIN)  # type: ignore[arg-type]
        self._q_raw = q  # type: ignore[assignment]
        self._qt.append(float(time_s))
        self._q.append(q_store)  # type: ignore[arg-type]
        self._w.append(w)  # type: ignore[arg-type]
        known = self._att_n >= ATT_NOISE_MIN_SAMPLES
        self._att_err.append(self.attitude_error_rad if known else math.nan)
        self._trim(self._qt, self._q, self._w, self._att_err)

    def _trim(self, times: list[float], *series: list) -> None:
        cut = bisect.bisect_left(times, times[-1] - self.horizon_s)
        if cut > 0:
            del times[:cut]
            for s in series:
                del s[:cut]

    def _check(self, times: list[float], n: int, t: float, what: str) -> None:
        """The first n samples of ``times`` can give a state at t, else StaleOwnShipError."""
        if n == 0:
            raise StaleOwnShipError(f"no {what} sample yet")
        if t < times[0] - 1e-9:
            raise StaleOwnShipError(f"t={t:.3f} s is before the oldest {what} sample {times[0]}")
        if t > times[n - 1] + self.max_extrapolation_s:
            raise StaleOwnShipError(
                f"newest {what} sample is {t - times[n - 1]:.3f} s older than t={t:.3f} s"
            )

    def _accel(self, t: float, n: int) -> Vec3:
        """Velocity difference across accel_window_s about t, over the first n samples."""
        times = self._pt
        if n < 2:
            return (0.0, 0.0, 0.0)
        lo = bisect.bisect_left(times, t - self.accel_window_s, 0, n)
        hi = bisect.bisect_right(times, t + self.accel_window_s, 0, n) - 1
        lo = max(0, min(lo, n - 2))
        hi = max(lo + 1, min(hi, n - 1))
        dt = times[hi] - times[lo]
        if not dt > 0:
            return (0.0, 0.0, 0.0)
        v0, v1 = self._vel[lo], self._vel[hi]
        return ((v1[0] - v0[0]) / dt, (v1[1] - v0[1]) / dt, (v1[2] - v0[2]) / dt)

    def at(self, time_s: float, strict: bool = False) -> OwnShipState:
        """Own-ship state at vehicle time ``time_s`` (s) -> OwnShipState (F_L NED, SI, R_LB).

        strict: use only samples stamped more than STRICT_GUARD_S before ``time_s``
        (extrapolating from them). In lockstep the samples sent in the same physics step
        as a frame (stamped at its capture time, or up to 1 ms before it since
        time_boot_ms is truncated to whole ms) may or may not have been read when the
        frame is processed; strict makes the answer independent of that race, so
        repeated flights are identical.
        """
        pt, qt = self._pt, self._qt
        n_p, n_q = len(pt), len(qt)
        if strict:
            n_p = bisect.bisect_left(pt, time_s - STRICT_GUARD_S)
            n_q = bisect.bisect_left(qt, time_s - STRICT_GUARD_S)
        self._check(pt, n_p, time_s, "position")
        self._check(qt, n_q, time_s, "attitude")
        a = self._accel(time_s, n_p)
        if n_p == 1 or time_s >= pt[n_p - 1]:
            dt = time_s - pt[n_p - 1]
            p0, v0 = self._pos[n_p - 1], self._vel[n_p - 1]
            p = tuple(p0[k] + v0[k] * dt + 0.5 * a[k] * dt * dt for k in range(3))
            v = tuple(v0[k] + a[k] * dt for k in range(3))
        else:
            i = _bracket(pt, time_s, n_p)
            h = pt[i + 1] - pt[i]
            s = (time_s - pt[i]) / h
            p0, p1, v0, v1 = self._pos[i], self._pos[i + 1], self._vel[i], self._vel[i + 1]
            h00 = 2 * s**3 - 3 * s**2 + 1
            h10 = s**3 - 2 * s**2 + s
            h01 = -2 * s**3 + 3 * s**2
            h11 = s**3 - s**2
            p = tuple(
                h00 * p0[k] + h10 * h * v0[k] + h01 * p1[k] + h11 * h * v1[k] for k in range(3)
            )
            v = tuple((1 - s) * v0[k] + s * v1[k] for k in range(3))
        if n_q == 1 or time_s >= qt[n_q - 1]:
            q = _integrate_rates(self._q[n_q - 1], self._w[n_q - 1], time_s - qt[n_q - 1])
        else:
            j = _bracket(qt, time_s, n_q)
            s = (time_s - qt[j]) / (qt[j + 1] - qt[j])
            q = slerp(self._q[j], self._q[j + 1], min(1.0, max(0.0, s)))
        return OwnShipState(
            time_s=float(time_s),
            position_ned_m=p,
            velocity_ned_m_s=v,
            accel_ned_m_s2=a,
            R_LB=quat_to_R(q),
        )


def slerp(q0: Quat, q1: Quat, s: float) -> Quat:
    """Spherical interpolation of unit quaternions [w,x,y,z] (4-sequences), s in [0, 1]
    -> a unit 4-tuple."""
    dot = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
    if dot < 0.0:
        q1, dot = (-q1[0], -q1[1], -q1[2], -q1[3]), -dot
    if dot > 0.9995:
        q = tuple(a + s * (b - a) for a, b in zip(q0, q1, strict=True))
    else:
        th = math.acos(min(1.0, dot))
        k0, k1 = math.sin((1 - s) * th) / math.sin(th), math.sin(s * th) / math.sin(th)
        q = tuple(k0 * a + k1 * b for a, b in zip(q0, q1, strict=True))
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)  # type: ignore[return-value]


def _angle_between(q0: Quat, q1: Quat) -> float:
    """The rotation angle (rad) between two unit quaternions."""
    dot = abs(sum(a * b for a, b in zip(q0, q1, strict=True)))
    return 2.0 * math.acos(min(1.0, dot))


def _integrate_rates(q: Quat, w_frd: Vec3, dt: float) -> Quat:
    """q_LB advanced by body rates w (rad/s) over dt (s): q ⊗ exp(½·w·dt)."""
    wn = math.sqrt(w_frd[0] ** 2 + w_frd[1] ** 2 + w_frd[2] ** 2)
    ang = wn * dt
    if ang < 1e-12:
        return q
    c, sn = math.cos(ang / 2), math.sin(ang / 2) / wn
    return quat_mul_unit(q, (c, sn * w_frd[0], sn * w_frd[1], sn * w_frd[2]))
