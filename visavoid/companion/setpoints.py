"""The setpoint builder: a guidance command in NED -> one SET_POSITION_TARGET_LOCAL_NED.

The mission runner works in leg frames and NED profiles; what it asks the autopilot for
is a :class:`GuidanceCommand` in NED, converted here, once, into the MAVLink setpoint
(:class:`mavlink_bridge.messages.PositionTarget`), stamped on the vehicle clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavlink_bridge.messages import PositionTarget

MS_PER_S = 1000.0
#: PX4's autopilot system and component ids: the setpoint's target
TARGET_SYSTEM, TARGET_COMPONENT = 1, 1


@dataclass(frozen=True)
class GuidanceCommand:
    """What to fly now, NED. position_ned_m, velocity_ned_m_s, accel_ned_m_s2: (3,) or
    None (the part unused); yaw_rad: heading to face (rad, clockwise from north) or None
    (the autopilot holds its heading)."""

    position_ned_m: np.ndarray | None = None
    velocity_ned_m_s: np.ndarray | None = None
    accel_ned_m_s2: np.ndarray | None = None
    yaw_rad: float | None = None


def _part(v: np.ndarray | None) -> tuple[float, float, float] | None:
    return None if v is None else tuple(float(x) for x in v)  # type: ignore[return-value]


def position_target(cmd: GuidanceCommand, t_s: float) -> PositionTarget:
    """The setpoint for ``cmd``, stamped time_boot_ms = ceil(t_s in ms): the capture time
    of the frame it answers (vehicle clock, s), so a lockstep sim finds the setpoint at or
    after that frame."""
    return PositionTarget(
        time_boot_ms=math.ceil(t_s * MS_PER_S - 1e-6),
        position_m=_part(cmd.position_ned_m),
        velocity_m_s=_part(cmd.velocity_ned_m_s),
        accel_m_s2=_part(cmd.accel_ned_m_s2),
        yaw_rad=None if cmd.yaw_rad is None else float(cmd.yaw_rad),
        target_system=TARGET_SYSTEM,
        target_component=TARGET_COMPONENT,
    )


__all__ = ["GuidanceCommand", "position_target"]
