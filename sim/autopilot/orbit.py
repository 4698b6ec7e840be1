"""MAV_CMD_DO_ORBIT as PX4's multicopter Orbit mode (FlightTaskOrbit) flies it.

The command (COMMAND_LONG / COMMAND_INT): param1 radius, m (> 0 clockwise seen from
above, < 0 counter-clockwise; NaN: keep / the default); param2 tangential velocity,
m/s (its sign also flips the direction; NaN: keep / 1 m/s); param3 yaw behaviour
(ORBIT_YAW_BEHAVIOUR; NaN or 5: keep); param4 orbits (0 or NaN: forever, then Hold);
x/y the centre (NaN: the vehicle's position, or the current centre when orbiting); z
the altitude above mean sea level whatever the COMMAND_INT frame, as PX4 reads it
(NaN: the current one). Limits as PX4's: radius 1..MC_ORBIT_RAD_MAX
(1000 m); speed at most 10 m/s and at most sqrt(MPC_ACC_HOR * r) so the centripetal
acceleration stays within MPC_ACC_HOR (3 m/s²).

Reported as PX4 reports NAVIGATION_STATE_ORBIT: HEARTBEAT main mode POSCTL, sub-mode
ORBIT (:data:`mavlink_bridge.px4.POSCTL_ORBIT`).

This module is the circle itself: the point moving round it, flown as position +
velocity + (centripetal) acceleration setpoints with the yaw the behaviour asks for.
The shim flies the straight approach to the circle first (as PX4's orbit approaches
along a line when it starts off the circle).

:class:`OrbitServer` is the shim's orbit service: it owns MAV_CMD_DO_ORBIT (34,
COMMAND_LONG / COMMAND_INT, decoded and checked here; armed and in the air only) and
flies POSCTL.ORBIT: the approach, then the point round the circle, Hold after param4
turns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from mavlink_bridge import px4
from sim.autopilot.attitude import heading_rad
from sim.autopilot.navigator import INT32_MAX, MAX_REPOSITION_M, MAX_XY_SPEED_M_S, LineFlight
from sim.vehicle.base import Setpoint

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim

ORBIT_RADIUS_MIN_M = 1.0
ORBIT_RADIUS_MAX_M = 1000.0  # MC_ORBIT_RAD_MAX
ORBIT_SPEED_MAX_M_S = 10.0
ORBIT_SPEED_DEFAULT_M_S = 1.0
ORBIT_ACC_MAX_M_S2 = 3.0  # MPC_ACC_HOR
ORBIT_RADIUS_DEFAULT_M = 10.0
#: closer than this to the circle (m, horizontally and in height) the orbit starts
#: without an approach line
ORBIT_ON_CIRCLE_M = 2.0
YAW_BEHAVIOURS = (
    px4.ORBIT_YAW_HOLD_FRONT_TO_CENTER,
    px4.ORBIT_YAW_HOLD_INITIAL_HEADING,
    px4.ORBIT_YAW_UNCONTROLLED,
    px4.ORBIT_YAW_HOLD_FRONT_TANGENT,
    px4.ORBIT_YAW_RC_CONTROLLED,
)


@dataclass(frozen=True)
class OrbitCircle:
    """The orbit flown. center_ne_m: (north, east) m in F_L; radius_m > 0; speed_m_s >=
    0 tangential; clockwise seen from above (north -> east); down_m: the height (NED
    down, m); yaw_behaviour (ORBIT_YAW_BEHAVIOUR); initial_yaw_rad: heading at entry;
    orbits: turns before Hold (0: forever)."""

    center_ne_m: tuple[float, float]
    radius_m: float
    speed_m_s: float
    clockwise: bool
    down_m: float
    yaw_behaviour: int
    initial_yaw_rad: float
    orbits: float = 0.0

    @property
    def angular_rate_rad_s(self) -> float:
        """dθ/dt, rad/s (θ the bearing of the point from the centre, north = 0, east
        = π/2: clockwise is positive)."""
        w = self.speed_m_s / self.radius_m
        return w if self.clockwise else -w

    def bearing(self, n: float, e: float) -> float:
        """Bearing (rad) of (n, e) m from the centre."""
        return math.atan2(e - self.center_ne_m[1], n - self.center_ne_m[0])

    def point(self, theta: float) -> tuple[float, float, float]:
        """The circle's point at bearing theta (F_L NED, m)."""
        c = self.center_ne_m
        return (
            c[0] + self.radius_m * math.cos(theta),
            c[1] + self.radius_m * math.sin(theta),
            self.down_m,
        )

    def setpoint(self, theta: float) -> Setpoint:
        """Position, velocity, centripetal acceleration and yaw at bearing theta."""
        w = self.angular_rate_rad_s
        r = self.radius_m
        c, s = math.cos(theta), math.sin(theta)
        vel = (-s * r * w, c * r * w, 0.0)
        acc = (-c * r * w * w, -s * r * w * w, 0.0)
        yaw, yaw_rate = math.nan, math.nan
        if self.yaw_behaviour == px4.ORBIT_YAW_HOLD_FRONT_TO_CENTER:
            yaw, yaw_rate = math.remainder(theta + math.pi, 2 * math.pi), w
        elif self.yaw_behaviour == px4.ORBIT_YAW_HOLD_FRONT_TANGENT:
            yaw = math.atan2(vel[1], vel[0])
            yaw_rate = w
        elif self.yaw_behaviour in (
            px4.ORBIT_YAW_HOLD_INITIAL_HEADING,
            px4.ORBIT_YAW_RC_CONTROLLED,
        ):
            yaw = self.initial_yaw_rad
        # UNCONTROLLED: no yaw (the vehicle holds whatever heading it has)
        return Setpoint(
            position_ned_m=self.point(theta),
            velocity_ned_m_s=vel,
            accel_ned_m_s2=acc,
            yaw_rad=yaw,
            yaw_rate_rad_s=yaw_rate,
        )


