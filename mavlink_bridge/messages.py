"""Typed, validated encode/decode of the MAVLink messages visavoid uses.

Two directions:

* SET_POSITION_TARGET_LOCAL_NED (companion -> vehicle): :func:`encode_setpoint`
  builds one from a :class:`PositionTarget`; :func:`decode_setpoint` validates one
  the way PX4's offboard mode does and raises :class:`SetpointRejected` (with a
  reason for STATUSTEXT) for anything PX4 would drop.
* State messages (vehicle -> companion): :func:`decode_state` turns HEARTBEAT,
  LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ATTITUDE, HIGHRES_IMU, ODOMETRY,
  GLOBAL_POSITION_INT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION,
  POSITION_TARGET_LOCAL_NED, COMMAND_ACK, STATUSTEXT and TIMESYNC into small frozen
  dataclasses with SI units in the field names; other messages give ``None``.

type_mask semantics (DESIGN.md, MAVLink POSITION_TARGET_TYPEMASK): a field is used
unless its ignore bit is set — position 1/2/4, velocity 8/16/32, acceleration
64/128/256, FORCE 512, yaw 1024, yaw rate 2048. Accepted combinations
(DESIGN.md), per axis as PX4's position controller takes them (an ignored
component is NaN there): position; velocity; acceleration; position+velocity;
velocity+acceleration; position+velocity+acceleration. North and east must use the
same combination (PX4 pairs x and y); down may differ, so "velocity north/east,
position down" (hold the height) is accepted. FORCE with an acceleration, frames
other than LOCAL_NED (1) and BODY_NED (8), an axis with no setpoint, and
non-finite or absurd used fields are rejected. Timestamps are the vehicle clock
(time since boot).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.units import G_M_S2

# ---- type_mask bits ----------------------------------------------------------
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
IGNORE_POSITION = IGNORE_PX | IGNORE_PY | IGNORE_PZ
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCEL = IGNORE_AX | IGNORE_AY | IGNORE_AZ
SUPPORTED_FRAMES = (px4.MAV_FRAME_LOCAL_NED, px4.MAV_FRAME_BODY_NED)

# Bounds beyond which a used field is "absurd" and the setpoint is dropped.
MAX_POSITION_M = 100_000.0
MAX_SPEED_M_S = 150.0
MAX_ACCEL_M_S2 = 50.0
MAX_YAW_RAD = 4 * math.pi
MAX_YAW_RATE_RAD_S = 20.0

MS_PER_S = 1000.0
MM_PER_M = 1000.0
CM_PER_M = 100.0
DEGE7 = 1e7
MILLI_G_TO_M_S2 = G_M_S2 / 1000.0


class SetpointRejected(ValueError):
    """A SET_POSITION_TARGET_LOCAL_NED that must not be flown. ``reason`` is short
    text for a STATUSTEXT; ``proof_of_life`` says whether it still refreshes the
    offboard stream timer (never, for anything rejected here)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason
        self.proof_of_life = False


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PositionTarget:
    """A decoded/encodable offboard setpoint (SI); ``None`` marks an unused part, a NaN
    component an unused axis of a part (see the module doc for what may be mixed).

    time_boot_ms: sender's stamp on the vehicle clock, ms.
    frame: MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_BODY_NED (8).
    position_m, velocity_m_s, accel_m_s2: (north, east, down) in ``frame``.
    yaw_rad, yaw_rate_rad_s: heading target and rate, rad and rad/s.
    """

    time_boot_ms: int
    position_m: Vec3 | None = None
    velocity_m_s: Vec3 | None = None
    accel_m_s2: Vec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    frame: int = px4.MAV_FRAME_LOCAL_NED
    target_system: int = 0
    target_component: int = 0

    @property
    def type_mask(self) -> int:
        """The MAVLink type_mask for the parts that are set."""
        m = 0
        for v, bits in (
            (self.position_m, (IGNORE_PX, IGNORE_PY, IGNORE_PZ)),
            (self.velocity_m_s, (IGNORE_VX, IGNORE_VY, IGNORE_VZ)),
            (self.accel_m_s2, (IGNORE_AX, IGNORE_AY, IGNORE_AZ)),
        ):
            for i, b in enumerate(bits):
                if v is None or math.isnan(v[i]):
                    m |= b
        if self.yaw_rad is None:
            m |= IGNORE_YAW
        if self.yaw_rate_rad_s is None:
            m |= IGNORE_YAW_RATE
        return m


