"""The vehicle side of MAVLink's mission protocol, as PX4 speaks it (no flying here).

Three plans are held, one per mission_type, each uploaded, downloaded and cleared on
its own as PX4 does: the mission (MAV_MISSION_TYPE_MISSION 0), the geofence (FENCE 1:
polygon vertices and circles, inclusion and exclusion, and a return point; read by
:mod:`sim.autopilot.fence`) and the rally points (RALLY 2: MAV_CMD_NAV_RALLY_POINT).

* Upload: MISSION_COUNT -> the vehicle asks for each item in turn with
  MISSION_REQUEST_INT; MISSION_ITEM_INT (or the float MISSION_ITEM) answers; after
  the last one MISSION_ACK ACCEPTED, and the new plan replaces the old one. An item
  out of turn is asked for again; a bad item ends the upload with the MISSION_ACK
  result that names why (unsupported frame or command) and keeps the old plan.
  A MISSION_COUNT of 0 clears the plan.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT / _REQUEST
  -> that item; the client's closing MISSION_ACK needs no answer.
* MISSION_CLEAR_ALL clears (ACK ACCEPTED); MISSION_SET_CURRENT picks the item the
  mission goes on from (answered with MISSION_CURRENT).

Fence items: MAV_CMD_NAV_FENCE_* (5000-5004) in a global frame; a polygon's vertices
each carry the vertex count in param1 and must come as one run of that many (at least
3), else the upload ends MAV_MISSION_INVALID_PARAM1; a circle's radius (param1, m) must
be >= 0 (a radius-0 circle encloses nothing, as the MAVSDK geofence example's
placeholder circle at 0°, 0°). Rally items: MAV_CMD_NAV_RALLY_POINT in a global frame.
Anything else in those plans is MAV_MISSION_UNSUPPORTED.

Items kept for flying (:data:`NAV_COMMANDS`, positions in a global frame): waypoint,
loiter (unlimited), return to launch, land, takeoff. DO_CHANGE_SPEED is kept too;
any other DO_/condition command (id >= 80) is stored and passed over in flight; any
other NAV command is refused, as PX4 refuses what it cannot fly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
#: NAV commands the shim flies
NAV_COMMANDS = (
    MAV_CMD_NAV_WAYPOINT,
    px4.MAV_CMD_NAV_LOITER_UNLIM,
    px4.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    px4.MAV_CMD_NAV_LAND,
    px4.MAV_CMD_NAV_TAKEOFF,
)
FIRST_DO_COMMAND = 80  # MAVLink: NAV commands are below, DO_/condition commands above
#: global frames an item's position may be in: absolute (AMSL) and home-relative height
GLOBAL_FRAMES = {0: False, 5: False, 3: True, 6: True}  # frame -> height relative to home
MAX_ITEMS = 500
MISSION, FENCE, RALLY = px4.MAV_MISSION_TYPE_MISSION, px4.MAV_MISSION_TYPE_FENCE, (
    px4.MAV_MISSION_TYPE_RALLY
)  # fmt: skip
PLAN_TYPES = (MISSION, FENCE, RALLY)
FENCE_VERTEX_COMMANDS = (
    px4.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    px4.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
)
FENCE_CIRCLE_COMMANDS = (
    px4.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    px4.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
)
FENCE_COMMANDS = (
    px4.MAV_CMD_NAV_FENCE_RETURN_POINT,
    *FENCE_VERTEX_COMMANDS,
    *FENCE_CIRCLE_COMMANDS,
)
MIN_POLYGON_VERTICES = 3


@dataclass(frozen=True)
class MissionItem:
    """One stored item. lat_deg, lon_deg: position (NaN: none / keep); alt_rel_m: height
    above home (NaN: keep); params: param1..param4 as sent; frame, command: MAVLink."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    lat_deg: float
    lon_deg: float
    alt_rel_m: float
    autocontinue: bool
    mission_type: int = MISSION

    def to_msg(self, target: tuple[int, int], home_alt_m: float):
        """The item as a MISSION_ITEM_INT for ``target`` (system, component)."""
        rel = GLOBAL_FRAMES.get(self.frame, True)
        z = self.alt_rel_m + (0.0 if rel else home_alt_m)
        return mavlink2.MAVLink_mission_item_int_message(
            target[0], target[1], self.seq, self.frame, self.command, 0,
            int(self.autocontinue), *self.params,
            0 if math.isnan(self.lat_deg) else round(self.lat_deg * 1e7),
            0 if math.isnan(self.lon_deg) else round(self.lon_deg * 1e7),
            0.0 if math.isnan(z) else z, self.mission_type,
        )  # fmt: skip


