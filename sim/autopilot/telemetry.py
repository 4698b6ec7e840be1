"""The shim's telemetry server: streams per link, and the messages they carry.

Owns HEARTBEAT, TIMESYNC (its own requests at 10 Hz and the answers to a client's),
LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_QUATERNION, ODOMETRY, HIGHRES_IMU,
GLOBAL_POSITION_INT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, SYSTEM_TIME,
POSITION_TARGET_LOCAL_NED and AUTOPILOT_VERSION: how each is built from the truth and
the shim's state (:data:`TelemetryServer.BUILDERS`, a table name -> builder), and when
each is sent. Streams run per link at PX4's onboard rates (:data:`ONBOARD_RATES_HZ`;
a "gcs" link at :data:`GCS_RATES_HZ`) on the sim clock; MAV_CMD_SET_MESSAGE_INTERVAL
changes them per link (:meth:`TelemetryServer.set_interval`, called by
:mod:`sim.autopilot.commands`, which also answers MAV_CMD_REQUEST_MESSAGE with
:meth:`TelemetryServer.build`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import timesync_reply
from mavlink_bridge.units import G_M_S2, US_PER_S

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim, MessageSink

SEA_LEVEL_PA = 101_325.0
HPA_PER_PA = 0.01

# PX4's onboard-link stream rates, Hz (DESIGN.md).
ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "TIMESYNC": 10.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ODOMETRY": 30.0,
    "HIGHRES_IMU": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
}
# A GCS link (PX4 "normal" mode) streams less.
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 15.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 1.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
}
MSG_IDS = {
    name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
    for name in [*ONBOARD_RATES_HZ, "AUTOPILOT_VERSION"]
}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}

# SYS_STATUS: everything a real PX4 SITL reports present/enabled/healthy, plus
# PREARM_CHECK (MAVSDK's is_armable) and GPS (MAVSDK's position health).
_S = mavlink2
SENSORS_OK = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    _S.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "PX4 v1.15.0 official"


@dataclass
class _Stream:
    period_s: float
    next_s: float = 0.0


class LinkState:
    """One link: where its messages go, and its streams (name -> period, next time)."""

    def __init__(self, sink: MessageSink, rates_hz: dict[str, float]):
        self.sink = sink
        self.default_rates = dict(rates_hz)
        self.streams = {k: _Stream(1.0 / v) for k, v in rates_hz.items() if v > 0}


def _isa_pressure_pa(alt_m: float) -> float:
    """ISA static pressure (Pa) at geopotential altitude alt_m (troposphere)."""
    return SEA_LEVEL_PA * max(0.0, 1.0 - 2.25577e-5 * alt_m) ** 5.25588


class TelemetryServer:
    """Streams and message builders for one :class:`~sim.autopilot.shim.AutopilotShim`."""

    #: stream / requestable message name -> the method that builds it
    BUILDERS: ClassVar[dict[str, str]] = {
        "HEARTBEAT": "heartbeat",
        "TIMESYNC": "_timesync",
        "LOCAL_POSITION_NED": "_local_position_ned",
        "ATTITUDE": "_attitude",
        "ATTITUDE_QUATERNION": "_attitude_quaternion",
        "ODOMETRY": "_odometry",
        "HIGHRES_IMU": "_highres_imu",
        "GLOBAL_POSITION_INT": "_global_position_int",
        "SYS_STATUS": "_sys_status",
        "EXTENDED_SYS_STATE": "_extended_sys_state",
        "HOME_POSITION": "_home_position",
        "SYSTEM_TIME": "_system_time",
        "POSITION_TARGET_LOCAL_NED": "_position_target_local_ned",
    }

    def __init__(self, ap: AutopilotShim):
        self.ap = ap
        self._streams_due_s = -math.inf  # no stream is due before this sim time
        self._wall_unix_at_boot_s = time.time() - ap.now_s
        self._builders = {k: getattr(self, v) for k, v in self.BUILDERS.items()}

    # ---- schedule ------------------------------------------------------------------
    def send_streams(self) -> None:
        """Send every stream message that is due at the current sim time."""
        ap = self.ap
        now = ap.now_s
        if now + 1e-9 < self._streams_due_s:  # most physics steps: nothing is due
            return
        due = math.inf
        for name, st in ap.links.items():
            for msg_name, s in st.streams.items():
                if now + 1e-9 >= s.next_s:
                    s.next_s += s.period_s
                    if s.next_s < now - s.period_s:  # after a pause: no burst to catch up
                        s.next_s = now + s.period_s
                    ap._send(name, self.build(msg_name))
                due = min(due, s.next_s)
        self._streams_due_s = due

    def send_snapshot(self, link: str) -> None:
        """Send each of ``link``'s streams once now, their schedules unchanged: what a new
        client on the link (a restarted companion) would have had from a vehicle that
        streams on while the lockstep sim holds for it."""
        st = self.ap.links.get(link)
        if st is None:
            return
        for msg_name in list(st.streams):
            self.ap._send(link, self.build(msg_name))

    def set_interval(self, link: str, msg_id_f: float, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on ``link`` -> MAV_RESULT (-1 stops the stream,
        0 restores the link's default rate)."""
        st = self.ap.links.get(link)
        if st is None or not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return px4.MAV_RESULT_DENIED
        name = MSG_NAMES.get(int(msg_id_f))
        if name is None or name == "AUTOPILOT_VERSION":
            return px4.MAV_RESULT_DENIED
        self._streams_due_s = -math.inf  # the schedule changed: look at every stream again
        if interval_us == -1:
            st.streams.pop(name, None)
        elif interval_us == 0:
            hz = st.default_rates.get(name, ONBOARD_RATES_HZ[name])
            st.streams[name] = _Stream(1.0 / hz, self.ap.now_s)
        elif interval_us > 0:
            period = max(interval_us / US_PER_S, 1.0 / 1000.0)
            st.streams[name] = _Stream(period, self.ap.now_s)
        else:
            return px4.MAV_RESULT_DENIED
        return px4.MAV_RESULT_ACCEPTED

    def on_timesync(self, link: str, msg) -> None:
        """Answer a client's TIMESYNC request with the sim time since boot."""
        reply = timesync_reply(msg, self.ap.now_ns())
        if reply is not None:
            self.ap.counters.timesync_answered += 1
            self.ap._send(link, reply)

    # ---- builders ------------------------------------------------------------------
    def build(self, name: str):
        """The message ``name`` (a key of :data:`BUILDERS`) for the current state."""
        builder = self._builders.get(name)
        if builder is None:
            raise KeyError(name)
        return builder()

    def heartbeat(self) -> mavlink2.MAVLink_heartbeat_message:
        """The HEARTBEAT for the current state."""
        modes = self.ap.modes
        if modes.failsafe:
            status = px4.MAV_STATE_CRITICAL
        else:
            status = px4.MAV_STATE_ACTIVE if modes.armed else px4.MAV_STATE_STANDBY
        return mavlink2.MAVLink_heartbeat_message(
            self.ap.cfg.mav_type,
            px4.MAV_AUTOPILOT_PX4,
            px4.base_mode_for(modes.mode, modes.armed),
            modes.mode.custom_mode,
            status,
            3,
        )

    def _timesync(self):
        return mavlink2.MAVLink_timesync_message(0, self.ap.now_ns())

    def _local_position_ned(self):
        tr = self.ap._truth
        p, v = tr.position_ned_m, tr.velocity_ned_m_s
        return mavlink2.MAVLink_local_position_ned_message(
            self.ap.time_boot_ms, *map(float, p), *map(float, v)
        )

    def _attitude(self):
        tr = self.ap._truth
        r, pi, y = tr.euler_rad
        return mavlink2.MAVLink_attitude_message(
            self.ap.time_boot_ms, r, pi, y, *map(float, tr.rates_frd_rad_s)
        )

    def _attitude_quaternion(self):
        tr = self.ap._truth
        return mavlink2.MAVLink_attitude_quaternion_message(
            self.ap.time_boot_ms,
            *map(float, tr.q_LB),
            *map(float, tr.rates_frd_rad_s),
            [0.0, 0.0, 0.0, 0.0],
        )

    def _odometry(self):
        tr = self.ap._truth
        v_b = tr.R_LB.T @ np.asarray(tr.velocity_ned_m_s, dtype=float)
        nan21 = [math.nan] + [0.0] * 20
        return mavlink2.MAVLink_odometry_message(
            self.ap.time_usec,
            px4.MAV_FRAME_LOCAL_NED,
            px4.MAV_FRAME_BODY_FRD,
            *map(float, tr.position_ned_m),
            [float(x) for x in tr.q_LB],
            *map(float, v_b),
            *map(float, tr.rates_frd_rad_s),
            nan21,
            nan21,
            0,
            mavlink2.MAV_ESTIMATOR_TYPE_NAIVE,
            100,
        )

    def _highres_imu(self):
        tr = self.ap._truth
        a = tr.accel_ned_m_s2
        f_b = tr.R_LB.T @ (np.asarray(a, dtype=float) - np.array([0.0, 0.0, G_M_S2]))
        alt = self.ap.cfg.home.alt_m - float(tr.position_ned_m[2])
        return mavlink2.MAVLink_highres_imu_message(
            self.ap.time_usec,
            *map(float, f_b),
            *map(float, tr.rates_frd_rad_s),
            0.2,
            0.0,
            0.4,
            _isa_pressure_pa(alt) * HPA_PER_PA,
            0.0,
            alt,
            15.0,
            0x1E3F,  # acc, gyro, abs_pressure, pressure_alt, temperature
            0,
        )

    def _global_position_int(self):
        tr = self.ap._truth
        p, v = tr.position_ned_m, tr.velocity_ned_m_s
        lat, lon = self.ap.ned_to_geodetic(p)
        hdg = math.degrees(tr.euler_rad[2]) % 360.0
        return mavlink2.MAVLink_global_position_int_message(
            self.ap.time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round((self.ap.cfg.home.alt_m - float(p[2])) * 1000),
            round(-float(p[2]) * 1000),
            *(int(np.clip(round(float(x) * 100), -32768, 32767)) for x in v),
            round(hdg * 100) % 36000,
        )

    def _sys_status(self):
        return mavlink2.MAVLink_sys_status_message(
            SENSORS_OK, SENSORS_OK, SENSORS_OK, 300, 16200, -1, 100, 0, 0, 0, 0, 0, 0
        )

    def _extended_sys_state(self):
        mode = self.ap.modes.mode
        if self.ap._truth.on_ground:
            landed = px4.MAV_LANDED_STATE_ON_GROUND
        elif mode == px4.AUTO_TAKEOFF:
            landed = px4.MAV_LANDED_STATE_TAKEOFF
        elif mode == px4.AUTO_LAND:
            landed = px4.MAV_LANDED_STATE_LANDING
        else:
            landed = px4.MAV_LANDED_STATE_IN_AIR
        return mavlink2.MAVLink_extended_sys_state_message(px4.MAV_VTOL_STATE_UNDEFINED, landed)

    def _home_position(self):
        h = self.ap.cfg.home
        return mavlink2.MAVLink_home_position_message(
            round(h.lat_deg * 1e7),
            round(h.lon_deg * 1e7),
            round(h.alt_m * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self.ap.time_usec,
        )

    def _system_time(self):
        unix_us = int((self._wall_unix_at_boot_s + self.ap.now_s) * US_PER_S)
        return mavlink2.MAVLink_system_time_message(unix_us, self.ap.time_boot_ms)

    def _position_target_local_ned(self):
        tb = self.ap.time_boot_ms
        sp = self.ap.offboard.flown_sp
        if sp is None:
            mask = 0xFFF & ~0  # nothing flown from offboard
            return mavlink2.MAVLink_position_target_local_ned_message(
                tb, px4.MAV_FRAME_LOCAL_NED, mask, *([math.nan] * 11)
            )
        pos, vel, acc = sp.position_ned_m, sp.velocity_ned_m_s, sp.accel_ned_m_s2
        mask = 0
        for k, x in enumerate((*pos, *vel, *acc)):  # ignore bits 1 << 0 .. 1 << 8
            if math.isnan(x):
                mask |= 1 << k
        if math.isnan(sp.yaw_rad):
            mask |= 1024
        if math.isnan(sp.yaw_rate_rad_s):
            mask |= 2048
        return mavlink2.MAVLink_position_target_local_ned_message(
            tb,
            px4.MAV_FRAME_LOCAL_NED,
            mask,
            *pos,
            *vel,
            *acc,
            sp.yaw_rad,
            sp.yaw_rate_rad_s,
        )

    def autopilot_version(self):
        """AUTOPILOT_VERSION (REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES)."""
        return mavlink2.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            self.ap.cfg.system_id,
        )