def _vec(v: Vec3 | None) -> Vec3:
    """A part's fields on the wire: 0 where unused (its ignore bit says so)."""
    if v is None:
        return (0.0, 0.0, 0.0)
    return tuple(0.0 if math.isnan(float(x)) else float(x) for x in v)  # type: ignore[return-value]


def encode_setpoint(sp: PositionTarget) -> mavlink2.MAVLink_set_position_target_local_ned_message:
    """PositionTarget -> SET_POSITION_TARGET_LOCAL_NED (validated first: the same rules
    the vehicle applies, so a bad setpoint fails here, at the sender, with the reason).
    Raises SetpointRejected."""
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        int(sp.time_boot_ms) & 0xFFFFFFFF,
        sp.target_system,
        sp.target_component,
        sp.frame,
        sp.type_mask,
        *_vec(sp.position_m),
        *_vec(sp.velocity_m_s),
        *_vec(sp.accel_m_s2),
        0.0 if sp.yaw_rad is None else float(sp.yaw_rad),
        0.0 if sp.yaw_rate_rad_s is None else float(sp.yaw_rate_rad_s),
    )
    decode_setpoint(msg)
    return msg


#: per-axis (position, velocity, acceleration) used -> name (DESIGN.md's accepted list)
AXIS_COMBINATIONS = {
    (True, False, False): "position",
    (False, True, False): "velocity",
    (False, False, True): "acceleration",
    (True, True, False): "position+velocity",
    (False, True, True): "velocity+acceleration",
    (True, True, True): "position+velocity+acceleration",
}
AXES = ("north", "east", "down")


def _group(msg, names: tuple[str, str, str], bits: tuple[int, int, int], what: str, limit: float):
    """A part's components, NaN where the ignore bit is set; None if all are."""
    used = [not (msg.type_mask & b) for b in bits]
    if not any(used):
        return None
    v = tuple(float(getattr(msg, n)) if u else math.nan for n, u in zip(names, used, strict=True))
    if not all(math.isfinite(x) for x, u in zip(v, used, strict=True) if u):
        raise SetpointRejected(f"{what} not finite: {v}")
    if max(abs(x) for x, u in zip(v, used, strict=True) if u) > limit:
        raise SetpointRejected(f"{what} beyond {limit:g}: {v}")
    return v


def axis_combinations(
    pos: Sequence[float] | None, vel: Sequence[float] | None, acc: Sequence[float] | None
) -> tuple[str, str, str]:
    """Parts (each a 3-sequence with NaN for an unused axis, or None) -> the accepted
    combination's name per axis (north, east, down). Raises SetpointRejected naming the
    axis when one has no setpoint or an unaccepted one, or north and east differ."""
    names = []
    for i, axis in enumerate(AXES):
        used = tuple(v is not None and not math.isnan(v[i]) for v in (pos, vel, acc))
        if not any(used):
            raise SetpointRejected(
                "all setpoint groups ignored" if pos is vel is acc is None
                else f"axis {axis} has no setpoint"
            )  # fmt: skip
        name = AXIS_COMBINATIONS.get(used)
        if name is None:
            raise SetpointRejected(
                f"axis {axis}: position+acceleration without velocity unsupported"
            )
        names.append(name)
    if names[0] != names[1]:
        raise SetpointRejected(
            f"north ({names[0]}) and east ({names[1]}) must use the same parts (PX4 pairs x, y)"
        )
    return names[0], names[1], names[2]


