"""PX4-style autopilot shim: the vehicle side of MAVLink, on the sim clock.

What it does, following PX4 (DESIGN.md "MAVLink interface"):

* HEARTBEAT 1 Hz from sysid/compid 1/1: autopilot PX4 (12), type from the scenario,
  base_mode/custom_mode of the current mode, system_status STANDBY / ACTIVE /
  CRITICAL (failsafe); plus one at once on every mode or arming change (so a
  client sees a failsafe without waiting for the next 1 Hz tick).
* Modes: POSCTL and AUTO.LOITER (both: position hold), OFFBOARD, AUTO.TAKEOFF,
  AUTO.LAND, AUTO.RTL (PX4's default return: climb to RTL_RETURN_ALT above home if
  lower, fly to above home at MPC_XY_CRUISE, land there and disarm; refused on the
  ground), AUTO.MISSION (the uploaded plan, armed only: a mission started landed takes
  off first; waypoints flown rest to rest at MPC_XY_CRUISE or the plan's
  DO_CHANGE_SPEED, MISSION_CURRENT and MISSION_ITEM_REACHED as it goes; a land item
  lands and disarms; at the end it holds). Manual-input modes (MANUAL, STABILIZED,
  ACRO, ALTCTL) and AUTO.READY are refused with TEMPORARILY_REJECTED and a STATUSTEXT
  (no RC), as PX4 refuses them without RC.
* Mission protocol (:mod:`sim.autopilot.mission`): upload, download, clear and set-current
  of the mission plan; upload, download and clear of the geofence and rally plans.
* Geofence (:mod:`sim.autopilot.fence`): checked every 200 ms of sim time while armed and
  in the air; a breach says "Geofence violated" and takes GF_ACTION (1 warning, the
  default; 2 Hold; 3 Return; 5 Land; 0 none). Return flies to home or the closest
  rally point by RTL_TYPE (0 closest of home and rally points; 1 rally point first).
* Orbit (:mod:`sim.autopilot.orbit`): MAV_CMD_DO_ORBIT (34), armed and in the air, flies
  PX4's multicopter Orbit mode (reported POSCTL / sub-mode ORBIT): a straight
  approach to the circle if it is off it, then round it; it ends in Hold after
  param4 turns (0: never).
* Attitude offboard (:mod:`sim.autopilot.attitude`): SET_ATTITUDE_TARGET (attitude +
  thrust, or body rates + thrust) is a setpoint like SET_POSITION_TARGET_LOCAL_NED
  (proof of life, target check); the newest setpoint message decides what OFFBOARD
  flies, as in PX4.
* Start mode (decision): a ground start is disarmed in AUTO.LOITER; an airborne
  start is armed in POSCTL — a pilot cruising in position mode: the vehicle keeps
  its start velocity until a client switches mode (Hold stops it; OFFBOARD flies
  setpoints).
* Arming (COMPONENT_ARM_DISARM): arming is accepted (already armed: accepted, no
  change); disarming in the air is TEMPORARILY_REJECTED unless forced (21196).
* OFFBOARD: entry needs the newest valid SET_POSITION_TARGET_LOCAL_NED to be younger
  than COM_OF_LOSS_T (sim time), else TEMPORARILY_REJECTED. In OFFBOARD, a stream gap
  longer than COM_OF_LOSS_T switches to the loss action (default Hold = AUTO.LOITER;
  ``posctl`` and ``land`` selectable), flags failsafe (system_status CRITICAL until
  the next accepted mode change) and says so in a STATUSTEXT.
* Setpoints: validated by :func:`mavlink_bridge.messages.decode_setpoint`; each axis
  is flown by itself as PX4 does (velocity north/east with a position down, say),
  north and east alike. Rejected
  ones (NaN/inf/absurd fields, FORCE, unsupported frame, bad type_mask) are never
  flown, are not proof of life, and raise a (rate-limited) STATUSTEXT; ones for
  another system/component are silently ignored (counted), as PX4 does. BODY_NED
  setpoints are rotated by the current heading (position = offset from the current
  position) into F_L.
* Latency: a setpoint takes effect at sim time ``min(stamp, now) + latency_s`` (never
  before it arrived): ``stamp`` is its time_boot_ms on the vehicle clock; stamps from
  a client on another clock (later than now) are taken as "now". The pipelined
  lockstep (:mod:`sim.flights.serve`) handles setpoints after the sim has run ahead of the
  frame they answer; it sets ``stamp_ceiling_s`` to that frame's capture time, which
  then replaces "now" in the clamp, so the effect time is the one strict lockstep
  gives (the frame's time + latency_s), not the arrival time.
* Commands answered with COMMAND_ACK: ARM_DISARM, DO_SET_MODE (and the SET_MODE
  message), NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_REPOSITION (192: Hold,
  flying straight to the point, as QGroundControl's "Go to location"), REQUEST_MESSAGE (512),
  SET_MESSAGE_INTERVAL (511), REQUEST_AUTOPILOT_CAPABILITIES (520), GET_HOME_POSITION
  (410); anything else UNSUPPORTED. COMMAND_INT is handled as COMMAND_LONG. Commands for
  another system are ignored.
* TIMESYNC: requests answered with tc1 = sim time since boot (ns); the shim also
  sends its own requests at 10 Hz as PX4 does.
* Streams per link at PX4's onboard rates (sim time); SET_MESSAGE_INTERVAL changes
  them per link.
* Parameters (PARAM_REQUEST_LIST / _READ / PARAM_SET): COM_OF_LOSS_T, COM_OBL_RC_ACT
  (0 Position, 3 Return, 4 Land, 5 Hold), MIS_TAKEOFF_ALT, RTL_RETURN_ALT,
  MPC_XY_CRUISE, GF_ACTION, RTL_TYPE settable; MAV_SYS_ID, MAV_TYPE
  read-only. Integer values travel as floats (C-cast encoding; the shim does not
  claim PARAM_ENCODE_BYTEWISE).

The shim does no I/O scheduling of its own: the serve loop calls
:meth:`AutopilotShim.handle` for each received message, :meth:`before_step` and
:meth:`after_step` around each physics step.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import timesync_reply
from mavlink_bridge.messages import PositionTarget, SetpointRejected, decode_setpoint
from mavlink_bridge.units import G_M_S2, NS_PER_S, US_PER_S
from sim.autopilot import fence
from sim.autopilot.attitude import (
    AttitudeRejected,
    decode_attitude_target,
    integrate_rates,
    thrust_setpoint,
)
from sim.autopilot.mission import (
    FENCE,
    FIRST_DO_COMMAND,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_WAYPOINT,
    RALLY,
    MissionProtocol,
)
from sim.autopilot.orbit import (
    ORBIT_ON_CIRCLE_M,
    ORBIT_RADIUS_DEFAULT_M,
    ORBIT_RADIUS_MAX_M,
    ORBIT_RADIUS_MIN_M,
    ORBIT_SPEED_DEFAULT_M_S,
    YAW_BEHAVIOURS,
    OrbitCircle,
    limited_speed,
)
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import NAN3, Setpoint, SetpointError, Vehicle, VehicleTruth

EARTH_RADIUS_M = 6_378_137.0
MS_PER_S = 1000
SEA_LEVEL_PA = 101_325.0
HPA_PER_PA = 0.01

# PX4's onboard-link stream rates, Hz (DESIGN.md).
ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "TIMESYNC": 10.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ODOMETRY": 30.0,
    "HIGHRES_IMU": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
}
# A GCS link (PX4 "normal" mode) streams less.
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 15.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 1.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
}
MSG_IDS = {
    name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
    for name in [*ONBOARD_RATES_HZ, "AUTOPILOT_VERSION"]
}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}

# SYS_STATUS: everything a real PX4 SITL reports present/enabled/healthy, plus
# PREARM_CHECK (MAVSDK's is_armable) and GPS (MAVSDK's position health).
_S = mavlink2
SENSORS_OK = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    _S.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "PX4 v1.15.0 official"
LOSS_ACTIONS = {
    "hold": px4.AUTO_LOITER,
    "posctl": px4.POSCTL,
    "land": px4.AUTO_LAND,
    "rtl": px4.AUTO_RTL,
}
# COM_OBL_RC_ACT values PX4 defines that the shim can fly (1 Altitude and 2 Manual
# are PX4 options too; without RC they are not offered here)
OBL_RC_ACT = {"posctl": 0, "rtl": 3, "land": 4, "hold": 5}
OBL_ACTIONS = {v: LOSS_ACTIONS[k] for k, v in OBL_RC_ACT.items()}
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
PARAM_REAL = ("COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_CRUISE")
#: GF_ACTION -> the mode a breach switches to (warning and none: no switch)
GF_MODES = {
    fence.GF_ACTION_HOLD: px4.AUTO_LOITER,
    fence.GF_ACTION_RTL: px4.AUTO_RTL,
    fence.GF_ACTION_LAND: px4.AUTO_LAND,
}
HOLD_MODES = (px4.AUTO_LOITER, px4.POSCTL)
REFUSED_MODES = (
    px4.MANUAL,
    px4.STABILIZED,
    px4.ACRO,
    px4.ALTCTL,
    px4.AUTO_READY,
)
STATUSTEXT_MIN_INTERVAL_S = 0.1  # wall clock; a UI throttle, not estimation
TAKEOFF_REACHED_M = 0.5
#: return: height error that ends the climb, and distance / speed over home that ends
#: the flight back (then it lands), m and m/s
RTL_CLIMB_REACHED_M = 0.5
#: acceleration of the point a return or reposition flies along its line, m/s² (under
#: PX4's MPC_ACC_HOR 3), and PX4's height-rate limits MPC_Z_VEL_MAX_UP / _DN, m/s
LINE_ACCEL_M_S2 = 2.0
Z_VEL_MAX_UP_M_S = 3.0
Z_VEL_MAX_DN_M_S = 1.5
#: COMMAND_INT frames whose z is relative to home (else above mean sea level)
RELATIVE_ALT_FRAMES = (3, 6)  # MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT)
MISSION_MESSAGES = (
    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
    "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
)  # fmt: skip
INT32_MAX = 0x7FFFFFFF  # COMMAND_INT x/y meaning "not given"
#: farthest a reposition may go, m (a typo in a coordinate must not send it off)
MAX_REPOSITION_M = 10_000.0
#: fastest a reposition flies, m/s (the controller's horizontal velocity limit)
MAX_XY_SPEED_M_S = 20.0
RTL_HOME_REACHED_M = 0.3
RTL_HOME_SPEED_M_S = 0.3


class MessageSink(Protocol):
    """Where the shim's messages go: one link (``MavUdp`` satisfies this)."""

    def send(self, msg) -> bool:
        """Send one pymavlink message; False if it could not be sent."""


