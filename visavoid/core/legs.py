"""Leg frames: the paper's F_L for one avoiding leg of a mission, defined here.

An avoiding leg is flown from its start point (where the vehicle is when the leg begins)
to its waypoint. Its frame F_L (DESIGN.md "Frames"):

* origin at the leg's start point (NED, m);
* x from the start to the waypoint (3-D: a leg may climb or descend);
* y horizontal and to the right of x (y = unit(down × x));
* z = x × y (down when the leg is level).

The avoidance core (tracker, criteria, guidance) works in this frame: the paper's a_x = 0
is along the leg, its t_f is the crossing of the plane x = length (through the waypoint,
perpendicular to the leg), and eq. (3)'s cross-track conditions are y = z = 0 there. The
companion converts own-ship states into the leg frame (:meth:`LegFrame.own_to_leg`) and
the guidance's velocity and acceleration back to NED (:meth:`LegFrame.to_ned`) once, at
the edge where setpoints are built. ``R_NL`` maps leg-frame vectors into NED.

The vehicle faces along the leg: :attr:`LegFrame.heading_rad` is the yaw it flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visavoid.core.types import InputError, OwnShipState, as_vec3

#: a leg shorter than this (m) has no direction
MIN_LEG_LENGTH_M = 1.0
#: a leg whose horizontal part is below this fraction of its length is (nearly) vertical:
#: it has no heading to face, and a forward camera cannot look along it
MIN_HORIZONTAL_FRACTION = 0.1
_DOWN = np.array([0.0, 0.0, 1.0])


def wrap_pi(angle_rad: float) -> float:
    """An angle (rad) wrapped into [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class LegFrame:
    """One avoiding leg's frame F_L (module doc).

    origin_ned_m: (3,) the leg's start point, NED (m). waypoint_ned_m: (3,) its end, NED
    (m). R_NL: (3,3) rotation, F_L vectors -> NED (columns: the leg's x, y, z in NED).
    length_m: start -> waypoint (m). heading_rad: yaw of the leg's x, clockwise from
    north (rad). climb_rad: its elevation above the horizontal (rad, > 0 climbing).
    """

    origin_ned_m: np.ndarray
    waypoint_ned_m: np.ndarray
    R_NL: np.ndarray
    length_m: float
    heading_rad: float
    climb_rad: float

    @classmethod
    def between(cls, start_ned_m: object, waypoint_ned_m: object) -> LegFrame:
        """The frame of the leg start -> waypoint (both (3,) NED, m). Raises
        :class:`InputError` for a leg shorter than MIN_LEG_LENGTH_M or (nearly) vertical."""
        p0 = as_vec3(start_ned_m, "start_ned_m")
        p1 = as_vec3(waypoint_ned_m, "waypoint_ned_m")
        d = p1 - p0
        length = float(np.linalg.norm(d))
        if length < MIN_LEG_LENGTH_M:
            raise InputError(
                f"leg {p0.round(2).tolist()} -> {p1.round(2).tolist()} m: length {length:.3f} m "
                f"has no direction (at least {MIN_LEG_LENGTH_M} m)"
            )
        x = d / length
        horiz = math.hypot(float(x[0]), float(x[1]))
        if horiz < MIN_HORIZONTAL_FRACTION:
            raise InputError(
                f"leg {p0.round(2).tolist()} -> {p1.round(2).tolist()} m is "
                f"{math.degrees(math.acos(min(1.0, horiz))):.1f} deg from horizontal: no "
                "heading to face, and a forward camera cannot look along it"
            )
        y = np.cross(_DOWN, x)
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        R_NL = np.column_stack([x, y, z])
        for arr in (p0, p1, R_NL):
            arr.flags.writeable = False
        return cls(
            origin_ned_m=p0,
            waypoint_ned_m=p1,
            R_NL=R_NL,
            length_m=length,
            heading_rad=math.atan2(float(x[1]), float(x[0])),
            climb_rad=math.asin(max(-1.0, min(1.0, -float(x[2])))),
        )

    @property
    def waypoint_leg_m(self) -> np.ndarray:
        """(3,) the waypoint in F_L: (length, 0, 0) m."""
        return np.array([self.length_m, 0.0, 0.0])

    def to_leg(self, v_ned: np.ndarray) -> np.ndarray:
        """(3,) or (N, 3) NED vector(s) -> F_L (a rotation only; see :meth:`point_to_leg`)."""
        return np.asarray(v_ned, dtype=float) @ self.R_NL

    def to_ned(self, v_leg: np.ndarray) -> np.ndarray:
        """(3,) or (N, 3) F_L vector(s) -> NED (a rotation only; see :meth:`point_to_ned`)."""
        return np.asarray(v_leg, dtype=float) @ self.R_NL.T

    def point_to_leg(self, p_ned_m: np.ndarray) -> np.ndarray:
        """(3,) or (N, 3) NED position(s) (m) -> F_L position(s) from the leg's start."""
        return self.to_leg(np.asarray(p_ned_m, dtype=float) - self.origin_ned_m)

    def point_to_ned(self, p_leg_m: np.ndarray) -> np.ndarray:
        """(3,) or (N, 3) F_L position(s) (m) -> NED position(s)."""
        return self.to_ned(p_leg_m) + self.origin_ned_m

    def own_to_leg(self, own: OwnShipState) -> OwnShipState:
        """An own-ship state in NED (R_LB: body -> NED) -> the same state in F_L."""
        R_LN = self.R_NL.T
        return OwnShipState.derived(
            own.time_s,
            R_LN @ (own.position_ned_m - self.origin_ned_m),
            R_LN @ own.velocity_ned_m_s,
            R_LN @ own.accel_ned_m_s2,
            R_LN @ own.R_LB,
        )

    def along_track_m(self, p_ned_m: np.ndarray) -> float:
        """Distance (m) along the leg of a NED position from the start; >= length_m once
        the plane through the waypoint perpendicular to the leg is crossed."""
        return float(self.point_to_leg(p_ned_m)[0])

    def heading_error_rad(self, yaw_rad: float) -> float:
        """The leg's heading minus a yaw (rad), wrapped into [-π, π)."""
        return wrap_pi(self.heading_rad - yaw_rad)


__all__ = ["MIN_LEG_LENGTH_M", "LegFrame", "wrap_pi"]
