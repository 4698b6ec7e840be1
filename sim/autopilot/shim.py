"""PX4-style autopilot shim: the vehicle side of MAVLink, on the sim clock.

:class:`AutopilotShim` is a small facade: it owns the clock, the links and the truth,
and composes one server per MAVLink service, as MAVSDK-Python splits its servers
(DESIGN.md "MAVLink interface" for the PX4 facts they follow):

* :mod:`sim.autopilot.modes`: the mode and arming state machine (HEARTBEAT's state;
  offboard loss, takeoff done, disarm on landing);
* :mod:`sim.autopilot.commands`: COMMAND_LONG / COMMAND_INT / SET_MODE -> COMMAND_ACK;
* :mod:`sim.autopilot.params`: PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE;
* :mod:`sim.autopilot.offboard`: SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET
  (proof of life, latency, the setpoint flown);
* :mod:`sim.autopilot.telemetry`: the streams (HEARTBEAT, TIMESYNC, positions,
  attitude, ...) per link at PX4's onboard rates, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE;
* :mod:`sim.autopilot.mission`: the mission protocol (mission, geofence and rally plans);
* :mod:`sim.autopilot.navigator`: the flying of DO_REPOSITION, AUTO.MISSION and
  AUTO.RTL, and the geofence check (:mod:`sim.autopilot.fence`);
* :mod:`sim.autopilot.orbit`: MAV_CMD_DO_ORBIT and POSCTL.ORBIT.

Here: STATUSTEXT (every service's; throttled for bad input), the dispatch of received
messages (ones for another system are ignored), and the map between F_L (NED about
home) and geodetic coordinates: the JSBSim adapter's WGS-84 local-level map
(:class:`sim.vehicle.geodesy.LocalLevelMap`), so that GLOBAL_POSITION_INT is JSBSim's
own latitude/longitude and a DO_REPOSITION, DO_ORBIT, mission, fence or rally
coordinate is the point JSBSim flies to.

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

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.units import MS_PER_S, NS_PER_S, US_PER_S
from sim.autopilot.commands import CommandServer
from sim.autopilot.mission import MissionProtocol
from sim.autopilot.modes import LOSS_ACTIONS, ModeServer
from sim.autopilot.navigator import MISSION_MESSAGES, Navigator
from sim.autopilot.offboard import OffboardServer
from sim.autopilot.orbit import OrbitServer
from sim.autopilot.params import PARAM_MESSAGES, ParamServer
from sim.autopilot.telemetry import (
    GCS_RATES_HZ,
    MSG_IDS,
    MSG_NAMES,
    ONBOARD_RATES_HZ,
    LinkState,
    TelemetryServer,
)
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import Setpoint, Vehicle, VehicleTruth
from sim.vehicle.geodesy import LocalLevelMap

__all__ = [
    "GCS_RATES_HZ",
    "LOSS_ACTIONS",
    "MSG_IDS",
    "MSG_NAMES",
    "ONBOARD_RATES_HZ",
    "AutopilotShim",
    "MessageSink",
    "ShimConfig",
    "ShimCounters",
]

STATUSTEXT_MIN_INTERVAL_S = 0.1  # wall clock; a UI throttle, not estimation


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
            name: LinkState(
                sink, rates.get(name, GCS_RATES_HZ if name == "gcs" else ONBOARD_RATES_HZ)
            )
            for name, sink in links.items()
        }
        self.counters = ShimCounters()
        #: F_L <-> geodetic: the JSBSim adapter's own map (sim.vehicle.geodesy), so the
        #: latitude/longitude reported and flown to are JSBSim's
        self.map = LocalLevelMap.about(config.home)
        self._truth: VehicleTruth = vehicle.truth()
        self.now_s = self._truth.time_s
        self._last_text_wall: dict[str, float] = {}
        self._recent_texts: deque[float] = deque()
        #: called with (command, params 1-7, source ids, target ids) for every command
        self.on_command: Callable[[int, tuple, tuple[int, int], tuple[int, int]], None] | None = (
            None
        )
        # the mission, geofence and rally plans and their protocol
        self.mission = MissionProtocol(config.home.alt_m, (config.system_id, config.component_id))
        # the services
        self.modes = ModeServer(self, airborne_start=airborne_start)
        self.param_server = ParamServer(self)
        self.offboard = OffboardServer(self)
        self.navigator = Navigator(self)
        self.orbit = OrbitServer(self)
        self.telemetry = TelemetryServer(self)
        self.commands = CommandServer(self)
        if not airborne_start:
            vehicle.set_armed(False)

    # ---- the services' state, as the shim has always shown it ------------------------
    @property
    def mode(self) -> px4.Px4Mode:
        """The current mode."""
        return self.modes.mode

    @property
    def armed(self) -> bool:
        return self.modes.armed

    @property
    def failsafe(self) -> bool:
        """In failsafe (HEARTBEAT system_status CRITICAL) until the next accepted mode change."""
        return self.modes.failsafe

    @property
    def mode_log(self) -> list[tuple[float, px4.Px4Mode]]:
        """(sim time, mode entered) for every mode change."""
        return self.modes.mode_log

    @property
    def params(self) -> dict[str, float]:
        """PX4 parameters by name (the dict itself: writing it sets them)."""
        return self.param_server.values

    @property
    def flown_sp(self) -> Setpoint | None:
        return self.offboard.flown_sp

    @property
    def latest_sp(self) -> Setpoint | None:
        return self.offboard.latest_sp

    @property
    def latest_due_sp(self) -> Setpoint | None:
        return self.offboard.latest_due_sp

    @property
    def last_sp_rx_s(self) -> float:
        return self.offboard.last_sp_rx_s

    @property
    def last_sp_stamp_ms(self) -> int:
        return self.offboard.last_sp_stamp_ms

    @property
    def stamp_ceiling_s(self) -> float | None:
        """Set by the pipelined lockstep (see :mod:`sim.autopilot.offboard`)."""
        return self.offboard.stamp_ceiling_s

    @stamp_ceiling_s.setter
    def stamp_ceiling_s(self, value: float | None) -> None:
        self.offboard.stamp_ceiling_s = value

    @property
    def fence_breach_s(self) -> float | None:
        """The sim time of the last geofence breach action, s."""
        return self.navigator.fence_breach_s

    # ---- time -----------------------------------------------------------------
    @property
    def time_boot_ms(self) -> int:
        """Sim time since boot, ms (the one clock)."""
        return int(self.now_s * MS_PER_S)

    @property
    def time_usec(self) -> int:
        """Sim time since boot, µs."""
        return round(self.now_s * US_PER_S)

    def now_ns(self) -> int:
        """Sim time since boot, ns."""
        return round(self.now_s * NS_PER_S)

    def vehicle_dt(self) -> float:
        """The vehicle's physics step, s."""
        return 1.0 / float(self.vehicle.physics_hz)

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

    def heartbeat(self) -> mavlink2.MAVLink_heartbeat_message:
        """The HEARTBEAT for the current state."""
        return self.telemetry.heartbeat()

    def send_streams(self) -> None:
        """Send every stream message that is due at the current sim time."""
        self.telemetry.send_streams()

    # ---- the state machine and flights (see the services) --------------------------
    def offboard_signal_fresh(self) -> bool:
        """The newest valid setpoint is younger than COM_OF_LOSS_T (sim time)."""
        return self.offboard.signal_fresh()

    def request_mode(self, mode: px4.Px4Mode) -> int:
        """Try to switch to ``mode``; returns the MAV_RESULT as PX4 would."""
        return self.modes.request_mode(mode)

    def arm(self, arm: bool, force: bool) -> int:
        """Arm/disarm; returns the MAV_RESULT."""
        return self.modes.arm(arm, force)

    def takeoff(self, altitude_amsl_m: float) -> int:
        """AUTO.TAKEOFF to ``altitude_amsl_m`` (NaN: MIS_TAKEOFF_ALT above home)."""
        return self.modes.takeoff(altitude_amsl_m)

    def reposition(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_m_s: float
    ) -> int:
        """Hold, flying straight to (lat, lon, alt AMSL); see :mod:`sim.autopilot.navigator`."""
        return self.navigator.reposition(lat_deg, lon_deg, alt_amsl_m, speed_m_s)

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
                    self.commands.ack(link, int(msg.command), px4.MAV_RESULT_FAILED, msg)
                except Exception:
                    pass

    def _handle(self, link: str, msg) -> None:
        t = msg.get_type()
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif t == "SET_ATTITUDE_TARGET":
            self.offboard.on_attitude(msg)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.on_command(link, msg)
        elif t == "SET_MODE":
            self.commands.on_set_mode(link, msg)
        elif t in PARAM_MESSAGES:
            if msg.target_system in (0, self.cfg.system_id):
                self.param_server.handle(link, msg)
        elif t in MISSION_MESSAGES:
            if msg.target_system in (0, self.cfg.system_id):
                self.navigator.on_mission_message(link, msg)
        elif t == "TIMESYNC":
            self.telemetry.on_timesync(link, msg)

    def _on_setpoint(self, msg) -> None:
        self.offboard.on_setpoint(msg)

    # ---- the physics step ----------------------------------------------------------
    def before_step(self) -> None:
        """Apply setpoints whose effect time has come (OFFBOARD only)."""
        self.offboard.before_step()

    def after_step(self, truth: VehicleTruth) -> None:
        """After a physics step: mode logic (offboard loss, takeoff/land done, the
        flight of the mode), the geofence check, streams."""
        self._truth = truth
        self.now_s = truth.time_s
        self.modes.step(truth)
        self.navigator.fence_tick()
        self.telemetry.send_streams()

    # ---- geodesy ---------------------------------------------------------------------
    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_rel_m: float, keep: list[float]
    ) -> list[float]:
        """(lat, lon) deg and height above home (m) -> local NED (m) through
        :attr:`map` (the inverse of :meth:`ned_to_geodetic`); a NaN input keeps
        ``keep``'s."""
        out = list(keep)
        if math.isfinite(lat_deg) or math.isfinite(lon_deg):
            m = self.map
            n, e, _ = m.geodetic_to_ned(lat_deg, lon_deg, m.h0_m)
            if math.isfinite(lat_deg):
                out[0] = n
            if math.isfinite(lon_deg):
                out[1] = e
        if math.isfinite(alt_rel_m):
            out[2] = -alt_rel_m
        return out

    def ned_to_geodetic(self, p_ned_m) -> tuple[float, float]:
        """Local NED position (m) -> (lat, lon) deg through :attr:`map`."""
        lat, lon, _ = self.map.ned_to_geodetic(float(p_ned_m[0]), float(p_ned_m[1]), 0.0)
        return lat, lon