def _geo_item_from_msg(msg, home_alt_m: float, kind: int) -> MissionItem | int:
    """A fence or rally MISSION_ITEM(_INT) -> the item, or the MAV_MISSION_RESULT that
    refuses it (any global position, 0°/0° included, is kept as sent)."""
    cmd, frame = int(msg.command), int(msg.frame)
    allowed = FENCE_COMMANDS if kind == FENCE else (px4.MAV_CMD_NAV_RALLY_POINT,)
    if cmd not in allowed:
        return mavlink2.MAV_MISSION_UNSUPPORTED
    if frame not in GLOBAL_FRAMES:
        return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
    scale = 1e-7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
    lat, lon = float(msg.x) * scale, float(msg.y) * scale
    alt = float(msg.z) - (0.0 if GLOBAL_FRAMES[frame] else home_alt_m)
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        return mavlink2.MAV_MISSION_INVALID
    p = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if cmd in FENCE_CIRCLE_COMMANDS and not (math.isfinite(p[0]) and p[0] >= 0.0):
        return mavlink2.MAV_MISSION_INVALID_PARAM1
    if cmd in FENCE_VERTEX_COMMANDS and not (
        math.isfinite(p[0]) and p[0] >= MIN_POLYGON_VERTICES and p[0] == int(p[0])
    ):
        return mavlink2.MAV_MISSION_INVALID_PARAM1
    alt = alt if math.isfinite(alt) else math.nan
    return MissionItem(int(msg.seq), frame, cmd, p, lat, lon, alt, bool(msg.autocontinue), kind)


def _check_polygons(items: list[MissionItem]) -> int:
    """MAV_MISSION_ACCEPTED if every polygon's vertices come as one run of its vertex
    count (param1) with one kind, else MAV_MISSION_INVALID_PARAM1."""
    i = 0
    while i < len(items):
        it = items[i]
        if it.command not in FENCE_VERTEX_COMMANDS:
            i += 1
            continue
        n = int(it.params[0])
        run = items[i : i + n]
        if len(run) < n or any(x.command != it.command or int(x.params[0]) != n for x in run):
            return mavlink2.MAV_MISSION_INVALID_PARAM1
        i += n
    return mavlink2.MAV_MISSION_ACCEPTED


def _item_from_msg(msg, home_alt_m: float, kind: int = MISSION) -> MissionItem | int:
    """A MISSION_ITEM(_INT) -> the item, or the MAV_MISSION_RESULT that refuses it."""
    if kind != MISSION:
        return _geo_item_from_msg(msg, home_alt_m, kind)
    cmd, frame = int(msg.command), int(msg.frame)
    if cmd < FIRST_DO_COMMAND and cmd not in NAV_COMMANDS:
        return mavlink2.MAV_MISSION_UNSUPPORTED
    lat = lon = alt = math.nan
    if cmd in NAV_COMMANDS and cmd != px4.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        if frame not in GLOBAL_FRAMES:
            return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
        scale = 1e-7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
        lat, lon = float(msg.x) * scale, float(msg.y) * scale
        alt = float(msg.z) - (0.0 if GLOBAL_FRAMES[frame] else home_alt_m)
        ok = math.isfinite(alt) and abs(lat) <= 90.0 and abs(lon) <= 180.0
        if not ok or (lat == 0.0 and lon == 0.0 and cmd != px4.MAV_CMD_NAV_TAKEOFF):
            return mavlink2.MAV_MISSION_INVALID
        if lat == 0.0 and lon == 0.0:  # a takeoff item may leave the position open
            lat = lon = math.nan
    p = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    return MissionItem(int(msg.seq), frame, cmd, p, lat, lon, alt, bool(msg.autocontinue))


