"""Trajectory profiles in NED the companion flies outside avoidance: a smooth stop along
a line, and a straight transit flight from rest to rest (take-off, climb, reposition).

Each ``at(t)`` gives the reference (position m, velocity m/s, acceleration m/s²) in NED
at vehicle time t (s); the companion turns it into a velocity + feed-forward setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def fade_out(v0_m_s: np.ndarray, tau_s: float, fade_s: float):
    """A velocity v0 (NED, m/s) faded to zero over fade_s as v0·(1 + cos(πτ/T))/2, so
    with no step in acceleration -> (velocity, acceleration) at τ, zeros after."""
    if tau_s >= fade_s:
        return np.zeros(3), np.zeros(3)
    w = math.pi / fade_s
    return v0_m_s * (0.5 * (1.0 + math.cos(w * tau_s))), -v0_m_s * (0.5 * w * math.sin(w * tau_s))


@dataclass(frozen=True)
class LineProfile:
    """A reference along the straight line start -> end (NED, m) from vehicle time t0_s."""

    start_ned_m: np.ndarray
    end_ned_m: np.ndarray
    t0_s: float

    @property
    def length_m(self) -> float:
        """Distance start -> end (m)."""
        return float(np.linalg.norm(self.end_ned_m - self.start_ned_m))


@dataclass(frozen=True)
class StopProfile(LineProfile):
    """A smooth stop along a straight line from start to the final point.

    Speed along the line falls as u(τ) = u0·(1 + cos(πτ/T))/2 over T = 2·length/u0, so
    the deceleration starts and ends at zero (no step in the acceleration feed-forward
    for the rotor to ring on) and peaks at π·u0²/(4·length) halfway. Velocity across the
    line at the start (the guidance arrives at its waypoint at an angle) fades out the
    same way over ``perp_fade_s``; the companion's position feedback brings the vehicle
    back onto the line.
    start_ned_m, end_ned_m: (3,) NED; t0_s: vehicle time it begins; speed0_m_s: initial
    speed along the line (m/s); below 0.1 m/s the profile is a position hold at the end.
    """

    speed0_m_s: float
    #: initial velocity across the line (NED, m/s), faded out over perp_fade_s the same way
    v_perp0_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    perp_fade_s: float = 2.0

    @property
    def duration_s(self) -> float:
        """Time from start to standstill (s); 0 for a hold."""
        if self.speed0_m_s < 0.1 or self.length_m < 1e-3:
            return 0.0
        return 2.0 * self.length_m / self.speed0_m_s

    @property
    def peak_decel_m_s2(self) -> float:
        """Largest deceleration along the way (m/s²)."""
        T = self.duration_s
        return math.pi * self.speed0_m_s / (2.0 * T) if T > 0 else 0.0

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (position m, velocity m/s, acceleration m/s²) in NED at vehicle time t."""
        T = self.duration_s
        if T <= 0.0:
            return self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        tau = min(max(t_s - self.t0_s, 0.0), T)
        if tau >= T:
            return self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        u0, w = self.speed0_m_s, math.pi / T
        dirn = (self.end_ned_m - self.start_ned_m) / self.length_m
        s = 0.5 * u0 * (tau + math.sin(w * tau) / w)
        v = dirn * (0.5 * u0 * (1.0 + math.cos(w * tau)))
        a = dirn * (-0.5 * u0 * w * math.sin(w * tau))
        dv, da = fade_out(self.v_perp0_m_s, tau, self.perp_fade_s)  # the crossing velocity
        return self.start_ned_m + dirn * s, v + dv, a + da


@dataclass(frozen=True)
class TransitProfile(LineProfile):
    """A straight flight from rest to rest: start -> end in NED, for transit legs
    (take-off and climb, repositioning).

    Speed along the line u(τ) = u_pk·(1 - cos(2πτ/T))/2 over T = 2·length/u_pk: the
    acceleration starts and ends at zero and peaks at π·u_pk/T. u_pk is the mission's
    transit speed, lowered so that the height rate stays within its climb / descent
    rate. A velocity the vehicle still has at the start (v0_m_s) fades out over
    ``fade_s`` as in :class:`StopProfile`. start_ned_m, end_ned_m: (3,) m; t0_s: vehicle
    time it begins (s).
    """

    speed_m_s: float
    climb_rate_m_s: float
    descent_rate_m_s: float
    v0_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fade_s: float = 2.0

    @property
    def peak_speed_m_s(self) -> float:
        """Speed at the middle of the line (m/s), within every limit."""
        L = self.length_m
        if L < 1e-3:
            return 0.0
        up = -(self.end_ned_m[2] - self.start_ned_m[2]) / L  # climb per metre of line
        rate = self.climb_rate_m_s if up > 0 else self.descent_rate_m_s
        return min(self.speed_m_s, rate / abs(up)) if abs(up) > 1e-9 else self.speed_m_s

    @property
    def duration_s(self) -> float:
        """Time from start to standstill at the end (s); 0 for a zero-length line."""
        u = self.peak_speed_m_s
        return 2.0 * self.length_m / u if u > 0 else 0.0

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (position m, velocity m/s, acceleration m/s²) in NED at vehicle time t."""
        T = self.duration_s
        tau = max(t_s - self.t0_s, 0.0)
        if T <= 0.0 or tau >= T:
            pos, v, a = self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        else:
            u, w = self.peak_speed_m_s, 2.0 * math.pi / T
            dirn = (self.end_ned_m - self.start_ned_m) / self.length_m
            pos = self.start_ned_m + dirn * (0.5 * u * (tau - math.sin(w * tau) / w))
            v = dirn * (0.5 * u * (1.0 - math.cos(w * tau)))
            a = dirn * (0.5 * u * w * math.sin(w * tau))
        dv, da = fade_out(self.v0_m_s, tau, self.fade_s)
        return pos, v + dv, a + da


def stop_distance_m(speed_m_s: float, peak_decel_m_s2: float) -> float:
    """Length (m) of a :class:`StopProfile` from ``speed_m_s`` whose deceleration peaks at
    ``peak_decel_m_s2``: π·u0²/(4·a)."""
    return math.pi * speed_m_s**2 / (4.0 * peak_decel_m_s2)


__all__ = ["LineProfile", "StopProfile", "TransitProfile", "fade_out", "stop_distance_m"]
