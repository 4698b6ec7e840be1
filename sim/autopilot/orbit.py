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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_bridge import px4
from sim.vehicle.base import Setpoint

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
