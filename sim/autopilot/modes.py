"""The shim's commander: the mode and arming state machine (PX4's commander).

Owns the state HEARTBEAT reports (mode, armed, failsafe; :mod:`sim.autopilot.telemetry`
builds it), and sends one at once on every mode or arming change. The commands that
reach it (MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE and the SET_MODE message,
MAV_CMD_NAV_TAKEOFF / _LAND / _RETURN_TO_LAUNCH) are decoded in
:mod:`sim.autopilot.commands`; this module decides them:

* Modes: POSCTL and AUTO.LOITER (both: position hold), OFFBOARD, AUTO.TAKEOFF,
  AUTO.LAND, AUTO.RTL (refused on the ground), AUTO.MISSION (a plan, armed only),
  POSCTL.ORBIT (only through MAV_CMD_DO_ORBIT). Manual-input modes (MANUAL,
  STABILIZED, ACRO, ALTCTL) and AUTO.READY are refused with TEMPORARILY_REJECTED and a
  STATUSTEXT (no RC), as PX4 refuses them without RC.
* Start mode (decision): a ground start is disarmed in AUTO.LOITER; an airborne start
  is armed in POSCTL.
* Arming: accepted (already armed: accepted, no change); disarming in the air is
  TEMPORARILY_REJECTED unless forced (21196). A vehicle that has flown since it was
  armed disarms when it touches down in AUTO.LAND, AUTO.RTL or a mission's land.
* OFFBOARD: entry needs the newest valid setpoint to be younger than COM_OF_LOSS_T
  (sim time), else TEMPORARILY_REJECTED. In OFFBOARD, a stream gap longer than
  COM_OF_LOSS_T switches to the loss action (COM_OBL_RC_ACT), flags failsafe
  (system_status CRITICAL until the next accepted mode change) and says so in a
  STATUSTEXT.
* Takeoff: armed and on the ground only; to the given altitude or MIS_TAKEOFF_ALT
  above home; AUTO.LOITER once there.

:meth:`ModeServer.step` runs the current mode after each physics step: it hands the
flying of RTL, MISSION, a reposition and ORBIT to :mod:`sim.autopilot.navigator` and
:mod:`sim.autopilot.orbit`, body-rate offboard to :mod:`sim.autopilot.offboard`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from mavlink_bridge import px4
from sim.vehicle.base import VehicleTruth

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim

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
HOLD_MODES = (px4.AUTO_LOITER, px4.POSCTL)
REFUSED_MODES = (
    px4.MANUAL,
    px4.STABILIZED,
    px4.ACRO,
    px4.ALTCTL,
    px4.AUTO_READY,
)
TAKEOFF_REACHED_M = 0.5


class ModeServer:
    """Mode, arming and failsafe of one :class:`~sim.autopilot.shim.AutopilotShim`."""

    def __init__(self, ap: AutopilotShim, *, airborne_start: bool):
        self.ap = ap
        self.armed = bool(airborne_start)
        #: the vehicle left the ground since it was last armed (an airborne start has)
        self._flown_since_arm = bool(airborne_start)
        self.mode: px4.Px4Mode = px4.POSCTL if airborne_start else px4.AUTO_LOITER
        self.failsafe = False
        self.mode_log: list[tuple[float, px4.Px4Mode]] = []  # (sim time, mode entered)
        self._takeoff_alt_m = 0.0

    def enter(self, mode: px4.Px4Mode) -> None:
        """Switch to ``mode`` (no checks) and start what it flies."""
        ap = self.ap
        if mode == self.mode:
            return
        ap.log(f"t={ap.now_s:.3f}s mode {self.mode.name} -> {mode.name}")
        self.mode = mode
        self.mode_log.append((ap.now_s, mode))
        ap.navigator.line = None
        ap.orbit.line = None
        ap._broadcast(ap.heartbeat())  # announce the change now, not at the next 1 Hz tick
        if mode in HOLD_MODES:
            ap.vehicle.hold()
            ap.offboard.flown_sp = None
        elif mode == px4.AUTO_LAND:
            ap.vehicle.land()
            ap.offboard.flown_sp = None
        elif mode == px4.AUTO_RTL:
            ap.offboard.flown_sp = None
            ap.navigator.rtl_begin()
        elif mode == px4.AUTO_MISSION:
            ap.offboard.flown_sp = None
            ap.navigator.mission_restart()
        elif mode == px4.POSCTL_ORBIT:
            ap.offboard.flown_sp = None
            ap.orbit.begin()
        elif mode == px4.OFFBOARD:
            ap.offboard.on_enter()

    def request_mode(self, mode: px4.Px4Mode) -> int:
        """Try to switch to ``mode``; returns the MAV_RESULT as PX4 would."""
        ap = self.ap
        if mode in REFUSED_MODES:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, f"Switching to {mode.name} is not possible")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.OFFBOARD and not ap.offboard.signal_fresh():
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Switching to Offboard is not possible")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.POSCTL_ORBIT:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Orbit: use MAV_CMD_DO_ORBIT")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == px4.AUTO_TAKEOFF:
            return self.takeoff(math.nan)
        if mode == px4.AUTO_MISSION and not (ap.mission.items and self.armed):
            why = "no mission" if not ap.mission.items else "disarmed"
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, f"Mission denied: {why}")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if mode in (px4.AUTO_LAND, px4.AUTO_RTL) and (ap._truth.on_ground or not self.armed):
            if mode == px4.AUTO_RTL:
                ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Return denied: landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe = False
        self.enter(mode)
        return px4.MAV_RESULT_ACCEPTED

    def arm(self, arm: bool, force: bool) -> int:
        """Arm/disarm; returns the MAV_RESULT."""
        ap = self.ap
        if arm:
            if not self.armed:
                self.armed = True
                self._flown_since_arm = False
                ap.vehicle.set_armed(True)
                ap.log(f"t={ap.now_s:.3f}s armed")
                ap._broadcast(ap.heartbeat())
            return px4.MAV_RESULT_ACCEPTED
        if not self.armed:
            return px4.MAV_RESULT_ACCEPTED
        if not ap._truth.on_ground and not force:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = False
        ap.vehicle.set_armed(False)
        ap.log(f"t={ap.now_s:.3f}s disarmed")
        ap._broadcast(ap.heartbeat())
        return px4.MAV_RESULT_ACCEPTED

    def takeoff(self, altitude_amsl_m: float) -> int:
        """AUTO.TAKEOFF to ``altitude_amsl_m`` (NaN: MIS_TAKEOFF_ALT above home); only
        armed and on the ground (decision: in the air it is refused, not re-flown)."""
        ap = self.ap
        if not self.armed:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        if not ap._truth.on_ground:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Takeoff denied: already flying")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        rel = (
            ap.params["MIS_TAKEOFF_ALT"]
            if not math.isfinite(altitude_amsl_m)
            else altitude_amsl_m - ap.cfg.home.alt_m
        )
        if not 0.5 <= rel <= 1000.0:
            return px4.MAV_RESULT_DENIED
        self._takeoff_alt_m = rel
        ap.vehicle.takeoff(rel)
        self.failsafe = False
        ap.offboard.flown_sp = None
        ap.log(f"t={ap.now_s:.3f}s mode {self.mode.name} -> AUTO.TAKEOFF ({rel:.1f} m)")
        self.mode = px4.AUTO_TAKEOFF
        self.mode_log.append((ap.now_s, self.mode))
        ap._broadcast(ap.heartbeat())
        return px4.MAV_RESULT_ACCEPTED

    def step(self, truth: VehicleTruth) -> None:
        """After a physics step: offboard loss, takeoff done, the flight of the current
        mode, disarm on landing."""
        ap = self.ap
        nav = ap.navigator
        if self.armed and not truth.on_ground:
            self._flown_since_arm = True
        if self.mode == px4.OFFBOARD and not ap.offboard.signal_fresh():
            action = OBL_ACTIONS[int(ap.params["COM_OBL_RC_ACT"])]
            ap.counters.offboard_losses += 1
            ap.statustext(
                px4.MAV_SEVERITY_CRITICAL,
                f"Offboard signal lost: failsafe {action.name}",
            )
            self.failsafe = True
            self.enter(action)
        elif self.mode == px4.AUTO_TAKEOFF:
            if abs(-truth.position_ned_m[2] - self._takeoff_alt_m) < TAKEOFF_REACHED_M:
                self.enter(px4.AUTO_LOITER)
        elif self.mode == px4.AUTO_RTL and nav.rtl_phase != "land":
            nav.rtl_step()
        elif self.mode == px4.AUTO_MISSION and nav.mis_phase not in ("land", "done"):
            nav.mission_step()
        elif self.mode == px4.AUTO_LOITER and nav.line is not None:
            ap.vehicle.set_setpoint(nav.line.setpoint(ap.now_s)[0])  # a reposition
        elif self.mode == px4.POSCTL_ORBIT:
            ap.orbit.step()
        elif self.mode == px4.OFFBOARD and ap.offboard.att_rates is not None:
            ap.offboard.rates_step()
        elif (
            truth.on_ground
            and self.armed
            # PX4 disarms on landing only a vehicle that has flown since it was armed; one
            # armed on the ground (again, after a landing) waits for its takeoff
            and self._flown_since_arm
            and (
                self.mode in (px4.AUTO_LAND, px4.AUTO_RTL)
                or (self.mode == px4.AUTO_MISSION and nav.mis_phase == "land")
            )
        ):
            self.armed = False
            ap.vehicle.set_armed(False)
            ap.log(f"t={ap.now_s:.3f}s landed, disarmed")
            ap._broadcast(ap.heartbeat())
