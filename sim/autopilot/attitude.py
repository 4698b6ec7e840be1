"""SET_ATTITUDE_TARGET offboard setpoints (attitude + thrust, body rates + thrust).

What PX4's mavlink receiver takes (handle_message_set_attitude_target), followed here:

* type_mask (ATTITUDE_TARGET_TYPEMASK): with the attitude used (bit 128 clear) the
  quaternion q [w, x, y, z] (body FRD -> NED) is the setpoint; with it ignored and any
  body rate used, the body rates (FRD, rad/s) are; both ignored is invalid. Thrust
  (0..1, MAVLink's normalised collective; bit 64 ignores it, which PX4 does not fly:
  refused) is the thrust as a fraction of full, MPC_THR_HOVER (0.5) of it hovering.
  THRUST_BODY_SET (32, a thrust vector) is refused, as PX4's multicopter ignores it.
* Validity: a finite unit quaternion (norm within 1 +- 0.01, then normalised), finite
  rates within ±MAX_RATE_RAD_S, thrust within [0, 1]; anything else is rejected with a
  reason (never flown, not proof of life).
* Mixing with SET_POSITION_TARGET_LOCAL_NED (PX4's rule): each setpoint message
  publishes its own offboard_control_mode, so the newest message decides what is
  flown (position / velocity / acceleration, or attitude, or rates); either kind is
  proof of life for the offboard timeout.

How it is flown (the decision where the vehicle models only take trajectory
setpoints): the thrust vector the setpoint asks for, specific thrust (thrust /
MPC_THR_HOVER)·g along body -z, plus gravity, is given to the vehicle as an
acceleration-only setpoint with the quaternion's heading, so the attitude loop
(thrust vector -> attitude -> rates -> rotor) tilts the vehicle to the commanded
attitude; the position and velocity loops are not in the path. Unlike PX4, the
rotorcraft's drag feed-forward stays on. Body rates are integrated into an attitude
target from the attitude the vehicle has when rate control starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_bridge import px4
from mavlink_bridge.rotations import quat_mul_unit, quat_to_R
from mavlink_bridge.units import G_M_S2
from sim.vehicle.base import Setpoint

#: PX4's MPC_THR_HOVER: the normalised thrust that hovers
THR_HOVER = 0.5
QUAT_NORM_TOL = 0.01
MAX_RATE_RAD_S = math.radians(720.0)
RATE_BITS = px4.ATT_IGNORE_ROLL_RATE | px4.ATT_IGNORE_PITCH_RATE | px4.ATT_IGNORE_YAW_RATE


class AttitudeRejected(ValueError):
    """A SET_ATTITUDE_TARGET that is not flown; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class AttitudeTarget:
    """One decoded setpoint. q_LB: (w, x, y, z) body FRD -> NED, or None (rates);
    rates_frd_rad_s: body rates (ignored ones 0), or None (attitude); thrust: 0..1;
    time_boot_ms: the sender's stamp."""

    time_boot_ms: int
    q_LB: tuple[float, float, float, float] | None
    rates_frd_rad_s: tuple[float, float, float] | None
    thrust: float


def decode_attitude_target(msg) -> AttitudeTarget:
    """SET_ATTITUDE_TARGET -> :class:`AttitudeTarget`; raises AttitudeRejected."""
    mask = int(msg.type_mask)
    if mask & px4.ATT_THRUST_BODY_SET:
        raise AttitudeRejected("thrust_body not supported")
    if mask & px4.ATT_IGNORE_THROTTLE:
        raise AttitudeRejected("thrust ignored")
    thrust = float(msg.thrust)
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise AttitudeRejected(f"thrust {thrust!r} outside [0, 1]")
    q = rates = None
    if not mask & px4.ATT_IGNORE_ATTITUDE:
        qv = [float(x) for x in msg.q]
        norm = math.sqrt(sum(x * x for x in qv)) if all(math.isfinite(x) for x in qv) else math.nan
        if not abs(norm - 1.0) <= QUAT_NORM_TOL:
            raise AttitudeRejected(f"quaternion norm {norm:.3g} is not 1")
        q = tuple(x / norm for x in qv)
    elif (mask & RATE_BITS) != RATE_BITS:
        r = [float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)]
        for k, bit in enumerate((1, 2, 4)):
            if mask & bit:
                r[k] = 0.0
        if not all(math.isfinite(x) and abs(x) <= MAX_RATE_RAD_S for x in r):
            raise AttitudeRejected(f"body rates {r!r} not finite or too large")
        rates = (r[0], r[1], r[2])
    else:
        raise AttitudeRejected("attitude and body rates both ignored")
    return AttitudeTarget(int(msg.time_boot_ms), q, rates, thrust)  # type: ignore[arg-type]


def thrust_setpoint(q_LB, thrust: float) -> Setpoint:
    """Attitude q_LB [w, x, y, z] + normalised thrust -> the acceleration-only setpoint
    (NED m/s², gravity excluded) whose thrust vector is that attitude's, with its
    heading as the yaw."""
    R = quat_to_R(q_LB)
    f = thrust / THR_HOVER * G_M_S2  # specific thrust along body -z, m/s²
    acc = (-f * R[0, 2], -f * R[1, 2], -f * R[2, 2] + G_M_S2)
    yaw = math.atan2(R[1, 0], R[0, 0])
    return Setpoint(accel_ned_m_s2=(float(acc[0]), float(acc[1]), float(acc[2])), yaw_rad=yaw)


def integrate_rates(q_LB, rates_frd_rad_s, dt_s: float) -> tuple[float, float, float, float]:
    """q_LB advanced by body rates (rad/s) over dt_s (s): q ⊗ exp(ω dt / 2)."""
    w, x, y, z = (float(v) for v in q_LB)
    p, q, r = rates_frd_rad_s
    ang = math.sqrt(p * p + q * q + r * r) * dt_s
    if ang < 1e-12:
        return (w, x, y, z)
    s = math.sin(ang / 2) / (ang / dt_s)
    return quat_mul_unit((w, x, y, z), (math.cos(ang / 2), p * s, q * s, r * s))


__all__ = [
    "AttitudeRejected",
    "AttitudeTarget",
    "decode_attitude_target",
    "integrate_rates",
    "thrust_setpoint",
]


def heading_rad(q_LB) -> float:
    """The yaw (rad) of an attitude quaternion [w, x, y, z] (body FRD -> NED)."""
    w, x, y, z = (float(v) for v in q_LB)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
