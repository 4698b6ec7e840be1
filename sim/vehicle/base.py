"""The seam between the simulator and its vehicle models.

Every vehicle model (the JSBSim rotorcraft, the point mass) sits behind
:class:`Vehicle`. The autopilot shim and the flight runner talk only to this
interface, so a scenario can pick its model without anything else changing.

Frames and units (DESIGN.md): F_L is NED with its origin at the scenario's home
point; body is FRD; everything here is SI. Quaternions are [w, x, y, z] and
``q_LB`` rotates body-frame vectors into F_L (so ``R_LB = quat_to_R(q_LB)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mavlink_bridge.rotations import quat_to_euler, quat_to_R


def _vec3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {a.shape}")
    return a


@dataclass(frozen=True)
class VehicleTruth:
    """True vehicle state at one instant.

    time_s: simulated time since boot (the one clock), s.
    position_ned_m, velocity_ned_m_s, accel_ned_m_s2: (3,) in F_L (NED), SI.
        accel is the kinematic acceleration d(velocity)/dt, gravity not included.
    q_LB: (4,) [w, x, y, z], body FRD -> F_L.
    rates_frd_rad_s: (3,) body angular rates p, q, r in FRD, rad/s.
    on_ground: True when resting on its skids/ground contact.
    """

    time_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    q_LB: np.ndarray
    rates_frd_rad_s: np.ndarray
    on_ground: bool = False

    @property
    def R_LB(self) -> np.ndarray:
        """(3, 3) rotation body FRD -> F_L."""
        return quat_to_R(self.q_LB)

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in rad, ZYX convention."""
        return quat_to_euler(self.q_LB)


NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class Setpoint:
    """A PX4-style trajectory setpoint in F_L (NED), SI; NaN marks an unused component.

    Accepted combinations (as PX4's offboard mode), per axis: position; velocity;
    acceleration; position+velocity; velocity+acceleration (feed-forward);
    position+velocity+acceleration; north and east alike, down may differ (e.g.
    velocity north/east with position down). yaw_rad and yaw_rate_rad_s: NaN = unused.
    """

    position_ned_m: tuple[float, float, float] = NAN3
    velocity_ned_m_s: tuple[float, float, float] = NAN3
    accel_ned_m_s2: tuple[float, float, float] = NAN3
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan

    def uses(self) -> tuple[bool, bool, bool]:
        """(position used, velocity used, acceleration used) on any axis."""
        return (
            not all(math.isnan(x) for x in self.position_ned_m),
            not all(math.isnan(x) for x in self.velocity_ned_m_s),
            not all(math.isnan(x) for x in self.accel_ned_m_s2),
        )


class SetpointError(ValueError):
    """A setpoint that must not be flown (NaN mix, inf, out of range, bad combination)."""


class Vehicle(Protocol):
    """A simulated vehicle with its inner flight controller.

    One job: take a setpoint (or hold), advance physics, report truth.
    """

    physics_hz: float

    def set_setpoint(self, sp: Setpoint) -> None:
        """Fly ``sp`` from the next step on. Raises SetpointError and keeps the
        previous setpoint if ``sp`` is invalid."""

    def hold(self) -> None:
        """Position hold at the current position (failsafe / loiter)."""

    def step(self) -> VehicleTruth:
        """Advance one physics step (1/physics_hz s) and return the new truth."""

    def truth(self) -> VehicleTruth:
        """Current truth without advancing."""

    def set_armed(self, armed: bool) -> None:
        """Rotor/motors on (True) or off (False). Disarmed on the ground: no thrust."""

    def takeoff(self, altitude_m: float) -> None:
        """Climb vertically to ``altitude_m`` above home (positive up) and hold there."""

    def land(self) -> None:
        """Descend vertically at the current north/east position until on the ground."""


__all__ = [
    "NAN3",
    "Setpoint",
    "SetpointError",
    "Vehicle",
    "VehicleTruth",
]