def decode_setpoint(
    msg, own_system: int | None = None, own_component: int | None = None
) -> PositionTarget:
    """Validate a SET_POSITION_TARGET_LOCAL_NED as PX4 offboard does -> PositionTarget.

    own_system/own_component: the receiver's ids; when given, target ids must match
    or be 0. Raises SetpointRejected with the reason otherwise.
    """
    if own_system is not None and msg.target_system not in (0, own_system):
        raise SetpointRejected(f"target_system {msg.target_system} is not {own_system}")
    if own_component is not None and msg.target_component not in (0, own_component):
        raise SetpointRejected(f"target_component {msg.target_component} is not {own_component}")
    if msg.coordinate_frame not in SUPPORTED_FRAMES:
        raise SetpointRejected(f"unsupported frame {msg.coordinate_frame}")
    if msg.type_mask & FORCE_SET:
        raise SetpointRejected("FORCE setpoints unsupported")
    pos = _group(
        msg, ("x", "y", "z"), (IGNORE_PX, IGNORE_PY, IGNORE_PZ), "position", MAX_POSITION_M
    )
    vel = _group(
        msg, ("vx", "vy", "vz"), (IGNORE_VX, IGNORE_VY, IGNORE_VZ), "velocity", MAX_SPEED_M_S
    )
    acc = _group(
        msg,
        ("afx", "afy", "afz"),
        (IGNORE_AX, IGNORE_AY, IGNORE_AZ),
        "acceleration",
        MAX_ACCEL_M_S2,
    )
    axis_combinations(pos, vel, acc)
    yaw = None
    if not msg.type_mask & IGNORE_YAW:
        yaw = float(msg.yaw)
        if not math.isfinite(yaw) or abs(yaw) > MAX_YAW_RAD:
            raise SetpointRejected(f"yaw invalid: {yaw}")
    yaw_rate = None
    if not msg.type_mask & IGNORE_YAW_RATE:
        yaw_rate = float(msg.yaw_rate)
        if not math.isfinite(yaw_rate) or abs(yaw_rate) > MAX_YAW_RATE_RAD_S:
            raise SetpointRejected(f"yaw_rate invalid: {yaw_rate}")
    return PositionTarget(
        time_boot_ms=int(msg.time_boot_ms),
        position_m=pos,
        velocity_m_s=vel,
        accel_m_s2=acc,
        yaw_rad=yaw,
        yaw_rate_rad_s=yaw_rate,
        frame=int(msg.coordinate_frame),
        target_system=int(msg.target_system),
        target_component=int(msg.target_component),
    )


