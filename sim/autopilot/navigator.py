"""The shim's navigator: the flying of reposition, mission and return, and the geofence.

Owns MAV_CMD_DO_REPOSITION (192, decoded here: Hold, flying straight to the point, as
QGroundControl's "Go to location"), the flight of AUTO.MISSION (MISSION_CURRENT,
MISSION_ITEM_REACHED; the plan itself and its protocol, MISSION_COUNT / _ITEM_INT /
_REQUEST_INT / _ACK / _CLEAR_ALL / _SET_CURRENT, are :mod:`sim.autopilot.mission`'s,
whose messages pass through :meth:`Navigator.on_mission_message`), the flight of
AUTO.RTL, and the geofence check. Orbit is :mod:`sim.autopilot.orbit`.

* AUTO.RTL (PX4's default return): climb to RTL_RETURN_ALT above home if lower, fly to
  above home (or the closest rally point by RTL_TYPE: 0 closest of home and rally
  points; 1 rally point first) at MPC_XY_CRUISE, land there (disarmed by
  :mod:`sim.autopilot.modes` on touchdown).
* AUTO.MISSION: a mission started landed takes off first; waypoints flown rest to rest
  at MPC_XY_CRUISE or the plan's DO_CHANGE_SPEED, MISSION_CURRENT and
  MISSION_ITEM_REACHED as it goes; a land item lands and disarms; at the end it holds.
* Geofence (:mod:`sim.autopilot.fence`): checked every 200 ms of sim time while armed
  and in the air; a breach says "Geofence violated" and takes GF_ACTION (1 warning, the
  default; 2 Hold; 3 Return; 5 Land; 0 none).

Each flight is a straight line from rest to rest (:class:`LineFlight`): a point moving
along it, flown as position + velocity + acceleration setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from sim.autopilot import fence
from sim.autopilot.mission import (
    FENCE,
    FIRST_DO_COMMAND,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_WAYPOINT,
    RALLY,
)
from sim.autopilot.modes import TAKEOFF_REACHED_M
from sim.vehicle.base import Setpoint

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim

#: GF_ACTION -> the mode a breach switches to (warning and none: no switch)
GF_MODES = {
    fence.GF_ACTION_HOLD: px4.AUTO_LOITER,
    fence.GF_ACTION_RTL: px4.AUTO_RTL,
    fence.GF_ACTION_LAND: px4.AUTO_LAND,
}
#: return: height error that ends the climb, and distance / speed over home that ends
#: the flight back (then it lands), m and m/s
RTL_CLIMB_REACHED_M = 0.5
RTL_HOME_REACHED_M = 0.3
RTL_HOME_SPEED_M_S = 0.3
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
class LineFlight:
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


class Navigator:
    """Reposition, mission and return flights and the geofence of one shim."""

    def __init__(self, ap: AutopilotShim):
        self.ap = ap
        #: the line flown home, to a DO_REPOSITION target in Hold, or to the current
        #: mission item (None: none)
        self.line: LineFlight | None = None
        # return to launch: phase ("climb", "return", "land"), height and destination
        self.rtl_phase = ""
        self._rtl_alt_m = 0.0
        self._rtl_dest_ne: tuple[float, float] = (0.0, 0.0)
        # geofence and rally points (rebuilt when their plans change), the next check
        # time (sim s) and whether the vehicle is out of the fence
        self._fence = fence.Geofence()
        self.rally: list[tuple[float, float]] = []
        self._geo_revs = (0, 0)
        self._fence_next_s = 0.0
        self._fence_breached = False
        #: the sim time of the last breach action, s (tests read the reaction time)
        self.fence_breach_s: float | None = None
        # the flight through the mission (phase "": start the current item; "takeoff":
        # climbing first; "fly": the line; "land"; "done")
        self.mis_phase = ""
        self._mis_plan = 0
        self._mis_speed = ap.cfg.xy_cruise_m_s
        self._mis_target_alt = 0.0

    # ---- reposition ("Go to location") --------------------------------------------
    def reposition_command(self, msg) -> int:
        """MAV_CMD_DO_REPOSITION as PX4 takes it: switch to Hold and fly there. param1
        ground speed (m/s; -1 or NaN: MPC_XY_CRUISE), param5/6 latitude/longitude (deg;
        COMMAND_INT: x/y in degE7), param7 altitude (m above sea level, or above home in
        a *_RELATIVE_ALT frame); NaN (or INT32_MAX) keeps that coordinate."""
        if msg.get_type() == "COMMAND_INT":
            lat = math.nan if msg.x == INT32_MAX else msg.x * 1e-7
            lon = math.nan if msg.y == INT32_MAX else msg.y * 1e-7
            home_alt = self.ap.cfg.home.alt_m
            alt = float(msg.z) + (home_alt if msg.frame in RELATIVE_ALT_FRAMES else 0.0)
        else:
            lat, lon, alt = float(msg.param5), float(msg.param6), float(msg.param7)
        speed = float(msg.param1)
        return self.reposition(lat, lon, alt, speed if speed > 0 else math.nan)

    def reposition(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_m_s: float
    ) -> int:
        """Hold, flying straight to (lat, lon, alt AMSL) at speed_m_s (NaN: MPC_XY_CRUISE);
        NaN coordinates are kept. Returns the MAV_RESULT (refused landed or disarmed)."""
        ap = self.ap
        if not ap.modes.armed or ap._truth.on_ground:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Reposition denied: landed")
            return px4.MAV_RESULT_TEMPORARILY_REJECTED
        p = [float(x) for x in ap._truth.position_ned_m]
        end = ap.geodetic_to_ned(lat_deg, lon_deg, alt_amsl_m - ap.cfg.home.alt_m, p)
        if not (
            all(math.isfinite(x) for x in end)
            and math.hypot(end[0] - p[0], end[1] - p[1]) <= MAX_REPOSITION_M
            and -end[2] >= 0.0
        ):
            return px4.MAV_RESULT_DENIED
        speed = speed_m_s if math.isfinite(speed_m_s) else ap.params["MPC_XY_CRUISE"]
        ap.modes.failsafe = False
        ap.modes.enter(px4.AUTO_LOITER)
        start, target = (p[0], p[1], p[2]), (end[0], end[1], end[2])
        self.line = LineFlight(start, target, ap.now_s, min(speed, MAX_XY_SPEED_M_S))
        ap.log(f"t={ap.now_s:.3f}s reposition to {[round(x, 2) for x in end]} at {speed:g} m/s")
        return px4.MAV_RESULT_ACCEPTED

    # ---- mission flight (AUTO.MISSION) --------------------------------------------
    def on_mission_message(self, link: str, msg) -> None:
        """A mission-protocol message for this system: the plan's answer, then a restart
        of the flight if the mission flown changed, and the fence rebuilt if its plans did."""
        ap = self.ap
        for reply in ap.mission.handle(msg):
            ap._send(link, reply)
        if ap.mission.changed != self._mis_plan and ap.modes.mode == px4.AUTO_MISSION:
            self.mission_restart()
        self._geo_update()

    def mission_restart(self) -> None:
        """(Re)start the mission flight at its current item (item 0 of a new plan)."""
        ap = self.ap
        self._mis_plan = ap.mission.changed
        self.mis_phase = ""
        self.line = None
        self._mis_speed = ap.params["MPC_XY_CRUISE"]
        ap._broadcast(ap.mission.current_msg(active=True))
        ap.log(f"t={ap.now_s:.3f}s mission: from item {ap.mission.current}")

    def _mission_next(self, reached: bool) -> None:
        """On to the next item (MISSION_ITEM_REACHED first if the current one was flown)."""
        ap = self.ap
        ap.log(f"t={ap.now_s:.3f}s mission: item {ap.mission.current} done")
        if reached:
            ap._broadcast(mavlink2.MAVLink_mission_item_reached_message(ap.mission.current))
        ap.mission.current += 1
        self.mis_phase = ""
        self.line = None
        ap._broadcast(ap.mission.current_msg(active=True))

    def mission_step(self) -> None:
        """One physics step of the mission: start the current item, fly it, or wait for
        the climb. Items are flown rest to rest (PX4 would round the corners)."""
        ap = self.ap
        mission = ap.mission
        items, tr = mission.items, ap._truth
        p = [float(x) for x in tr.position_ned_m]
        if self.mis_phase == "takeoff":
            if abs(-p[2] - self._mis_target_alt) >= TAKEOFF_REACHED_M:
                return
            self.mis_phase = ""
            if items[mission.current].command == px4.MAV_CMD_NAV_TAKEOFF:
                self._mission_next(reached=True)
            return
        if self.mis_phase == "fly":
            assert self.line is not None
            sp, at_end = self.line.setpoint(ap.now_s)
            ap.vehicle.set_setpoint(sp)
            item = items[mission.current]
            radius = item.params[1] if item.command == MAV_CMD_NAV_WAYPOINT else 0.0
            if at_end and math.dist(p, self.line.end) <= max(radius, 0.5):
                if item.command == px4.MAV_CMD_NAV_LAND:
                    ap._broadcast(mavlink2.MAVLink_mission_item_reached_message(item.seq))
                    self.mis_phase = "land"
                    ap.vehicle.land()
                elif item.command == px4.MAV_CMD_NAV_LOITER_UNLIM:
                    ap._broadcast(mavlink2.MAVLink_mission_item_reached_message(item.seq))
                    self.mis_phase = "done"  # loiters there until told otherwise
                else:
                    self._mission_next(reached=True)
            return
        if mission.current >= len(items):  # the end: hold at the last point
            self.mis_phase = "done"
            ap.vehicle.hold()
            ap.log(f"t={ap.now_s:.3f}s mission: finished, holding")
            return
        item = items[mission.current]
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
            ap.modes.enter(px4.AUTO_RTL)
            return
        alt = item.alt_rel_m if math.isfinite(item.alt_rel_m) else -p[2]
        if tr.on_ground:  # take off first, as PX4 does for a mission started landed
            if item.command == px4.MAV_CMD_NAV_LAND:
                self._mission_next(reached=True)
                return
            if alt < 0.5:
                alt = ap.params["MIS_TAKEOFF_ALT"]
            self._mis_target_alt = alt
            self.mis_phase = "takeoff"
            ap.vehicle.takeoff(alt)
            return
        end = ap.geodetic_to_ned(item.lat_deg, item.lon_deg, alt, p)
        if item.command == px4.MAV_CMD_NAV_LAND:
            end[2] = p[2]  # over the landing point first, then down
        start, target = (p[0], p[1], p[2]), (end[0], end[1], end[2])
        self.line = LineFlight(start, target, ap.now_s, self._mis_speed)
        self.mis_phase = "fly"

    # ---- return to launch ---------------------------------------------------------
    def rtl_begin(self) -> None:
        """Enter the return: climb (vertically, here) to RTL_RETURN_ALT if lower."""
        ap = self.ap
        p = ap._truth.position_ned_m
        if ap._truth.on_ground:  # (an offboard loss on the ground): stay there
            self.rtl_phase = "land"
            ap.vehicle.land()
            return
        self._rtl_alt_m = max(-float(p[2]), ap.params["RTL_RETURN_ALT"])
        self._rtl_dest_ne = fence.return_destination(
            (float(p[0]), float(p[1])), self.rally, int(ap.params["RTL_TYPE"])
        )
        self.rtl_phase = "climb"
        ap.vehicle.set_setpoint(
            Setpoint(position_ned_m=(float(p[0]), float(p[1]), -self._rtl_alt_m))
        )
        ap.log(f"t={ap.now_s:.3f}s return: climb to {self._rtl_alt_m:.1f} m")

    def rtl_step(self) -> None:
        """One physics step of the return: climb -> back over home at MPC_XY_CRUISE along
        a straight line (a point moving at that speed, with its velocity fed forward)
        -> land (AUTO.LAND's descent) and disarm on touchdown."""
        ap = self.ap
        tr = ap._truth
        p = tr.position_ned_m
        if self.rtl_phase == "climb":
            if abs(-float(p[2]) - self._rtl_alt_m) >= RTL_CLIMB_REACHED_M:
                return
            self.rtl_phase = "return"
            z = -self._rtl_alt_m
            dn, de = self._rtl_dest_ne
            self.line = LineFlight(
                (float(p[0]), float(p[1]), z),
                (dn, de, z),
                ap.now_s,
                ap.params["MPC_XY_CRUISE"],
            )
            where = "home" if (dn, de) == (0.0, 0.0) else f"rally point ({dn:.1f}, {de:.1f}) m"
            ap.log(f"t={ap.now_s:.3f}s return: to {where} at {ap.params['MPC_XY_CRUISE']:g} m/s")
        assert self.line is not None
        sp, at_end = self.line.setpoint(ap.now_s)
        ap.vehicle.set_setpoint(sp)
        home_err = math.hypot(
            float(p[0]) - self._rtl_dest_ne[0], float(p[1]) - self._rtl_dest_ne[1]
        )
        if (
            at_end
            and home_err < RTL_HOME_REACHED_M
            and (float(np.linalg.norm(tr.velocity_ned_m_s)) < RTL_HOME_SPEED_M_S)
        ):
            self.rtl_phase = "land"
            ap.vehicle.land()
            ap.log(f"t={ap.now_s:.3f}s return: over home ({home_err:.2f} m), landing")

    # ---- geofence and rally points ----------------------------------------------------
    def _to_ne(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        n, e, _ = self.ap.geodetic_to_ned(lat_deg, lon_deg, math.nan, [0.0, 0.0, 0.0])
        return (n, e)

    def _geo_update(self) -> None:
        """Rebuild the fence and rally points after either plan changed."""
        ap = self.ap
        revs = (ap.mission.revisions[FENCE], ap.mission.revisions[RALLY])
        if revs == self._geo_revs:
            return
        self._geo_revs = revs
        self._fence = fence.fence_from_items(ap.mission.plans[FENCE], self._to_ne)
        self.rally = fence.rally_points(ap.mission.plans[RALLY], self._to_ne)
        self._fence_breached = False
        ap.log(
            f"t={ap.now_s:.3f}s geofence: {len(self._fence.areas)} areas, "
            f"{len(self.rally)} rally points"
        )

    def fence_tick(self) -> None:
        """After each physics step: the fence check when one is due."""
        now = self.ap.now_s
        if now + 1e-9 >= self._fence_next_s:
            self._fence_next_s = now + fence.GEOFENCE_CHECK_INTERVAL_S
            self._fence_check()

    def _fence_check(self) -> None:
        """PX4's geofence check (every GEOFENCE_CHECK_INTERVAL_S): armed, in the air,
        with a fence and GF_ACTION not none; on entering a breach, GF_ACTION."""
        ap = self.ap
        action = int(ap.params["GF_ACTION"])
        tr = ap._truth
        modes = ap.modes
        if self._fence.empty or action == fence.GF_ACTION_NONE or not modes.armed or tr.on_ground:
            self._fence_breached = False
            return
        p = tr.position_ned_m
        out = not self._fence.inside(float(p[0]), float(p[1]))
        if out and not self._fence_breached:
            self.fence_breach_s = ap.now_s
            mode = GF_MODES.get(action)
            what = "warning" if mode is None else mode.name
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, f"Geofence violated: {what}")
            if mode is not None and mode != modes.mode:
                modes.failsafe = True
                modes.enter(mode)
        self._fence_breached = out
