"""ULog of the vehicle side, in PX4's topic names and fields (pyulog, PlotJuggler and
Flight Review read it).

The format is PX4's (docs.px4.io "ULog File Format"), version 1, written by hand (no
maintained writer library exists; pyulog is a reader): a 16-byte header (magic, version,
start timestamp µs), a flag-bits message ('B'), the definitions (formats 'F', info
'I', parameters 'P'), then the data section: one subscription ('A') per topic and
data messages ('D', the topic's fields packed little-endian in the format's order,
the first a uint64 ``timestamp`` µs). Every message starts with uint16 size and
uint8 type.

Topics logged (a subset of each PX4 message's fields, same names, types and units):
vehicle_local_position and vehicle_attitude at every physics step (truth: the
timestamps are the truth rows' times, so they line up with truth.csv);
vehicle_global_position at 10 Hz; vehicle_status at 1 Hz and on every change;
trajectory_setpoint at every step the shim flies one (offboard, orbit); vehicle_command per command
received; battery_status at 1 Hz (the constant pack SYS_STATUS reports). Times are
the vehicle clock (sim time since boot), as PX4 logs its boot time.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import BinaryIO

from mavlink_bridge import px4
from mavlink_bridge.units import US_PER_S

ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_VERSION = 1
BUFFER_BYTES = 1 << 20

#: ULog type -> struct code
_CODES = {
    "uint64_t": "Q", "int64_t": "q", "uint32_t": "I", "int32_t": "i", "uint16_t": "H",
    "int16_t": "h", "uint8_t": "B", "int8_t": "b", "bool": "?", "float": "f",
    "double": "d", "char": "c",
}  # fmt: skip

#: topic -> fields (type, name); arrays as "float[4]"
TOPICS: dict[str, tuple[tuple[str, str], ...]] = {
    "vehicle_local_position": (
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
        ("float", "x"), ("float", "y"), ("float", "z"),
        ("float", "vx"), ("float", "vy"), ("float", "vz"),
        ("float", "ax"), ("float", "ay"), ("float", "az"), ("float", "heading"),
        ("double", "ref_lat"), ("double", "ref_lon"), ("float", "ref_alt"),
        ("bool", "xy_valid"), ("bool", "z_valid"), ("bool", "v_xy_valid"),
        ("bool", "v_z_valid"), ("bool", "xy_global"), ("bool", "z_global"),
    ),
    "vehicle_global_position": (
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
        ("double", "lat"), ("double", "lon"), ("float", "alt"),
        ("float", "eph"), ("float", "epv"),
    ),
    "vehicle_attitude": (
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[4]", "q"),
    ),
    "vehicle_status": (
        ("uint64_t", "timestamp"), ("uint8_t", "nav_state"), ("uint8_t", "arming_state"),
        ("uint8_t", "vehicle_type"), ("bool", "failsafe"), ("uint8_t", "system_id"),
        ("uint8_t", "component_id"),
    ),
    "trajectory_setpoint": (
        ("uint64_t", "timestamp"), ("float[3]", "position"), ("float[3]", "velocity"),
        ("float[3]", "acceleration"), ("float[3]", "jerk"), ("float", "yaw"),
        ("float", "yawspeed"),
    ),
    "vehicle_command": (
        ("uint64_t", "timestamp"), ("double", "param5"), ("double", "param6"),
        ("float", "param1"), ("float", "param2"), ("float", "param3"), ("float", "param4"),
        ("float", "param7"), ("uint32_t", "command"), ("uint8_t", "target_system"),
        ("uint8_t", "target_component"), ("uint8_t", "source_system"),
        ("uint8_t", "source_component"), ("bool", "from_external"),
    ),
    "battery_status": (
        ("uint64_t", "timestamp"), ("bool", "connected"), ("float", "voltage_v"),
        ("float", "current_a"), ("float", "remaining"),
    ),
}  # fmt: skip

# PX4 vehicle_status.nav_state values (msg/VehicleStatus.msg) for the shim's modes
NAV_STATE = {
    px4.MANUAL: 0, px4.ALTCTL: 1, px4.POSCTL: 2, px4.AUTO_MISSION: 3, px4.AUTO_LOITER: 4,
    px4.AUTO_RTL: 5, px4.ACRO: 10, px4.OFFBOARD: 14, px4.STABILIZED: 15,
    px4.AUTO_TAKEOFF: 17, px4.AUTO_LAND: 18, px4.POSCTL_ORBIT: 21, px4.AUTO_READY: 4,
}  # fmt: skip
ARMING_STATE_DISARMED = 1  # vehicle_status.ARMING_STATE_DISARMED
ARMING_STATE_ARMED = 2
BATTERY_V, BATTERY_A = 16.2, 3.0  # what SYS_STATUS reports


def _struct_for(fields: Sequence[tuple[str, str]]) -> struct.Struct:
    codes = []
    for typ, _ in fields:
        base, _, n = typ.partition("[")
        codes.append((n.rstrip("]") if n else "") + _CODES[base])
    return struct.Struct("<" + "".join(codes))


class ULogWriter:
    """Writes one ULog file; ``write(topic, timestamp_us, *values)`` after the header.

    Values are given in the topic's field order without the timestamp (arrays as
    sequences). Buffered: :meth:`flush` writes out what is complete, :meth:`close`
    ends the file. A killed run leaves a file readable up to the last flush.
    """

    def __init__(self, path: Path, start_us: int = 0, info: dict[str, str] | None = None):
        self.f: BinaryIO = open(path, "wb", buffering=BUFFER_BYTES)  # closed in close()
        self.f.write(ULOG_MAGIC + bytes([ULOG_VERSION]) + struct.pack("<Q", start_us))
        self._msg(b"B", bytes(16) + bytes(24))  # no compat / incompat flags, no appendix
        self._structs: dict[str, tuple[int, struct.Struct]] = {}
        for name, fields in TOPICS.items():
            fmt = f"{name}:" + "".join(f"{t} {n};" for t, n in fields)
            self._msg(b"F", fmt.encode())
        for key, value in (info or {}).items():
            k = f"char[{len(value.encode())}] {key}".encode()
            self._msg(b"I", bytes([len(k)]) + k + value.encode())
        for msg_id, (name, fields) in enumerate(TOPICS.items()):
            self._msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
            self._structs[name] = (msg_id, _struct_for(fields))

    def _msg(self, kind: bytes, payload: bytes) -> None:
        self.f.write(struct.pack("<H", len(payload)) + kind + payload)

    def write(self, topic: str, timestamp_us: int, *values) -> None:
        """One data message of ``topic`` at ``timestamp_us`` (µs, vehicle clock)."""
        if self.f.closed:
            return
        msg_id, st = self._structs[topic]
        flat: list = [timestamp_us]
        for v in values:
            if isinstance(v, (tuple, list)):
                flat.extend(v)
            else:
                flat.append(v)
        self._msg(b"D", struct.pack("<H", msg_id) + st.pack(*flat))

    def flush(self) -> None:
        """Write the buffered messages to the file."""
        if not self.f.closed:
            self.f.flush()

    def close(self) -> None:
        """Close the file."""
        if not self.f.closed:
            self.f.close()


class VehicleULog:
    """The vehicle side's ULog for a running :class:`sim.autopilot.shim.AutopilotShim`: call
    :meth:`step` after every physics step (the serve loop's step hook) and
    :meth:`command` for every command received (the shim's ``on_command``)."""

    GLOBAL_PERIOD_S = 0.1
    SLOW_PERIOD_S = 1.0

    def __init__(self, path: Path, shim) -> None:
        self.shim = shim
        h = shim.cfg.home
        self.home = h
        self.log = ULogWriter(
            path, 0, {"sys_name": "visavoid-sim", "ver_sw": "PX4-like shim", "sys_mcu": "SITL"}
        )
        self._next_global = 0.0
        self._next_slow = 0.0
        self._status: tuple | None = None

    def step(self, tr) -> None:
        """Log one physics step's truth (and what is due) at its time."""
        shim, lg = self.shim, self.log
        t = round(tr.time_s * US_PER_S)
        p = tr.position_ned_m.tolist()
        v = tr.velocity_ned_m_s.tolist()
        a = tr.accel_ned_m_s2.tolist()
        q = tr.q_LB.tolist()
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        h = self.home
        lg.write(
            "vehicle_local_position", t, t, *p, *v, *a, yaw, h.lat_deg, h.lon_deg, h.alt_m,
            True, True, True, True, True, True,
        )  # fmt: skip
        lg.write("vehicle_attitude", t, t, q)
        if tr.time_s + 1e-9 >= self._next_global:
            self._next_global = tr.time_s + self.GLOBAL_PERIOD_S
            lat, lon = shim.ned_to_geodetic(p)
            lg.write("vehicle_global_position", t, t, lat, lon, h.alt_m - p[2], 0.5, 0.5)
        status = (
            NAV_STATE.get(shim.mode, 4),
            ARMING_STATE_ARMED if shim.armed else ARMING_STATE_DISARMED,
            bool(shim.failsafe),
        )
        slow = tr.time_s + 1e-9 >= self._next_slow
        if slow or status != self._status:
            self._status = status
            lg.write(
                "vehicle_status", t, status[0], status[1], 2, status[2],
                shim.cfg.system_id, shim.cfg.component_id,
            )  # fmt: skip
        if slow:
            self._next_slow = tr.time_s + self.SLOW_PERIOD_S
            lg.write("battery_status", t, True, BATTERY_V, BATTERY_A, 1.0)
        sp = shim.flown_sp
        if sp is not None:
            nan3 = (math.nan, math.nan, math.nan)
            lg.write(
                "trajectory_setpoint", t, sp.position_ned_m, sp.velocity_ned_m_s,
                sp.accel_ned_m_s2, nan3, sp.yaw_rad, sp.yaw_rate_rad_s,
            )  # fmt: skip

    def command(self, cmd: int, params: Sequence[float], src: tuple[int, int], target) -> None:
        """Log one received command (MAV_CMD id, param1..7, source and target ids)."""
        p = [float(x) for x in params] + [math.nan] * (7 - len(params))
        self.log.write(
            "vehicle_command", round(self.shim.now_s * US_PER_S), p[4], p[5], p[0], p[1],
            p[2], p[3], p[6], int(cmd), int(target[0]) & 0xFF, int(target[1]) & 0xFF,
            int(src[0]) & 0xFF, int(src[1]) & 0xFF, True,
        )  # fmt: skip

    def flush(self) -> None:
        """Write out what is buffered."""
        self.log.flush()

    def close(self) -> None:
        """End the file."""
        self.log.close()


__all__ = ["NAV_STATE", "TOPICS", "ULogWriter", "VehicleULog"]