class MissionProtocol:
    """Holds the three plans and answers the protocol's messages (see the module doc).

    ``handle(msg)`` -> the replies to send back to its sender; :attr:`items` is the
    mission, :attr:`plans` every plan by mission_type, :attr:`current` the item the
    mission goes on from, :attr:`changed` counts mission replacements (the flight
    restarts from item 0 after one) and :attr:`revisions` every plan's replacements."""

    def __init__(self, home_alt_m: float, own: tuple[int, int]) -> None:
        self.home_alt_m = home_alt_m
        self.own = own  # (system id, component id) of the vehicle
        self.plans: dict[int, tuple[MissionItem, ...]] = {k: () for k in PLAN_TYPES}
        self.revisions: dict[int, int] = {k: 0 for k in PLAN_TYPES}
        self.current = 0
        self._upload: list[MissionItem | None] | None = None
        self._upload_kind = MISSION
        self._uploader: tuple[int, int] = (0, 0)

    @property
    def items(self) -> tuple[MissionItem, ...]:
        """The mission plan (MAV_MISSION_TYPE_MISSION)."""
        return self.plans[MISSION]

    @property
    def changed(self) -> int:
        """How many times the mission plan was replaced."""
        return self.revisions[MISSION]

    def handle(self, msg) -> list:
        """Replies to one protocol message (empty if it needs none)."""
        t = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = int(getattr(msg, "mission_type", 0))
        if t == "MISSION_CLEAR_ALL":
            if kind == px4.MAV_MISSION_TYPE_ALL:
                for k in PLAN_TYPES:
                    self._replace(k, ())
            elif kind in PLAN_TYPES:
                self._replace(kind, ())
            else:
                return [self._ack(src, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
            return [self._ack(src, mavlink2.MAV_MISSION_ACCEPTED, kind)]
        if kind not in PLAN_TYPES:
            if t in ("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_SET_CURRENT"):
                return []
            return [self._ack(src, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
        plan = self.plans[kind]
        if t == "MISSION_REQUEST_LIST":
            return [mavlink2.MAVLink_mission_count_message(*src, len(plan), kind)]
        if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(plan):
                return [self._ack(src, mavlink2.MAV_MISSION_INVALID_SEQUENCE, kind)]
            return [plan[msg.seq].to_msg(src, self.home_alt_m)]
        if t == "MISSION_COUNT":
            if msg.count == 0:
                self._upload = None
                self._replace(kind, ())
                return [self._ack(src, mavlink2.MAV_MISSION_ACCEPTED, kind)]
            if msg.count > MAX_ITEMS:
                return [self._ack(src, mavlink2.MAV_MISSION_NO_SPACE, kind)]
            self._upload, self._uploader = [None] * int(msg.count), src
            self._upload_kind = kind
            return [mavlink2.MAVLink_mission_request_int_message(*src, 0, kind)]
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(msg, src, kind)
        if t == "MISSION_SET_CURRENT":
            if 0 <= msg.seq < len(self.items):
                self.current = int(msg.seq)
            return [self.current_msg()]
        return []

    def current_msg(self, active: bool = False):
        """MISSION_CURRENT: the item the mission is at (the last one once it is past the
        end, as PX4 reports a finished mission), the plan's size and its state."""
        n = len(self.items)
        if n == 0:
            state = mavlink2.MISSION_STATE_NO_MISSION
        elif self.current >= n:
            state = mavlink2.MISSION_STATE_COMPLETE
        else:
            state = mavlink2.MISSION_STATE_ACTIVE if active else mavlink2.MISSION_STATE_NOT_STARTED
        return mavlink2.MAVLink_mission_current_message(min(self.current, max(n - 1, 0)), n, state)

    def _on_item(self, msg, src, kind: int) -> list:
        up = self._upload
        if up is None or src != self._uploader or kind != self._upload_kind:
            return []
        want = next(i for i, x in enumerate(up) if x is None)
        if msg.seq != want:  # out of turn: ask for the one we need
            return [mavlink2.MAVLink_mission_request_int_message(*src, want, kind)]
        item = _item_from_msg(msg, self.home_alt_m, kind)
        if isinstance(item, int):
            self._upload = None
            return [self._ack(src, item, kind)]
        up[want] = item
        if want + 1 < len(up):
            return [mavlink2.MAVLink_mission_request_int_message(*src, want + 1, kind)]
        self._upload = None
        done = [x for x in up if x is not None]
        if kind == FENCE:
            result = _check_polygons(done)
            if result != mavlink2.MAV_MISSION_ACCEPTED:
                return [self._ack(src, result, kind)]
        self._replace(kind, tuple(done))
        return [self._ack(src, mavlink2.MAV_MISSION_ACCEPTED, kind)]

    def _replace(self, kind: int, items: tuple[MissionItem, ...]) -> None:
        self.plans[kind] = items
        if kind == MISSION:
            self.current = 0
        self.revisions[kind] += 1

    @staticmethod
    def _ack(dst: tuple[int, int], result: int, kind: int):
        return mavlink2.MAVLink_mission_ack_message(dst[0], dst[1], result, kind)


__all__ = ["FENCE", "MISSION", "NAV_COMMANDS", "RALLY", "MissionItem", "MissionProtocol"]