@dataclass(frozen=True)
class ShimConfig:
    """The shim's parameters (PX4 names in brackets).

    com_of_loss_t_s [COM_OF_LOSS_T]: offboard stream timeout, s (sim time).
    loss_action [COM_OBL_RC_ACT]: "hold" (AUTO.LOITER), "posctl", "land" or "rtl".
    latency_s: modelled processing latency before a setpoint takes effect, s.
    takeoff_alt_m [MIS_TAKEOFF_ALT]: takeoff altitude above home when not given, m.
    rtl_return_alt_m [RTL_RETURN_ALT]: height above home a return climbs to, m.
    xy_cruise_m_s [MPC_XY_CRUISE]: horizontal speed of a return, m/s.
    """

    home: HomePoint
    mav_type: int = px4.MAV_TYPE_HELICOPTER
    system_id: int = 1
    component_id: int = px4.MAV_COMP_ID_AUTOPILOT1
    com_of_loss_t_s: float = 1.0
    loss_action: str = "hold"
    latency_s: float = 0.0
    takeoff_alt_m: float = 2.5
    rtl_return_alt_m: float = 60.0
    xy_cruise_m_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.com_of_loss_t_s) and self.com_of_loss_t_s > 0):
            raise ValueError(f"com_of_loss_t_s must be > 0, got {self.com_of_loss_t_s}")
        if self.loss_action not in LOSS_ACTIONS:
            raise ValueError(
                f"loss_action must be one of {sorted(LOSS_ACTIONS)}, got {self.loss_action!r}"
            )
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"latency_s must be >= 0, got {self.latency_s}")


@dataclass
class ShimCounters:
    """What the shim did with its input (for tests, logs and the serve summary)."""

    messages: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    setpoints_wrong_target: int = 0
    setpoints_vehicle_rejected: int = 0
    setpoints_applied: int = 0
    commands: int = 0
    commands_wrong_target: int = 0
    timesync_answered: int = 0
    statustext_sent: int = 0
    statustext_suppressed: int = 0
    offboard_losses: int = 0
    handler_errors: int = 0
    reject_reasons: dict[str, int] = field(default_factory=dict)


@dataclass
class _Stream:
    period_s: float
    next_s: float = 0.0


class _LinkState:
    def __init__(self, sink: MessageSink, rates_hz: dict[str, float]):
        self.sink = sink
        self.default_rates = dict(rates_hz)
        self.streams = {k: _Stream(1.0 / v) for k, v in rates_hz.items() if v > 0}


def _heading(q: np.ndarray) -> float:
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _trapezoid(length_m: float, speed_m_s: float, accel_m_s2: float, t_s: float):
    """(distance m, speed m/s, acceleration m/s²) at time t_s (s) along a straight line
    of length_m flown from rest to rest: accelerate at accel_m_s2 to speed_m_s, cruise,
    decelerate (a triangle when the line is too short to reach the speed)."""
    if length_m <= 0.0 or t_s <= 0.0:
        return 0.0, 0.0, 0.0
    a = accel_m_s2
    v = min(speed_m_s, math.sqrt(a * length_m))
    t1 = v / a
    t2 = t1 + (length_m - v * t1) / v
    if t_s < t1:
        return 0.5 * a * t_s * t_s, a * t_s, a
    if t_s < t2:
        return 0.5 * v * t1 + v * (t_s - t1), v, 0.0
    left = t2 + t1 - t_s
    if left > 0.0:
        return length_m - 0.5 * a * left * left, a * left, -a
    return length_m, 0.0, 0.0


