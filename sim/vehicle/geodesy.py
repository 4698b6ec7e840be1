"""One map between F_L (local NED about home) and geodetic coordinates.

:class:`LocalLevelMap` is the fixed local-level map the JSBSim adapter
(:mod:`sim.vehicle.fdm`) has always used, and the autopilot shim uses the same one
(GLOBAL_POSITION_INT, DO_REPOSITION / DO_ORBIT targets, mission, fence and rally
items, the ULog's global position), so that a position the vehicle reports in
latitude/longitude is the one JSBSim flies:

    north = (lat - lat0) * (M0 + h0),   east = (lon - lon0) * (N0 + h0) * cos(lat0),
    down = -(h - h0),

with M0, N0 the WGS-84 meridian and prime-vertical radii at the home latitude lat0,
h0 the home altitude (taken as height above the ellipsoid, as JSBSim's ``h-sl-ft``
is used), angles in radians. It is exact at home and linear in latitude and
longitude: over a few km its error against a true local tangent plane is the
curvature of the meridian and parallel (centimetres at 2 km), but it is the map
JSBSim's position is read through, so both sides of the simulator agree exactly.
"""

from __future__ import annotations

import math

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


class LocalLevelMap:
    """The local-level map about (lat0_deg, lon0_deg, h0_m); see the module doc.

    ``north_radius_m`` (M0 + h0) and ``east_radius_m`` ((N0 + h0) cos lat0) are metres
    per radian of latitude and longitude.
    """

    __slots__ = ("east_radius_m", "h0_m", "lat0_rad", "lon0_rad", "north_radius_m")

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float):
        lat0 = math.radians(lat0_deg)
        s2 = math.sin(lat0) ** 2
        w = math.sqrt(1.0 - WGS84_E2 * s2)
        self.lat0_rad = lat0
        self.lon0_rad = math.radians(lon0_deg)
        self.h0_m = float(h0_m)
        self.north_radius_m = WGS84_A_M * (1.0 - WGS84_E2) / w**3 + self.h0_m
        self.east_radius_m = (WGS84_A_M / w + self.h0_m) * math.cos(lat0)

    @classmethod
    def about(cls, home) -> LocalLevelMap:
        """The map about a :class:`sim.scenarios.scenario.HomePoint`."""
        return cls(home.lat_deg, home.lon_deg, home.alt_m)

    # -- radians (JSBSim's own units; the FDM adapter uses these) ----------------------
    def ned_from_rad(self, lat_rad: float, lon_rad: float, h_m: float):
        """(lat, lon) rad and height (m) -> (north, east, down) m."""
        return (
            (lat_rad - self.lat0_rad) * self.north_radius_m,
            (lon_rad - self.lon0_rad) * self.east_radius_m,
            self.h0_m - h_m,
        )

    def rad_from_ned(self, north_m: float, east_m: float, down_m: float):
        """(north, east, down) m -> (lat rad, lon rad, height m)."""
        return (
            self.lat0_rad + north_m / self.north_radius_m,
            self.lon0_rad + east_m / self.east_radius_m,
            self.h0_m - down_m,
        )

    # -- degrees (MAVLink's) -------------------------------------------------------------
    def ned_to_geodetic(
        self, north_m: float, east_m: float, down_m: float
    ) -> tuple[float, float, float]:
        """(north, east, down) m -> (lat deg, lon deg, height m)."""
        lat, lon, h = self.rad_from_ned(north_m, east_m, down_m)
        return math.degrees(lat), math.degrees(lon), h

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_m: float
    ) -> tuple[float, float, float]:
        """(lat deg, lon deg, height m) -> (north, east, down) m (the inverse)."""
        return self.ned_from_rad(math.radians(lat_deg), math.radians(lon_deg), alt_m)