def limited_speed(speed_m_s: float, radius_m: float) -> float:
    """|speed| within PX4's limits for that radius, m/s."""
    return min(abs(speed_m_s), ORBIT_SPEED_MAX_M_S, math.sqrt(ORBIT_ACC_MAX_M_S2 * radius_m))


__all__ = [
    "ORBIT_ON_CIRCLE_M",
    "ORBIT_RADIUS_MAX_M",
    "ORBIT_RADIUS_MIN_M",
    "YAW_BEHAVIOURS",
    "OrbitCircle",
    "limited_speed",
]


class OrbitServer:
    """MAV_CMD_DO_ORBIT and the POSCTL.ORBIT flight of one shim."""

    def __init__(self, ap: AutopilotShim):
        self.ap = ap
        # the circle, its phase ("approach" along self.line, "circle"), the bearing the
        # point is at and the angle turned so far, rad
        self.circle: OrbitCircle | None = None
        self.phase = ""
        self.theta = 0.0
        self._turned = 0.0
        self.line: LineFlight | None = None

    def command(self, msg) -> int:
        """MAV_CMD_DO_ORBIT (see the module doc for the parameters) -> MAV_RESULT."""
        ap = self.ap
        if not ap.modes.armed or ap._truth.on_ground:
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, "Orbit denied: landed")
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
        old = self.circle if ap.modes.mode == px4.POSCTL_ORBIT else None
        p = [float(x) for x in ap._truth.position_ned_m]
        if math.isnan(radius):
            radius = old.radius_m if old else ORBIT_RADIUS_DEFAULT_M
        if not (math.isfinite(radius) and ORBIT_RADIUS_MIN_M <= abs(radius) <= ORBIT_RADIUS_MAX_M):
            ap.statustext(px4.MAV_SEVERITY_CRITICAL, f"Orbit radius {radius:g} m out of range")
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
            c = ap.geodetic_to_ned(lat, lon, math.nan, p)
            centre = (c[0], c[1])
        down = p[2] if math.isnan(alt) else -(alt - ap.cfg.home.alt_m)
        ok = all(math.isfinite(x) for x in (*centre, down))
        if not ok or math.dist(centre, p[:2]) > MAX_REPOSITION_M or -down < 0.0:
            return px4.MAV_RESULT_DENIED
        self.circle = OrbitCircle(
            center_ne_m=centre,
            radius_m=abs(radius),
            speed_m_s=limited_speed(speed, abs(radius)),
            clockwise=(radius > 0) == (speed >= 0),
            down_m=down,
            yaw_behaviour=int(yaw_b),
            initial_yaw_rad=heading_rad(ap._truth.q_LB),
            orbits=orbits if math.isfinite(orbits) and orbits > 0 else 0.0,
        )
        ap.modes.failsafe = False
        if ap.modes.mode == px4.POSCTL_ORBIT:
            self.begin()  # a new circle: from where the vehicle is
        else:
            ap.modes.enter(px4.POSCTL_ORBIT)
        o = self.circle
        ap.log(
            f"t={ap.now_s:.3f}s orbit: centre {[round(x, 1) for x in centre]} m, r "
            f"{o.radius_m:g} m, {o.speed_m_s:g} m/s {'cw' if o.clockwise else 'ccw'}, "
            f"yaw behaviour {o.yaw_behaviour}"
        )
        return px4.MAV_RESULT_ACCEPTED

    def begin(self) -> None:
        """Start the orbit: on the circle already, or a straight approach to its nearest
        point first."""
        ap = self.ap
        o = self.circle
        if o is None:  # (cannot happen: the mode is entered only by the command)
            ap.modes.enter(px4.AUTO_LOITER)
            return
        p = [float(x) for x in ap._truth.position_ned_m]
        self.theta = o.bearing(p[0], p[1])
        self._turned = 0.0
        target = o.point(self.theta)
        if math.dist(p, target) <= ORBIT_ON_CIRCLE_M:
            self.phase = "circle"
            self.line = None
        else:
            self.phase = "approach"
            speed = min(ap.params["MPC_XY_CRUISE"], MAX_XY_SPEED_M_S)
            self.line = LineFlight((p[0], p[1], p[2]), target, ap.now_s, speed)

    def step(self) -> None:
        """One physics step of the orbit: the approach line, then the point round the
        circle at the commanded speed (Hold after the commanded turns)."""
        ap = self.ap
        o = self.circle
        if o is None:
            return
        if self.phase == "approach":
            assert self.line is not None
            sp, at_end = self.line.setpoint(ap.now_s)
            ap.vehicle.set_setpoint(sp)
            if at_end:
                self.phase = "circle"
                self.line = None
                ap.log(f"t={ap.now_s:.3f}s orbit: on the circle")
            return
        dtheta = o.angular_rate_rad_s * ap.vehicle_dt()
        self.theta = math.remainder(self.theta + dtheta, 2 * math.pi)
        self._turned += abs(dtheta)
        sp = o.setpoint(self.theta)
        ap.vehicle.set_setpoint(sp)
        ap.offboard.flown_sp = sp
        if o.orbits > 0 and self._turned >= o.orbits * 2 * math.pi:
            ap.log(f"t={ap.now_s:.3f}s orbit: {o.orbits:g} turns done, holding")
            ap.modes.enter(px4.AUTO_LOITER)