@dataclass(frozen=True)
class _LineFlight:
    """A straight flight start -> end (F_L, m) from rest to rest, begun at t0_s: a point
    moving along the line (:func:`_trapezoid` at ``speed_m_s``, the height rate within
    PX4's limits), flown as position + velocity + acceleration setpoints."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    t0_s: float
    speed_m_s: float

    def setpoint(self, t_s: float) -> tuple[Setpoint, bool]:
        """(the setpoint at sim time t_s, whether the point has reached the end)."""
        d = [e - s for s, e in zip(self.start, self.end, strict=True)]
        length = math.sqrt(sum(x * x for x in d))
        if length < 1e-6:
            return Setpoint(position_ned_m=self.end, velocity_ned_m_s=(0.0, 0.0, 0.0)), True
        u = [x / length for x in d]
        speed = self.speed_m_s
        if abs(u[2]) > 1e-9:  # the height rate within MPC_Z_VEL_MAX_UP / _DN
            speed = min(speed, (Z_VEL_MAX_UP_M_S if u[2] < 0 else Z_VEL_MAX_DN_M_S) / abs(u[2]))
        s, v, a = _trapezoid(length, speed, LINE_ACCEL_M_S2, t_s - self.t0_s)
        sp = Setpoint(
            position_ned_m=tuple(p + k * s for p, k in zip(self.start, u, strict=True)),
            velocity_ned_m_s=tuple(k * v for k in u),
            accel_ned_m_s2=tuple(k * a for k in u),
        )  # type: ignore[arg-type]
        return sp, s >= length


class AutopilotShim:
    """The PX4-style vehicle side for one vehicle; see the module doc.

    vehicle: the :class:`sim.vehicle.base.Vehicle` flown. links: name -> MessageSink (the
    serve loop uses "offboard" and "gcs"). airborne_start: scenario start state.
    log: where notable events are written (one line each).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        config: ShimConfig,
        links: dict[str, MessageSink],
        *,
        airborne_start: bool,
        link_rates: dict[str, dict[str, float]] | None = None,
        log: Callable[[str], None] | None = None,
    ):
        self.vehicle = vehicle
        self.cfg = config
        self.log = log or (lambda s: None)
        rates = link_rates or {}
        self.links = {
            name: _LinkState(
                sink, rates.get(name, GCS_RATES_HZ if name == "gcs" else ONBOARD_RATES_HZ)
            )
            for name, sink in links.items()
        }
        self.counters = ShimCounters()
        self.armed = bool(airborne_start)
        #: the vehicle left the ground since it was last armed (an airborne start has)
        self._flown_since_arm = bool(airborne_start)
        self.mode: px4.Px4Mode = px4.POSCTL if airborne_start else px4.AUTO_LOITER
        self.failsafe = False
        # PX4 parameters a client may read (PARAM_REQUEST_*) and set (PARAM_SET)
        self.params: dict[str, float] = {
            "COM_OF_LOSS_T": float(config.com_of_loss_t_s),
            "COM_OBL_RC_ACT": float(OBL_RC_ACT[config.loss_action]),
            "MIS_TAKEOFF_ALT": float(config.takeoff_alt_m),
            "RTL_RETURN_ALT": float(config.rtl_return_alt_m),
            "MPC_XY_CRUISE": float(config.xy_cruise_m_s),
            "GF_ACTION": float(fence.GF_ACTION_DEFAULT),
            "RTL_TYPE": float(fence.RTL_TYPE_CLOSEST),
            "MAV_SYS_ID": float(config.system_id),
            "MAV_TYPE": float(config.mav_type),
        }
        self.mode_log: list[tuple[float, px4.Px4Mode]] = []  # (sim time, mode entered)
        # return to launch: phase ("climb", "return", "land") and height; the line flown
        # home, or to a DO_REPOSITION target in Hold (None: none)
        self._rtl_phase = ""
        self._rtl_alt_m = 0.0
        self._rtl_dest_ne: tuple[float, float] = (0.0, 0.0)
        self._line: _LineFlight | None = None
        # geofence and rally points (rebuilt when their plans change), the next check
        # time (sim s) and whether the vehicle is out of the fence
        self._fence = fence.Geofence()
        self._rally: list[tuple[float, float]] = []
        self._geo_revs = (0, 0)
        self._fence_next_s = 0.0
        self._fence_breached = False
        #: the sim time of the last breach action, s (tests read the reaction time)
        self.fence_breach_s: float | None = None
        # orbit: the circle, its phase ("approach" along self._line, "circle"), the
        # bearing the point is at and the angle turned so far, rad
        self._orbit: OrbitCircle | None = None
        self._orbit_phase = ""
        self._orbit_theta = 0.0
        self._orbit_turned = 0.0
        # attitude offboard: body-rate control's thrust, rates and integrated attitude
        self._att_rates: tuple[float, float, float] | None = None
        self._att_thrust = 0.0
        self._att_q: tuple[float, float, float, float] | None = None
        # the mission: its plan and protocol, and the flight through it (phase "": start
        # the current item; "takeoff": climbing first; "fly": the line; "land"; "done")
        self.mission = MissionProtocol(config.home.alt_m, (config.system_id, config.component_id))
        self._mis_phase = ""
        self._mis_plan = 0
        self._mis_speed = config.xy_cruise_m_s
        self._mis_target_alt = 0.0
        self._truth: VehicleTruth = vehicle.truth()
        self.now_s = self._truth.time_s
        self.last_sp_rx_s = -math.inf  # sim time of the newest valid setpoint
        self.last_sp_stamp_ms = -1  # its time_boot_ms (lockstep reads this)
        self.latest_sp: Setpoint | None = None  # newest valid setpoint received
        self.latest_due_sp: Setpoint | None = None  # newest whose effect time has come
        self._pending: list[tuple[float, Setpoint]] = []
        #: set by the pipelined lockstep while it handles a frame's answer: stamps are
        #: clamped to this (the frame's capture time, s) instead of to now
        self.stamp_ceiling_s: float | None = None
        self._streams_due_s = -math.inf  # no stream is due before this sim time
        self.flown_sp: Setpoint | None = None
        self._last_text_wall: dict[str, float] = {}
        self._recent_texts: deque[float] = deque()
        self._wall_unix_at_boot_s = time.time() - self.now_s
        #: called with (command, params 1-7, source ids, target ids) for every command
        self.on_command: Callable[[int, tuple, tuple[int, int], tuple[int, int]], None] | None = (
            None
        )
        if not airborne_start:
            vehicle.set_armed(False)

    # ---- time -----------------------------------------------------------------
    @property
    def time_boot_ms(self) -> int:
        """Sim time since boot, ms (the one clock)."""
        return int(self.now_s * MS_PER_S)

    @property
    def time_usec(self) -> int:
        """Sim time since boot, µs."""
        return round(self.now_s * US_PER_S)

    # ---- outgoing helpers -----------------------------------------------------
    def _send(self, link: str, msg) -> None:
        st = self.links.get(link)
        if st is not None:
            st.sink.send(msg)

    def _broadcast(self, msg) -> None:
        for st in self.links.values():
            st.sink.send(msg)

    def statustext(self, severity: int, text: str, throttle: bool = False) -> None:
        """Send STATUSTEXT to every link. ``throttle``: the same text at most once per
        0.1 s of wall time and no more than 20 throttled texts a second (a flood of bad
        input must not become a flood of STATUSTEXT)."""
        now = time.monotonic()
        if throttle:
            self._expire_texts()
            last = self._last_text_wall.get(text, -math.inf)
            if now - last < STATUSTEXT_MIN_INTERVAL_S or len(self._recent_texts) >= 20:
                self.counters.statustext_suppressed += 1
                return
            self._last_text_wall[text] = now
            if len(self._last_text_wall) > 256:
                self._last_text_wall.clear()
            self._recent_texts.append(now)
        self.counters.statustext_sent += 1
        self.log(f"STATUSTEXT[{severity}] {text}")
        self._broadcast(mavlink2.MAVLink_statustext_message(severity, text[:50].encode()))

    def _expire_texts(self) -> None:
        now = time.monotonic()
        while self._recent_texts and now - self._recent_texts[0] > 1.0:
            self._recent_texts.popleft()

    def _ack(self, link: str, command: int, result: int, src=None) -> None:
        ts, tc = (src.get_srcSystem(), src.get_srcComponent()) if src is not None else (0, 0)
        self._send(link, mavlink2.MAVLink_command_ack_message(command, result, 0, 0, ts, tc))

    # ---- state machine -----------------------------------------------------------
    def offboard_signal_fresh(self) -> bool:
        """The newest valid setpoint is younger than COM_OF_LOSS_T (sim time)."""
        return self.now_s - self.last_sp_rx_s <= self.params["COM_OF_LOSS_T"]

    def _enter(self, mode: px4.Px4Mode) -> None:
        if mode == self.mode:
            return
        self.log(f"t={self.now_s:.3f}s mode {self.mode.name} -> {mode.name}")
        self.mode = mode
        self.mode_log.append((self.now_s, mode))
        self._line = None
        self._broadcast(self.heartbeat())  # announce the change now, not at the next 1 Hz tick
        if mode in HOLD_MODES:
            self.vehicle.hold()
            self.flown_sp = None
        elif mode == px4.AUTO_LAND:
            self.vehicle.land()
            self.flown_sp = None
        elif mode == px4.AUTO_RTL:
            self.flown_sp = None
            self._rtl_begin()
        elif mode == px4.AUTO_MISSION:
            self.flown_sp = None
            self._mission_restart()
        elif mode == px4.POSCTL_ORBIT:
            self.flown_sp = None
            self._orbit_begin()
        elif mode == px4.OFFBOARD:
            self.before_step()  # promote anything due now
            self._att_q = None  # body-rate control integrates from the attitude of now
            if self._att_rates is not None:
                self._rates_step()
            elif self.latest_due_sp is not None:
                self._apply(self.latest_due_sp)

    def _apply(self, sp: Setpoint) -> None:
        try:
            self.vehicle.set_setpoint(sp)
        except SetpointError as e:
            self.counters.setpoints_vehicle_rejected += 1
            self.statustext(px4.MAV_SEVERITY_WARNING, f"Setpoint rejected: {e}", throttle=True)
            return
        self.flown_sp = sp
        self.counters.setpoints_applied += 1

    def request_mode(self, mode: px4.Px4Mode) -> int:
        """Try to switch to ``mode``; returns the MAV_RESULT as PX4 would."""
        if mode in REFUSED_MODES:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, f"Switching to {mode.name} is not possible")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.OFFBOARD and not self.offboard_signal_fresh():
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Switching to Offboard is not possible")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.POSCTL_ORBIT:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Orbit: use MAV_CMD_DO_ORBIT")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.AUTO_TAKEOFF:
            return self.takeoff(math.nan)
        if mode == px4.AUTO_MISSION and not (self.mission.items and self.armed):
            why = "no mission" if not self.mission.items else "disarmed"
            self.statustext(px4.MAV_SEVERITY_CRITICAL, f"Mission denied: {why}")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode in (px4.AUTO_LAND, px4.AUTO_RTL) and (self._truth.on_ground or not self.armed):
            if mode == px4.AUTO_RTL:
                self.statustext(px4.MAV_SEVERITY_CRITICAL, "Return denied: landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe = False
        self._enter(mode)
        return px4.MAV_RESULT_ACCEPTED

    def arm(self, arm: bool, force: bool) -> int:
        """Arm/disarm; returns the MAV_RESULT."""
        if arm:
            if not self.armed:
                self.armed = True
                self._flown_since_arm = False
                self.vehicle.set_armed(True)
                self.log(f"t={self.now_s:.3f}s armed")
                self._broadcast(self.heartbeat())
            return px4.MAV_RESULT_ACCEPTED
        if not self.armed:
            return px4.MAV_RESULT_ACCEPTED
        if not self._truth.on_ground and not force:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = False
        self.vehicle.set_armed(False)
        self.log(f"t={self.now_s:.3f}s disarmed")
        self._broadcast(self.heartbeat())
        return px4.MAV_RESULT_ACCEPTED

    def takeoff(self, altitude_amsl_m: float) -> int:
        """AUTO.TAKEOFF to ``altitude_amsl_m`` (NaN: MIS_TAKEOFF_ALT above home); only
        armed and on the ground (decision: in the air it is refused, not re-flown)."""
        if not self.armed:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if not self._truth.on_ground:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Takeoff denied: already flying")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        rel = (
            self.params["MIS_TAKEOFF_ALT"]
            if not math.isfinite(altitude_amsl_m)
            else altitude_amsl_m - self.cfg.home.alt_m
        )
        if not 0.5 <= rel <= 1000.0:
            return px4.MAV_RESULT_DENIED
        self._takeoff_alt_m = rel
        self.vehicle.takeoff(rel)
        self.failsafe = False
        self.flown_sp = None
        self.log(f"t={self.now_s:.3f}s mode {self.mode.name} -> AUTO.TAKEOFF ({rel:.1f} m)")
        self.mode = px4.AUTO_TAKEOFF
        self.mode_log.append((self.now_s, self.mode))
        self._broadcast(self.heartbeat())
        return px4.MAV_RESULT_ACCEPTED

    # ---- incoming ---------------------------------------------------------------
    def handle(self, link: str, msg) -> None:
        """Act on one received message from ``link``. Never raises: a message that
        trips an error is logged, counted (``handler_errors``) and, if it was a
        command, answered MAV_RESULT_FAILED; the vehicle keeps flying."""
        self.counters.messages += 1
        try:
            self._handle(link, msg)
        except Exception as e:  # the vehicle side must survive any input
            self.counters.handler_errors += 1
            self.log(f"error handling {msg.get_type()}: {type(e).__name__}: {e}")
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                try:
                    self._ack(link, int(msg.command), px4.MAV_RESULT_FAILED, msg)
                except Exception:
                    pass

    def _handle(self, link: str, msg) -> None:
        t = msg.get_type()
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif t == "SET_ATTITUDE_TARGET":
            self._on_attitude(msg)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(link, msg)
        elif t == "SET_MODE":
            # PX4 turns SET_MODE into DO_SET_MODE and acks it as that command
            if msg.target_system in (0, self.cfg.system_id):
                main, sub = px4.decode_custom_mode(msg.custom_mode)
                if not msg.base_mode & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    result = px4.MAV_RESULT_UNSUPPORTED
                else:
                    try:
                        result = self.request_mode(px4.mode_from_pair(main, sub))
                    except px4.ModeError:
                        result = px4.MAV_RESULT_DENIED
                self._ack(link, px4.MAV_CMD_DO_SET_MODE, result, msg)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if msg.target_system in (0, self.cfg.system_id):
                self._on_param(link, msg)
        elif t in MISSION_MESSAGES:
            if msg.target_system in (0, self.cfg.system_id):
                for reply in self.mission.handle(msg):
                    self._send(link, reply)
                if self.mission.changed != self._mis_plan and self.mode == px4.AUTO_MISSION:
                    self._mission_restart()
                self._geo_update()
        elif t == "TIMESYNC":
            reply = timesync_reply(msg, self.now_ns())
            if reply is not None:
                self.counters.timesync_answered += 1
                self._send(link, reply)

    # ---- parameters ------------------------------------------------------------------
    def _param_value(self, name: str):
        names = list(self.params)
        ptype = MAV_PARAM_TYPE_REAL32 if name in PARAM_REAL else MAV_PARAM_TYPE_INT32
        return mavlink2.MAVLink_param_value_message(
            name.encode(), self.params[name], ptype, len(names), names.index(name)
        )

    def _on_param(self, link: str, msg) -> None:
        t = msg.get_type()
        if t == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._send(link, self._param_value(name))
            return
        pid = (
            msg.param_id.decode("ascii", "replace")
            if isinstance(msg.param_id, bytes)
            else msg.param_id
        )
        pid = pid.rstrip("\x00")
        if t == "PARAM_REQUEST_READ":
            names = list(self.params)
            if pid in self.params:
                self._send(link, self._param_value(pid))
            elif pid == "" and 0 <= msg.param_index < len(names):
                self._send(link, self._param_value(names[msg.param_index]))
            return
        # PARAM_SET: answered with PARAM_VALUE (the new value, or the old one if refused)
        if pid not in self.params:
            self.statustext(px4.MAV_SEVERITY_WARNING, f"Unknown parameter {pid[:16]}", True)
            return
        err = self._check_param(pid, float(msg.param_value))
        if err is None:
            self.params[pid] = float(msg.param_value)
            self.log(f"t={self.now_s:.3f}s param {pid} = {self.params[pid]:g}")
        else:
            self.statustext(px4.MAV_SEVERITY_WARNING, f"{pid}: {err}", True)
        self._send(link, self._param_value(pid))

    @staticmethod
    def _check_param(name: str, v: float) -> str | None:
        if not math.isfinite(v):
            return "not finite"
        if name == "COM_OF_LOSS_T" and not 0.05 <= v <= 60.0:
            return "must be within 0.05..60 s"
        if name == "COM_OBL_RC_ACT" and v not in OBL_ACTIONS:
            return f"supported: {sorted(OBL_ACTIONS)}"
        if name in ("MIS_TAKEOFF_ALT", "RTL_RETURN_ALT") and not 0.5 <= v <= 1000.0:
            return "must be within 0.5..1000 m"
        if name == "MPC_XY_CRUISE" and not 0.5 <= v <= 20.0:
            return "must be within 0.5..20 m/s"
        if name == "GF_ACTION" and v not in fence.GF_ACTIONS:
            return f"supported: {list(fence.GF_ACTIONS)}"
        if name == "RTL_TYPE" and v not in fence.RTL_TYPES:
            return f"supported: {list(fence.RTL_TYPES)}"
        if name in ("MAV_SYS_ID", "MAV_TYPE"):
            return "read-only here"
        return None

    def now_ns(self) -> int:
        """Sim time since boot, ns."""
        return round(self.now_s * NS_PER_S)

    def _reject(self, reason: str) -> None:
        self.counters.setpoints_rejected += 1
        key = reason.split(":")[0].split(" ")[0]
        self.counters.reject_reasons[key] = self.counters.reject_reasons.get(key, 0) + 1
        self.statustext(px4.MAV_SEVERITY_WARNING, f"Offboard setpoint ignored: {reason}", True)

    def _on_setpoint(self, msg) -> None:
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (
            0,
            self.cfg.component_id,
        ):
            self.counters.setpoints_wrong_target += 1
            return
        try:
            pt = decode_setpoint(msg, self.cfg.system_id, self.cfg.component_id)
        except SetpointRejected as e:
            self._reject(e.reason)
            return
        sp = self._to_local(pt)
        self._att_rates = None  # the newest setpoint message decides what is flown
        self.counters.setpoints_accepted += 1
        self.last_sp_rx_s = self.now_s
        self.last_sp_stamp_ms = max(self.last_sp_stamp_ms, pt.time_boot_ms)
        self.latest_sp = sp
        ceiling = self.now_s
        if self.stamp_ceiling_s is not None:
            ceiling = min(ceiling, self.stamp_ceiling_s)
        stamp_s = min(pt.time_boot_ms / MS_PER_S, ceiling)
        t_eff = max(self.now_s, stamp_s + self.cfg.latency_s)
        if t_eff <= self.now_s + 1e-9 and not self._pending:
            # no latency to model: takes effect now (telemetry right after shows it)
            self.latest_due_sp = sp
            if self.mode == px4.OFFBOARD:
                self._apply(sp)
            return
        self._pending.append((t_eff, sp))
        if len(self._pending) > 1000:  # a flood cannot grow memory without bound
            del self._pending[:-1000]

    def _to_local(self, pt: PositionTarget) -> Setpoint:
        pos, vel, acc, yaw = pt.position_m, pt.velocity_m_s, pt.accel_m_s2, pt.yaw_rad
        if pt.frame == px4.MAV_FRAME_BODY_NED:
            psi = _heading(self._truth.q_LB)
            c, s = math.cos(psi), math.sin(psi)

            def rot(v):
                return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

            p0 = self._truth.position_ned_m
            pos = None if pos is None else tuple(p0[i] + rot(pos)[i] for i in range(3))
            vel = None if vel is None else rot(vel)
            acc = None if acc is None else rot(acc)
            if yaw is not None:
                yaw = math.remainder(yaw + psi, 2 * math.pi)
        return Setpoint(
            position_ned_m=NAN3 if pos is None else tuple(pos),  # type: ignore[arg-type]
            velocity_ned_m_s=NAN3 if vel is None else tuple(vel),  # type: ignore[arg-type]
            accel_ned_m_s2=NAN3 if acc is None else tuple(acc),  # type: ignore[arg-type]
            yaw_rad=math.nan if yaw is None else yaw,
            yaw_rate_rad_s=math.nan if pt.yaw_rate_rad_s is None else pt.yaw_rate_rad_s,
        )

    def _on_command(self, link: str, msg) -> None:
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (
            0,
            self.cfg.component_id,
        ):
            self.counters.commands_wrong_target += 1
            return
        self.counters.commands += 1
        cmd = int(msg.command)
        if self.on_command is not None:  # the vehicle's log (sim.flights.ulog) sees every command
            xyz = (msg.x, msg.y, msg.z) if msg.get_type() == "COMMAND_INT" else (
                msg.param5, msg.param6, msg.param7
            )  # fmt: skip
            self.on_command(
                cmd,
                (msg.param1, msg.param2, msg.param3, msg.param4, *xyz),
                (msg.get_srcSystem(), msg.get_srcComponent()),
                (msg.target_system, msg.target_component),
            )
        if cmd == px4.MAV_CMD_DO_REPOSITION:
            self._ack(link, cmd, self._reposition_command(msg), msg)
            return
        if cmd == px4.MAV_CMD_DO_ORBIT:
            self._ack(link, cmd, self._orbit_command(msg), msg)
            return
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if msg.get_type() == "COMMAND_INT":
            p += [float(msg.x), float(msg.y), float(msg.z)]
        else:
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        result = self._command(link, cmd, p)
        if result is not None:
            self._ack(link, cmd, result, msg)

    def _command(self, link: str, cmd: int, p: list[float]) -> int | None:
        if cmd == px4.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return px4.MAV_RESULT_DENIED
            force = math.isfinite(p[1]) and round(p[1]) == px4.ARM_FORCE_MAGIC
            return self.arm(p[0] == 1.0, force=force)
        if cmd == px4.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]):
                return px4.MAV_RESULT_DENIED
            if not int(p[0]) & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return px4.MAV_RESULT_UNSUPPORTED
            try:
                mode = px4.mode_from_pair(int(p[1]), int(p[2]))
            except (px4.ModeError, ValueError):
                return px4.MAV_RESULT_DENIED
            return self.request_mode(mode)
        if cmd == px4.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p[6])
        if cmd == px4.MAV_CMD_NAV_LAND:
            return self.request_mode(px4.AUTO_LAND)
        if cmd == px4.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.request_mode(px4.AUTO_RTL)
        if cmd == px4.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0])
        if cmd == px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(link, self._autopilot_version())
            return px4.MAV_RESULT_ACCEPTED
        if cmd == px4.MAV_CMD_GET_HOME_POSITION:
            self._send(link, self._build("HOME_POSITION"))
            return px4.MAV_RESULT_ACCEPTED
        if cmd == px4.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        return px4.MAV_RESULT_UNSUPPORTED

    def _request_message(self, link: str, msg_id_f: float) -> int:
        if not math.isfinite(msg_id_f):
            return px4.MAV_RESULT_DENIED
        name = MSG_NAMES.get(int(msg_id_f))
        if name == "AUTOPILOT_VERSION":
            self._send(link, self._autopilot_version())
        elif name is not None and name != "TIMESYNC":
            self._send(link, self._build(name))
        else:
            return px4.MAV_RESULT_DENIED
        return px4.MAV_RESULT_ACCEPTED

    def _set_interval(self, link: str, msg_id_f: float, interval_us: float) -> int:
        st = self.links.get(link)
        if st is None or not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return px4.MAV_RESULT_DENIED
        name = MSG_NAMES.get(int(msg_id_f))
        if name is None or name == "AUTOPILOT_VERSION":
            return px4.MAV_RESULT_DENIED
        self._streams_due_s = -math.inf  # the schedule changed: look at every stream again
        if interval_us == -1:
            st.streams.pop(name, None)
        elif interval_us == 0:
            hz = st.default_rates.get(name, ONBOARD_RATES_HZ[name])
            st.streams[name] = _Stream(1.0 / hz, self.now_s)
        elif interval_us > 0:
            period = max(interval_us / US_PER_S, 1.0 / 1000.0)
            st.streams[name] = _Stream(period, self.now_s)
        else:
            return px4.MAV_RESULT_DENIED
        return px4.MAV_RESULT_ACCEPTED

    # ---- the physics step ----------------------------------------------------------
    def before_step(self) -> None:
        """Apply setpoints whose effect time has come (OFFBOARD only)."""
        if not self._pending:
            return
        due = [sp for t, sp in self._pending if t <= self.now_s + 1e-9]
        if not due:
            return
        self._pending = [(t, sp) for t, sp in self._pending if t > self.now_s + 1e-9]
        self.latest_due_sp = due[-1]
        if self.mode == px4.OFFBOARD:
            self._apply(due[-1])

    def after_step(self, truth: VehicleTruth) -> None:
        """After a physics step: mode logic (offboard loss, takeoff/land done), streams."""
        self._truth = truth
        self.now_s = truth.time_s
        if self.armed and not truth.on_ground:
            self._flown_since_arm = True
        if self.mode == px4.OFFBOARD and not self.offboard_signal_fresh():
            action = OBL_ACTIONS[int(self.params["COM_OBL_RC_ACT"])]
            self.counters.offboard_losses += 1
            self.statustext(
                px4.MAV_SEVERITY_CRITICAL,
                f"Offboard signal lost: failsafe {action.name}",
            )
            self.failsafe = True
            self._enter(action)
        elif self.mode == px4.AUTO_TAKEOFF:
            if abs(-truth.position_ned_m[2] - self._takeoff_alt_m) < TAKEOFF_REACHED_M:
                self._enter(px4.AUTO_LOITER)
        elif self.mode == px4.AUTO_RTL and self._rtl_phase != "land":
            self._rtl_step()
        elif self.mode == px4.AUTO_MISSION and self._mis_phase not in ("land", "done"):
            self._mission_step()
        elif self.mode == px4.AUTO_LOITER and self._line is not None:
            self.vehicle.set_setpoint(self._line.setpoint(self.now_s)[0])  # a reposition
        elif self.mode == px4.POSCTL_ORBIT:
            self._orbit_step()
        elif self.mode == px4.OFFBOARD and self._att_rates is not None:
            self._rates_step()
        elif (
            truth.on_ground
            and self.armed
            # PX4 disarms on landing only a vehicle that has flown since it was armed; one
            # armed on the ground (again, after a landing) waits for its takeoff
            and self._flown_since_arm
            and (
                self.mode in (px4.AUTO_LAND, px4.AUTO_RTL)
                or (self.mode == px4.AUTO_MISSION and self._mis_phase == "land")
            )
        ):
            self.armed = False
            self.vehicle.set_armed(False)
            self.log(f"t={self.now_s:.3f}s landed, disarmed")
            self._broadcast(self.heartbeat())
        if self.now_s + 1e-9 >= self._fence_next_s:
            self._fence_next_s = self.now_s + fence.GEOFENCE_CHECK_INTERVAL_S
            self._fence_check()
        self.send_streams()

    # ---- attitude offboard (SET_ATTITUDE_TARGET) -----------------------------------
    def _on_attitude(self, msg) -> None:
        """An attitude / body-rate setpoint (see :mod:`sim.autopilot.attitude`): validated,
        proof of life, flown at once in OFFBOARD (no modelled latency)."""
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (
            0,
            self.cfg.component_id,
        ):
            self.counters.setpoints_wrong_target += 1
            return
        try:
            at = decode_attitude_target(msg)
        except AttitudeRejected as e:
            self._reject(e.reason)
            return
        self.counters.setpoints_accepted += 1
        self.last_sp_rx_s = self.now_s
        self.last_sp_stamp_ms = max(self.last_sp_stamp_ms, at.time_boot_ms)
        self._pending.clear()  # the newest setpoint message decides what is flown
        self._att_thrust = at.thrust
        if at.q_LB is not None:
            self._att_rates = None
            sp = thrust_setpoint(at.q_LB, at.thrust)
            self.latest_sp = self.latest_due_sp = sp
            if self.mode == px4.OFFBOARD:
                self._apply(sp)
            return
        if self._att_rates is None:
            self._att_q = None
        self._att_rates = at.rates_frd_rad_s
        if self.mode == px4.OFFBOARD:
            self._rates_step()

    def _rates_step(self) -> None:
        """Body-rate control: advance the attitude target by the commanded rates since
        the last step (from the vehicle's attitude when it starts) and fly it."""
        assert self._att_rates is not None
        if self._att_q is None:
            self._att_q = tuple(float(x) for x in self._truth.q_LB)  # type: ignore[assignment]
            self._att_t = self.now_s
        dt = max(0.0, self.now_s - self._att_t)
        self._att_t = self.now_s
        self._att_q = integrate_rates(self._att_q, self._att_rates, dt)
        sp = thrust_setpoint(self._att_q, self._att_thrust)
        self.latest_sp = self.latest_due_sp = sp
        self._apply(sp)

    # ---- geofence and rally points ----------------------------------------------------
    def _to_ne(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        n, e, _ = self.geodetic_to_ned(lat_deg, lon_deg, math.nan, [0.0, 0.0, 0.0])
        return (n, e)

    def _geo_update(self) -> None:
        """Rebuild the fence and rally points after either plan changed."""
        revs = (self.mission.revisions[FENCE], self.mission.revisions[RALLY])
        if revs == self._geo_revs:
            return
        self._geo_revs = revs
        self._fence = fence.fence_from_items(self.mission.plans[FENCE], self._to_ne)
        self._rally = fence.rally_points(self.mission.plans[RALLY], self._to_ne)
        self._fence_breached = False
        self.log(
            f"t={self.now_s:.3f}s geofence: {len(self._fence.areas)} areas, "
            f"{len(self._rally)} rally points"
        )

    def _fence_check(self) -> None:
        """PX4's geofence check (every GEOFENCE_CHECK_INTERVAL_S): armed, in the air,
        with a fence and GF_ACTION not none; on entering a breach, GF_ACTION."""
        action = int(self.params["GF_ACTION"])
        tr = self._truth
        if self._fence.empty or action == fence.GF_ACTION_NONE or not self.armed or tr.on_ground:
            self._fence_breached = False
            return
        p = tr.position_ned_m
        out = not self._fence.inside(float(p[0]), float(p[1]))
        if out and not self._fence_breached:
            self.fence_breach_s = self.now_s
            mode = GF_MODES.get(action)
            what = "warning" if mode is None else mode.name
            self.statustext(px4.MAV_SEVERITY_CRITICAL, f"Geofence violated: {what}")
            if mode is not None and mode != self.mode:
                self.failsafe = True
                self._enter(mode)
        self._fence_breached = out

    # ---- orbit (MAV_CMD_DO_ORBIT) ---------------------------------------------------
    def _orbit_command(self, msg) -> int:
        """MAV_CMD_DO_ORBIT (see :mod:`sim.autopilot.orbit` for the parameters) -> MAV_RESULT."""
        if not self.armed or self._truth.on_ground:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Orbit denied: landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        radius, speed, yaw_b, orbits = (float(msg.param1), float(msg.param2),
                                        float(msg.param3), float(msg.param4))  # fmt: skip
        if msg.get_type() == "COMMAND_INT":
            lat = math.nan if msg.x == INT32_MAX else msg.x * 1e-7
            lon = math.nan if msg.y == INT32_MAX else msg.y * 1e-7
            # z is AMSL whatever the frame, as PX4 reads DO_ORBIT (MAVSDK sends an
            # absolute altitude in a COMMAND_INT whose frame says relative)
            alt = float(msg.z)
        else:
            lat, lon, alt = float(msg.param5), float(msg.param6), float(msg.param7)
        old = self._orbit if self.mode == px4.POSCTL_ORBIT else None
        p = [float(x) for x in self._truth.position_ned_m]
        if math.isnan(radius):
            radius = old.radius_m if old else ORBIT_RADIUS_DEFAULT_M
        if not (math.isfinite(radius) and ORBIT_RADIUS_MIN_M <= abs(radius) <= ORBIT_RADIUS_MAX_M):
            self.statustext(px4.MAV_SEVERITY_CRITICAL, f"Orbit radius {radius:g} m out of range")
            return px4.MAV_RESULT_DENIED
        if math.isnan(speed):
            speed = old.speed_m_s if old else ORBIT_SPEED_DEFAULT_M_S
        if not math.isfinite(speed):
            return px4.MAV_RESULT_DENIED
        if math.isnan(yaw_b) or int(yaw_b) == px4.ORBIT_YAW_UNCHANGED:
            yaw_b = old.yaw_behaviour if old else px4.ORBIT_YAW_HOLD_FRONT_TO_CENTER
        if int(yaw_b) not in YAW_BEHAVIOURS:
            return px4.MAV_RESULT_DENIED
        if math.isnan(lat) or math.isnan(lon):
            centre = old.center_ne_m if old else (p[0], p[1])
        else:
            c = self.geodetic_to_ned(lat, lon, math.nan, p)
            centre = (c[0], c[1])
        down = p[2] if math.isnan(alt) else -(alt - self.cfg.home.alt_m)
        ok = all(math.isfinite(x) for x in (*centre, down))
        if not ok or math.dist(centre, p[:2]) > MAX_REPOSITION_M or -down < 0.0:
            return px4.MAV_RESULT_DENIED
        self._orbit = OrbitCircle(
            center_ne_m=centre,
            radius_m=abs(radius),
            speed_m_s=limited_speed(speed, abs(radius)),
            clockwise=(radius > 0) == (speed >= 0),
            down_m=down,
            yaw_behaviour=int(yaw_b),
            initial_yaw_rad=_heading(self._truth.q_LB),
            orbits=orbits if math.isfinite(orbits) and orbits > 0 else 0.0,
        )
        self.failsafe = False
        if self.mode == px4.POSCTL_ORBIT:
            self._orbit_begin()  # a new circle: from where the vehicle is
        else:
            self._enter(px4.POSCTL_ORBIT)
        o = self._orbit
        self.log(
            f"t={self.now_s:.3f}s orbit: centre {[round(x, 1) for x in centre]} m, r "
            f"{o.radius_m:g} m, {o.speed_m_s:g} m/s {'cw' if o.clockwise else 'ccw'}, "
            f"yaw behaviour {o.yaw_behaviour}"
        )
        return px4.MAV_RESULT_ACCEPTED

    def _orbit_begin(self) -> None:
        """Start the orbit: on the circle already, or a straight approach to its nearest
        point first."""
        o = self._orbit
        if o is None:  # (cannot happen: the mode is entered only by the command)
            self._enter(px4.AUTO_LOITER)
            return
        p = [float(x) for x in self._truth.position_ned_m]
        self._orbit_theta = o.bearing(p[0], p[1])
        self._orbit_turned = 0.0
        target = o.point(self._orbit_theta)
        if math.dist(p, target) <= ORBIT_ON_CIRCLE_M:
            self._orbit_phase = "circle"
            self._line = None
        else:
            self._orbit_phase = "approach"
            speed = min(self.params["MPC_XY_CRUISE"], MAX_XY_SPEED_M_S)
            self._line = _LineFlight((p[0], p[1], p[2]), target, self.now_s, speed)

    def _orbit_step(self) -> None:
        """One physics step of the orbit: the approach line, then the point round the
        circle at the commanded speed (Hold after the commanded turns)."""
        o = self._orbit
        if o is None:
            return
        if self._orbit_phase == "approach":
            assert self._line is not None
            sp, at_end = self._line.setpoint(self.now_s)
            self.vehicle.set_setpoint(sp)
            if at_end:
                self._orbit_phase = "circle"
                self._line = None
                self.log(f"t={self.now_s:.3f}s orbit: on the circle")
            return
        dtheta = o.angular_rate_rad_s * self.vehicle_dt()
        self._orbit_theta = math.remainder(self._orbit_theta + dtheta, 2 * math.pi)
        self._orbit_turned += abs(dtheta)
        sp = o.setpoint(self._orbit_theta)
        self.vehicle.set_setpoint(sp)
        self.flown_sp = sp
        if o.orbits > 0 and self._orbit_turned >= o.orbits * 2 * math.pi:
            self.log(f"t={self.now_s:.3f}s orbit: {o.orbits:g} turns done, holding")
            self._enter(px4.AUTO_LOITER)

    def vehicle_dt(self) -> float:
        """The vehicle's physics step, s."""
        return 1.0 / float(self.vehicle.physics_hz)

    # ---- reposition ("Go to location") --------------------------------------------
    def _reposition_command(self, msg) -> int:
        """MAV_CMD_DO_REPOSITION as PX4 takes it: switch to Hold and fly there. param1
        ground speed (m/s; -1 or NaN: MPC_XY_CRUISE), param5/6 latitude/longitude (deg;
        COMMAND_INT: x/y in degE7), param7 altitude (m above sea level, or above home in
        a *_RELATIVE_ALT frame); NaN (or INT32_MAX) keeps that coordinate."""
        if msg.get_type() == "COMMAND_INT":
            lat = math.nan if msg.x == 0x7FFFFFFF else msg.x * 1e-7
            lon = math.nan if msg.y == 0x7FFFFFFF else msg.y * 1e-7
            alt = float(msg.z) + (self.cfg.home.alt_m if msg.frame in RELATIVE_ALT_FRAMES else 0.0)
        else:
            lat, lon, alt = float(msg.param5), float(msg.param6), float(msg.param7)
        speed = float(msg.param1)
        return self.reposition(lat, lon, alt, speed if speed > 0 else math.nan)

    def reposition(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_m_s: float
    ) -> int:
        """Hold, flying straight to (lat, lon, alt AMSL) at speed_m_s (NaN: MPC_XY_CRUISE);
        NaN coordinates are kept. Returns the MAV_RESULT (refused landed or disarmed)."""
        if not self.armed or self._truth.on_ground:
            self.statustext(px4.MAV_SEVERITY_CRITICAL, "Reposition denied: landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        p = [float(x) for x in self._truth.position_ned_m]
        end = self.geodetic_to_ned(lat_deg, lon_deg, alt_amsl_m - self.cfg.home.alt_m, p)
        if not (
            all(math.isfinite(x) for x in end)
            and math.hypot(end[0] - p[0], end[1] - p[1]) <= MAX_REPOSITION_M
            and -end[2] >= 0.0
        ):
            return px4.MAV_RESULT_DENIED
        speed = speed_m_s if math.isfinite(speed_m_s) else self.params["MPC_XY_CRUISE"]
        self.failsafe = False
        self._enter(px4.AUTO_LOITER)
        start, target = (p[0], p[1], p[2]), (end[0], end[1], end[2])
        self._line = _LineFlight(start, target, self.now_s, min(speed, MAX_XY_SPEED_M_S))
        self.log(f"t={self.now_s:.3f}s reposition to {[round(x, 2) for x in end]} at {speed:g} m/s")
        return px4.MAV_RESULT_ACCEPTED

    # ---- mission flight (AUTO.MISSION) --------------------------------------------
    def _mission_restart(self) -> None:
        """(Re)start the mission flight at its current item (item 0 of a new plan)."""
        self._mis_plan = self.mission.changed
        self._mis_phase = ""
        self._line = None
        self._mis_speed = self.params["MPC_XY_CRUISE"]
        self._broadcast(self.mission.current_msg(active=True))
        self.log(f"t={self.now_s:.3f}s mission: from item {self.mission.current}")

    def _mission_next(self, reached: bool) -> None:
        """On to the next item (MISSION_ITEM_REACHED first if the current one was flown)."""
        self.log(f"t={self.now_s:.3f}s mission: item {self.mission.current} done")
        if reached:
            self._broadcast(mavlink2.MAVLink_mission_item_reached_message(self.mission.current))
        self.mission.current += 1
        self._mis_phase = ""
        self._line = None
        self._broadcast(self.mission.current_msg(active=True))

    def _mission_step(self) -> None:
        """One physics step of the mission: start the current item, fly it, or wait for
        the climb. Items are flown rest to rest (PX4 would round the corners)."""
        items, tr = self.mission.items, self._truth
        p = [float(x) for x in tr.position_ned_m]
        if self._mis_phase == "takeoff":
            if abs(-p[2] - self._mis_target_alt) >= TAKEOFF_REACHED_M:
                return
            self._mis_phase = ""
            if items[self.mission.current].command == px4.MAV_CMD_NAV_TAKEOFF:
                self._mission_next(reached=True)
            return
        if self._mis_phase == "fly":
            assert self._line is not None
            sp, at_end = self._line.setpoint(self.now_s)
            self.vehicle.set_setpoint(sp)
            item = items[self.mission.current]
            radius = item.params[1] if item.command == MAV_CMD_NAV_WAYPOINT else 0.0
            if at_end and math.dist(p, self._line.end) <= max(radius, 0.5):
                if item.command == px4.MAV_CMD_NAV_LAND:
                    self._broadcast(mavlink2.MAVLink_mission_item_reached_message(item.seq))
                    self._mis_phase = "land"
                    self.vehicle.land()
                elif item.command == px4.MAV_CMD_NAV_LOITER_UNLIM:
                    self._broadcast(mavlink2.MAVLink_mission_item_reached_message(item.seq))
                    self._mis_phase = "done"  # loiters there until told otherwise
                else:
                    self._mission_next(reached=True)
            return
        if self.mission.current >= len(items):  # the end: hold at the last point
            self._mis_phase = "done"
            self.vehicle.hold()
            self.log(f"t={self.now_s:.3f}s mission: finished, holding")
            return
        item = items[self.mission.current]
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            if item.params[1] > 0:
                self._mis_speed = min(item.params[1], MAX_XY_SPEED_M_S)
            self._mission_next(reached=True)  # PX4 reports DO items reached too
            return
        if item.command >= FIRST_DO_COMMAND:  # other DO_/condition items: passed over
            self._mission_next(reached=True)
            return
        if item.command == px4.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._mission_next(reached=True)
            self._enter(px4.AUTO_RTL)
            return
        alt = item.alt_rel_m if math.isfinite(item.alt_rel_m) else -p[2]
        if tr.on_ground:  # take off first, as PX4 does for a mission started landed
            if item.command == px4.MAV_CMD_NAV_LAND:
                self._mission_next(reached=True)
                return
            if alt < 0.5:
                alt = self.params["MIS_TAKEOFF_ALT"]
            self._mis_target_alt = alt
            self._mis_phase = "takeoff"
            self.vehicle.takeoff(alt)
            return
        end = self.geodetic_to_ned(item.lat_deg, item.lon_deg, alt, p)
        if item.command == px4.MAV_CMD_NAV_LAND:
            end[2] = p[2]  # over the landing point first, then down
        start, target = (p[0], p[1], p[2]), (end[0], end[1], end[2])
        self._line = _LineFlight(start, target, self.now_s, self._mis_speed)
        self._mis_phase = "fly"

    # ---- return to launch ---------------------------------------------------------
    def _rtl_begin(self) -> None:
        """Enter the return: climb (vertically, here) to RTL_RETURN_ALT if lower."""
        p = self._truth.position_ned_m
        if self._truth.on_ground:  # (an offboard loss on the ground): stay there
            self._rtl_phase = "land"
            self.vehicle.land()
            return
        self._rtl_alt_m = max(-float(p[2]), self.params["RTL_RETURN_ALT"])
        self._rtl_dest_ne = fence.return_destination(
            (float(p[0]), float(p[1])), self._rally, int(self.params["RTL_TYPE"])
        )
        self._rtl_phase = "climb"
        self.vehicle.set_setpoint(
            Setpoint(position_ned_m=(float(p[0]), float(p[1]), -self._rtl_alt_m))
        )
        self.log(f"t={self.now_s:.3f}s return: climb to {self._rtl_alt_m:.1f} m")

    def _rtl_step(self) -> None:
        """One physics step of the return: climb -> back over home at MPC_XY_CRUISE along
        a straight line (a point moving at that speed, with its velocity fed forward)
        -> land (AUTO.LAND's descent) and disarm on touchdown."""
        tr = self._truth
        p = tr.position_ned_m
        if self._rtl_phase == "climb":
            if abs(-float(p[2]) - self._rtl_alt_m) >= RTL_CLIMB_REACHED_M:
                return
            self._rtl_phase = "return"
            z = -self._rtl_alt_m
            dn, de = self._rtl_dest_ne
            self._line = _LineFlight(
                (float(p[0]), float(p[1]), z),
                (dn, de, z),
                self.now_s,
                self.params["MPC_XY_CRUISE"],
            )
            where = "home" if (dn, de) == (0.0, 0.0) else f"rally point ({dn:.1f}, {de:.1f}) m"
            self.log(
                f"t={self.now_s:.3f}s return: to {where} at {self.params['MPC_XY_CRUISE']:g} m/s"
            )
        assert self._line is not None
        sp, at_end = self._line.setpoint(self.now_s)
        self.vehicle.set_setpoint(sp)
        home_err = math.hypot(
            float(p[0]) - self._rtl_dest_ne[0], float(p[1]) - self._rtl_dest_ne[1]
        )
        if (
            at_end
            and home_err < RTL_HOME_REACHED_M
            and (float(np.linalg.norm(tr.velocity_ned_m_s)) < RTL_HOME_SPEED_M_S)
        ):
            self._rtl_phase = "land"
            self.vehicle.land()
            self.log(f"t={self.now_s:.3f}s return: over home ({home_err:.2f} m), landing")

    def send_streams(self) -> None:
        """Send every stream message that is due at the current sim time."""
        now = self.now_s
        if now + 1e-9 < self._streams_due_s:  # most physics steps: nothing is due
            return
        due = math.inf
        for name, st in self.links.items():
            for msg_name, s in st.streams.items():
                if now + 1e-9 >= s.next_s:
                    s.next_s += s.period_s
                    if s.next_s < now - s.period_s:  # after a pause: no burst to catch up
                        s.next_s = now + s.period_s
                    self._send(name, self._build(msg_name))
                due = min(due, s.next_s)
        self._streams_due_s = due

    def heartbeat(self) -> mavlink2.MAVLink_heartbeat_message:
        """The HEARTBEAT for the current state."""
        if self.failsafe:
            status = px4.MAV_STATE_CRITICAL
        else:
            status = px4.MAV_STATE_ACTIVE if self.armed else px4.MAV_STATE_STANDBY
        return mavlink2.MAVLink_heartbeat_message(
            self.cfg.mav_type,
            px4.MAV_AUTOPILOT_PX4,
            px4.base_mode_for(self.mode, self.armed),
            self.mode.custom_mode,
            status,
            3,
        )

    # ---- message builders --------------------------------------------------------------
    def _build(self, name: str):
        tr = self._truth
        tb = self.time_boot_ms
        p, v, a = tr.position_ned_m, tr.velocity_ned_m_s, tr.accel_ned_m_s2
        q = tr.q_LB
        w = tr.rates_frd_rad_s
        if name == "HEARTBEAT":
            return self.heartbeat()
        if name == "TIMESYNC":
            return mavlink2.MAVLink_timesync_message(0, self.now_ns())
        if name == "LOCAL_POSITION_NED":
            return mavlink2.MAVLink_local_position_ned_message(tb, *map(float, p), *map(float, v))
        if name == "ATTITUDE":
            r, pi, y = tr.euler_rad
            return mavlink2.MAVLink_attitude_message(tb, r, pi, y, *map(float, w))
        if name == "ATTITUDE_QUATERNION":
            return mavlink2.MAVLink_attitude_quaternion_message(
                tb, *map(float, q), *map(float, w), [0.0, 0.0, 0.0, 0.0]
            )
        if name == "ODOMETRY":
            v_b = tr.R_LB.T @ np.asarray(v, dtype=float)
            nan21 = [math.nan] + [0.0] * 20
            return mavlink2.MAVLink_odometry_message(
                self.time_usec,
                px4.MAV_FRAME_LOCAL_NED,
                px4.MAV_FRAME_BODY_FRD,
                *map(float, p),
                [float(x) for x in q],
                *map(float, v_b),
                *map(float, w),
                nan21,
                nan21,
                0,
                mavlink2.MAV_ESTIMATOR_TYPE_NAIVE,
                100,
            )
        if name == "HIGHRES_IMU":
            f_b = tr.R_LB.T @ (np.asarray(a, dtype=float) - np.array([0.0, 0.0, G_M_S2]))
            alt = self.cfg.home.alt_m - float(p[2])
            return mavlink2.MAVLink_highres_imu_message(
                self.time_usec,
                *map(float, f_b),
                *map(float, w),
                0.2,
                0.0,
                0.4,
                _isa_pressure_pa(alt) * HPA_PER_PA,
                0.0,
                alt,
                15.0,
                0x1E3F,  # acc, gyro, abs_pressure, pressure_alt, temperature
                0,
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon = self.ned_to_geodetic(p)
            hdg = math.degrees(tr.euler_rad[2]) % 360.0
            return mavlink2.MAVLink_global_position_int_message(
                tb,
                round(lat * 1e7),
                round(lon * 1e7),
                round((self.cfg.home.alt_m - float(p[2])) * 1000),
                round(-float(p[2]) * 1000),
                *(int(np.clip(round(float(x) * 100), -32768, 32767)) for x in v),
                round(hdg * 100) % 36000,
            )
        if name == "SYS_STATUS":
            return mavlink2.MAVLink_sys_status_message(
                SENSORS_OK, SENSORS_OK, SENSORS_OK, 300, 16200, -1, 100, 0, 0, 0, 0, 0, 0
            )
        if name == "EXTENDED_SYS_STATE":
            if tr.on_ground:
                landed = px4.MAV_LANDED_STATE_ON_GROUND
            elif self.mode == px4.AUTO_TAKEOFF:
                landed = px4.MAV_LANDED_STATE_TAKEOFF
            elif self.mode == px4.AUTO_LAND:
                landed = px4.MAV_LANDED_STATE_LANDING
            else:
                landed = px4.MAV_LANDED_STATE_IN_AIR
            return mavlink2.MAVLink_extended_sys_state_message(px4.MAV_VTOL_STATE_UNDEFINED, landed)
        if name == "HOME_POSITION":
            h = self.cfg.home
            return mavlink2.MAVLink_home_position_message(
                round(h.lat_deg * 1e7),
                round(h.lon_deg * 1e7),
                round(h.alt_m * 1000),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                self.time_usec,
            )
        if name == "SYSTEM_TIME":
            unix_us = int((self._wall_unix_at_boot_s + self.now_s) * US_PER_S)
            return mavlink2.MAVLink_system_time_message(unix_us, tb)
        if name == "POSITION_TARGET_LOCAL_NED":
            sp = self.flown_sp
            if sp is None:
                mask = 0xFFF & ~0  # nothing flown from offboard
                return mavlink2.MAVLink_position_target_local_ned_message(
                    tb, px4.MAV_FRAME_LOCAL_NED, mask, *([math.nan] * 11)
                )
            pos, vel, acc = sp.position_ned_m, sp.velocity_ned_m_s, sp.accel_ned_m_s2
            mask = 0
            for k, x in enumerate((*pos, *vel, *acc)):  # ignore bits 1 << 0 .. 1 << 8
                if math.isnan(x):
                    mask |= 1 << k
            if math.isnan(sp.yaw_rad):
                mask |= 1024
            if math.isnan(sp.yaw_rate_rad_s):
                mask |= 2048
            return mavlink2.MAVLink_position_target_local_ned_message(
                tb,
                px4.MAV_FRAME_LOCAL_NED,
                mask,
                *pos,
                *vel,
                *acc,
                sp.yaw_rad,
                sp.yaw_rate_rad_s,
            )
        raise KeyError(name)

    def _autopilot_version(self):
        return mavlink2.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            self.cfg.system_id,
        )

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_rel_m: float, keep: list[float]
    ) -> list[float]:
        """(lat, lon) deg and height above home (m) -> local NED (m), flat earth about
        home (the inverse of :meth:`ned_to_geodetic`); a NaN input keeps ``keep``'s."""
        h = self.cfg.home
        out = list(keep)
        if math.isfinite(lat_deg):
            out[0] = math.radians(lat_deg - h.lat_deg) * EARTH_RADIUS_M
        if math.isfinite(lon_deg):
            east_m_per_rad = EARTH_RADIUS_M * math.cos(math.radians(h.lat_deg))
            out[1] = math.radians(lon_deg - h.lon_deg) * east_m_per_rad
        if math.isfinite(alt_rel_m):
            out[2] = -alt_rel_m
        return out

    def ned_to_geodetic(self, p_ned_m) -> tuple[float, float]:
        """Local NED position (m) -> (lat, lon) deg, flat earth about home."""
        h = self.cfg.home
        lat = h.lat_deg + math.degrees(float(p_ned_m[0]) / EARTH_RADIUS_M)
        lon = h.lon_deg + math.degrees(
            float(p_ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(h.lat_deg)))
        )
        return lat, lon


def _isa_pressure_pa(alt_m: float) -> float:
    """ISA static pressure (Pa) at geopotential altitude alt_m (troposphere)."""
    return SEA_LEVEL_PA * max(0.0, 1.0 - 2.25577e-5 * alt_m) ** 5.25588
