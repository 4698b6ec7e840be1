"""Geofence and rally points as PX4's navigator reads them (geometry only, no flying).

The plans come from the mission protocol (:mod:`sim.autopilot.mission`, mission types FENCE
and RALLY); positions are turned into F_L (NED about home, m) by the caller's
``to_ne(lat_deg, lon_deg)``.

* Fence (PX4's rule, Geofence::checkPolygons): a position is inside the fence when it
  is inside at least one inclusion area (if there is any inclusion area) and inside no
  exclusion area. Areas are polygons (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_*, one run of
  vertices each) and circles (MAV_CMD_NAV_FENCE_CIRCLE_*; radius 0 encloses nothing).
  Horizontal only, as PX4's polygon fences (GF_MAX_VER_DIST is a separate check, not
  modelled). The return point item is kept but not used.
* Breach actions (GF_ACTION): 0 none, 1 warning (the default the issue names, PX4 up
  to v1.12; newer PX4 defaults to 2), 2 Hold, 3 Return, 5 Land; 4 (terminate) is not
  offered. PX4 checks every GEOFENCE_CHECK_INTERVAL_US (200 ms): so does the shim, on
  sim time, and acts once per breach (again only after the vehicle was back inside).
* Rally points (RTL_TYPE): 0 return to the closest of home and the rally points; 1 to
  the closest rally point, home only if there is none. 2 and 3 (mission landing /
  reverse mission) are not offered.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mavlink_bridge import px4
from sim.autopilot.mission import FENCE_CIRCLE_COMMANDS, FENCE_VERTEX_COMMANDS, MissionItem

#: PX4 navigator's GEOFENCE_CHECK_INTERVAL_US, s
GEOFENCE_CHECK_INTERVAL_S = 0.2
GF_ACTION_NONE = 0
GF_ACTION_WARN = 1
GF_ACTION_HOLD = 2
GF_ACTION_RTL = 3
GF_ACTION_LAND = 5
GF_ACTIONS = (GF_ACTION_NONE, GF_ACTION_WARN, GF_ACTION_HOLD, GF_ACTION_RTL, GF_ACTION_LAND)
GF_ACTION_DEFAULT = GF_ACTION_WARN
RTL_TYPE_CLOSEST = 0  # home or a rally point, whichever is closest
RTL_TYPE_RALLY = 1  # a rally point if there is one, else home
RTL_TYPES = (RTL_TYPE_CLOSEST, RTL_TYPE_RALLY)

NE = tuple[float, float]


@dataclass(frozen=True)
class FencePolygon:
    """A polygon area: vertices (north, east) m in F_L, in order; inclusion or exclusion."""

    vertices_ne_m: tuple[NE, ...]
    inclusion: bool

    def contains(self, n: float, e: float) -> bool:
        """(n, e) m inside the polygon (even-odd ray casting)."""
        inside = False
        v = self.vertices_ne_m
        j = len(v) - 1
        for i in range(len(v)):
            (ni, ei), (nj, ej) = v[i], v[j]
            if (ei > e) != (ej > e):
                n_cross = ni + (e - ei) * (nj - ni) / (ej - ei)
                if n < n_cross:
                    inside = not inside
            j = i
        return inside


@dataclass(frozen=True)
class FenceCircle:
    """A circular area: centre (north, east) m in F_L, radius m; inclusion or exclusion."""

    center_ne_m: NE
    radius_m: float
    inclusion: bool

    def contains(self, n: float, e: float) -> bool:
        """(n, e) m strictly inside the circle (radius 0: nothing is)."""
        return math.hypot(n - self.center_ne_m[0], e - self.center_ne_m[1]) < self.radius_m


@dataclass(frozen=True)
class Geofence:
    """The uploaded fence's areas; empty: no fence."""

    areas: tuple[FencePolygon | FenceCircle, ...] = ()

    @property
    def empty(self) -> bool:
        """No area at all (nothing to check)."""
        return not self.areas

    def inside(self, n: float, e: float) -> bool:
        """PX4's rule: inside some inclusion area (if any exists) and no exclusion area."""
        incl = [a for a in self.areas if a.inclusion]
        if incl and not any(a.contains(n, e) for a in incl):
            return False
        return not any(a.contains(n, e) for a in self.areas if not a.inclusion)


def fence_from_items(items: Sequence[MissionItem], to_ne: Callable[[float, float], NE]) -> Geofence:
    """The fence plan's items (validated by the mission protocol) -> :class:`Geofence`."""
    areas: list[FencePolygon | FenceCircle] = []
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in FENCE_VERTEX_COMMANDS:
            n = int(it.params[0])
            run = items[i : i + n]
            incl = it.command == px4.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
            areas.append(FencePolygon(tuple(to_ne(x.lat_deg, x.lon_deg) for x in run), incl))
            i += n
            continue
        if it.command in FENCE_CIRCLE_COMMANDS:
            incl = it.command == px4.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
            areas.append(FenceCircle(to_ne(it.lat_deg, it.lon_deg), it.params[0], incl))
        i += 1
    return Geofence(tuple(areas))


def rally_points(items: Sequence[MissionItem], to_ne: Callable[[float, float], NE]) -> list[NE]:
    """The rally plan's points, (north, east) m in F_L."""
    return [to_ne(it.lat_deg, it.lon_deg) for it in items]


def return_destination(p_ne_m: NE, rally_ne_m: Sequence[NE], rtl_type: int) -> NE:
    """Where a return goes from (north, east) ``p_ne_m``: home (0, 0) or a rally point,
    by RTL_TYPE (see the module doc)."""
    candidates = list(rally_ne_m)
    if rtl_type == RTL_TYPE_CLOSEST or not candidates:
        candidates.append((0.0, 0.0))
    return min(candidates, key=lambda q: math.hypot(q[0] - p_ne_m[0], q[1] - p_ne_m[1]))


__all__ = [
    "GEOFENCE_CHECK_INTERVAL_S",
    "GF_ACTIONS",
    "RTL_TYPES",
    "FenceCircle",
    "FencePolygon",
    "Geofence",
    "fence_from_items",
    "rally_points",
    "return_destination",
]