# ---- state messages ------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    """HEARTBEAT from a component; ``mode`` is the decoded PX4 mode or None."""

    system: int
    component: int
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        """SAFETY_ARMED flag."""
        return bool(self.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> px4.Px4Mode | None:
        """The PX4 mode when custom mode is enabled and the autopilot is PX4, else None."""
        if self.autopilot != px4.MAV_AUTOPILOT_PX4:
            return None
        if not self.base_mode & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        try:
            return px4.mode_from_custom(self.custom_mode)
        except px4.ModeError:
            return None


@dataclass(frozen=True)
class LocalPositionNed:
    """LOCAL_POSITION_NED: position/velocity in F_L (NED), SI; time on the vehicle clock."""

    time_boot_ms: int
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3


@dataclass(frozen=True)
class AttitudeQuaternion:
    """ATTITUDE_QUATERNION: q_LB [w, x, y, z] body FRD -> NED, body rates FRD rad/s."""

    time_boot_ms: int
    q_LB: tuple[float, float, float, float]
    rates_frd_rad_s: Vec3


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE: ZYX Euler angles rad and body rates FRD rad/s."""

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_frd_rad_s: Vec3


@dataclass(frozen=True)
class HighresImu:
    """HIGHRES_IMU: specific force (accelerometer, gravity included) and gyro in body FRD.

    Kinematic acceleration in F_L is R_LB @ specific_force_frd_m_s2 + (0, 0, g).
    """

    time_usec: int
    specific_force_frd_m_s2: Vec3
    gyro_frd_rad_s: Vec3
    pressure_alt_m: float


@dataclass(frozen=True)
class Odometry:
    """ODOMETRY (frame LOCAL_NED, child BODY_FRD): pose in F_L; velocity in the child
    frame (body FRD) as the MAVLink spec defines it."""

    time_usec: int
    position_ned_m: Vec3
    q_LB: tuple[float, float, float, float]
    velocity_frd_m_s: Vec3
    rates_frd_rad_s: Vec3


@dataclass(frozen=True)
class GlobalPositionInt:
    """GLOBAL_POSITION_INT in SI: lat/lon deg, altitude m MSL and above home, NED velocity."""

    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    relative_alt_m: float
    velocity_ned_m_s: Vec3
    heading_deg: float | None


@dataclass(frozen=True)
class HomePosition:
    """HOME_POSITION: geodetic home (deg, m MSL) and its local position in F_L (m)."""

    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    position_ned_m: Vec3


@dataclass(frozen=True)
class SysStatus:
    """SYS_STATUS sensor bitmasks (MAV_SYS_STATUS_SENSOR)."""

    present: int
    enabled: int
    health: int

    @property
    def armable(self) -> bool:
        """PREARM_CHECK present and healthy (how MAVSDK decides is_armable)."""
        bit = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        return bool(self.present & bit) and bool(self.health & bit)


@dataclass(frozen=True)
class ExtendedSysState:
    """EXTENDED_SYS_STATE: landed_state (MAV_LANDED_STATE)."""

    landed_state: int


@dataclass(frozen=True)
class PositionTargetLocalNedEcho:
    """POSITION_TARGET_LOCAL_NED: the setpoint the vehicle is flying (used parts only)."""

    time_boot_ms: int
    type_mask: int
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    accel_ned_m_s2: Vec3


@dataclass(frozen=True)
class CommandAck:
    """COMMAND_ACK: command id and MAV_RESULT."""

    command: int
    result: int

    @property
    def accepted(self) -> bool:
        """True for MAV_RESULT_ACCEPTED."""
        return self.result == px4.MAV_RESULT_ACCEPTED


@dataclass(frozen=True)
class StatusText:
    """STATUSTEXT: severity (MAV_SEVERITY) and text."""

    severity: int
    text: str


@dataclass(frozen=True)
class Timesync:
    """TIMESYNC: tc1_ns (0 in a request), ts1_ns (requester's time)."""

    tc1_ns: int
    ts1_ns: int

    @property
    def is_request(self) -> bool:
        """A request has tc1 = 0."""
        return self.tc1_ns == 0


def _t3(a, b, c, scale: float = 1.0) -> Vec3:
    return (float(a) * scale, float(b) * scale, float(c) * scale)


def decode_state(msg) -> object | None:
    """A pymavlink message -> its typed state dataclass (see module doc), or None."""
    t = msg.get_type()
    if t == "HEARTBEAT":
        return Heartbeat(
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            msg.type,
            msg.autopilot,
            msg.base_mode,
            msg.custom_mode,
            msg.system_status,
        )
    if t == "LOCAL_POSITION_NED":
        return LocalPositionNed(
            msg.time_boot_ms, _t3(msg.x, msg.y, msg.z), _t3(msg.vx, msg.vy, msg.vz)
        )
    if t == "ATTITUDE_QUATERNION":
        return AttitudeQuaternion(
            msg.time_boot_ms,
            (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4)),
            _t3(msg.rollspeed, msg.pitchspeed, msg.yawspeed),
        )
    if t == "ATTITUDE":
        return Attitude(
            msg.time_boot_ms,
            float(msg.roll),
            float(msg.pitch),
            float(msg.yaw),
            _t3(msg.rollspeed, msg.pitchspeed, msg.yawspeed),
        )
    if t == "HIGHRES_IMU":
        return HighresImu(
            msg.time_usec,
            _t3(msg.xacc, msg.yacc, msg.zacc),
            _t3(msg.xgyro, msg.ygyro, msg.zgyro),
            float(msg.pressure_alt),
        )
    if t == "ODOMETRY":
        return Odometry(
            msg.time_usec,
            _t3(msg.x, msg.y, msg.z),
            tuple(float(v) for v in msg.q),  # type: ignore[arg-type]
            _t3(msg.vx, msg.vy, msg.vz),
            _t3(msg.rollspeed, msg.pitchspeed, msg.yawspeed),
        )
    if t == "GLOBAL_POSITION_INT":
        return GlobalPositionInt(
            msg.time_boot_ms,
            msg.lat / DEGE7,
            msg.lon / DEGE7,
            msg.alt / MM_PER_M,
            msg.relative_alt / MM_PER_M,
            _t3(msg.vx, msg.vy, msg.vz, 1.0 / CM_PER_M),
            None if msg.hdg == 65535 else msg.hdg / CM_PER_M,
        )
    if t == "HOME_POSITION":
        return HomePosition(
            msg.latitude / DEGE7,
            msg.longitude / DEGE7,
            msg.altitude / MM_PER_M,
            _t3(msg.x, msg.y, msg.z),
        )
    if t == "SYS_STATUS":
        return SysStatus(
            msg.onboard_control_sensors_present,
            msg.onboard_control_sensors_enabled,
            msg.onboard_control_sensors_health,
        )
    if t == "EXTENDED_SYS_STATE":
        return ExtendedSysState(msg.landed_state)
    if t == "POSITION_TARGET_LOCAL_NED":
        return PositionTargetLocalNedEcho(
            msg.time_boot_ms,
            msg.type_mask,
            _t3(msg.x, msg.y, msg.z),
            _t3(msg.vx, msg.vy, msg.vz),
            _t3(msg.afx, msg.afy, msg.afz),
        )
    if t == "COMMAND_ACK":
        return CommandAck(msg.command, msg.result)
    if t == "STATUSTEXT":
        text = msg.text
        if isinstance(text, bytes):
            text = text.decode("utf-8", "replace")
        return StatusText(msg.severity, text.rstrip("\x00"))
    if t == "TIMESYNC":
        return Timesync(int(msg.tc1), int(msg.ts1))
    return None
