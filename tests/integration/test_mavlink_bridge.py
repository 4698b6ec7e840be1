"""mavlink_bridge on its own: PX4 modes, setpoint type_mask rules, typed decode,
connection strings, signing keys and signing over UDP, commands with retry, TIMESYNC."""

from __future__ import annotations

import math
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import (
    CommandClient,
    CommandTimeout,
    ConnectionStringError,
    LinkMonitor,
    MavUdp,
    SigningConfig,
    SigningKeyError,
    TimesyncEstimator,
    heartbeat_msg,
    load_signing_key,
    parse_connection,
    timesync_reply,
    wait_heartbeat,
)
from mavlink_bridge.messages import (
    FORCE_SET,
    AttitudeQuaternion,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
    SetpointRejected,
    decode_setpoint,
    decode_state,
    encode_setpoint,
)

# ---- PX4 modes ------------------------------------------------------------------


def test_custom_mode_encoding_matches_px4_layout():
    # px4_custom_mode: union { uint16 reserved; uint8 main_mode; uint8 sub_mode }
    assert px4.OFFBOARD.custom_mode == 6 << 16 == 393216
    assert px4.POSCTL.custom_mode == 196608
    assert px4.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24) == 50593792
    assert px4.AUTO_TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert px4.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    for m in px4.ALL_MODES:
        assert px4.mode_from_custom(m.custom_mode) == m
        assert px4.decode_custom_mode(m.custom_mode) == (m.main_mode, m.sub_mode)
        assert px4.mode_by_name(m.name.lower()) == m
    # the low 16 bits are reserved; non-AUTO modes ignore the sub-mode
    assert px4.mode_from_custom(px4.OFFBOARD.custom_mode | 0xBEEF) == px4.OFFBOARD
    assert px4.mode_from_pair(px4.MAIN_POSCTL, 5) == px4.POSCTL


@pytest.mark.parametrize("custom", [0, 9 << 16, (4 << 16) | (9 << 24)])
def test_unknown_modes_raise(custom):
    with pytest.raises(px4.ModeError):
        px4.mode_from_custom(custom)


def test_base_mode_flags():
    assert px4.base_mode_for(px4.OFFBOARD, armed=True) == 1 | 4 | 8 | 16 | 128
    assert px4.base_mode_for(px4.POSCTL, armed=False) == 1 | 8 | 16 | 64
    assert px4.base_mode_for(px4.AUTO_LOITER, armed=False) == 1 | 4 | 8 | 16
    with pytest.raises(px4.ModeError):
        px4.encode_custom_mode(256)


# ---- setpoints --------------------------------------------------------------------


def _raw(type_mask: int, frame: int = 1, ts: int = 0, tc: int = 0, **vals):
    f = dict(x=1.0, y=2.0, z=-3.0, vx=4.0, vy=5.0, vz=-0.5, afx=0.1, afy=0.2, afz=-0.3)
    f.update(vals)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        1234, ts, tc, frame, type_mask, *f.values(), 0.5, 0.1
    )


P, V, A = 0b111, 0b111000, 0b111000000
NOYAW = 1024 | 2048


@pytest.mark.parametrize(
    "mask,used",
    [
        (V | A | NOYAW, "p"),
        (P | A | NOYAW, "v"),
        (P | V | NOYAW, "a"),
        (A | NOYAW, "pv"),
        (P | NOYAW, "va"),
        (NOYAW, "pva"),
        (3135, "a"),  # MAVSDK set_acceleration_ned
    ],
)
def test_accepted_setpoint_combinations(mask, used):
    sp = decode_setpoint(_raw(mask), 1, 1)
    assert (sp.position_m is not None) == ("p" in used)
    assert (sp.velocity_m_s is not None) == ("v" in used)
    assert (sp.accel_m_s2 is not None) == ("a" in used)
    assert sp.yaw_rad is None and sp.yaw_rate_rad_s is None
    assert sp.time_boot_ms == 1234
    if sp.velocity_m_s is not None:
        assert sp.velocity_m_s == (4.0, 5.0, -0.5)


def test_mixed_axes_as_px4_flies_them():
    """PX4 takes each axis by itself (x and y paired): velocity north/east with a height
    to hold by position; the ignored components come back NaN and re-encode alike."""
    m = _raw(1 | 2 | 32 | A | NOYAW)  # position down + velocity north/east
    sp = decode_setpoint(m, 1, 1)
    assert sp.position_m[:2] == pytest.approx((math.nan, math.nan), nan_ok=True)
    assert sp.position_m[2] == -3.0 and sp.velocity_m_s[:2] == (4.0, 5.0)
    assert math.isnan(sp.velocity_m_s[2]) and sp.accel_m_s2 is None
    again = encode_setpoint(sp)
    assert again.type_mask == m.type_mask and (again.x, again.vz) == (0.0, 0.0)
    assert decode_setpoint(again).velocity_m_s[:2] == (4.0, 5.0)


@pytest.mark.parametrize(
    "msg,why",
    [
        (_raw(P | V | NOYAW | FORCE_SET), "FORCE"),
        (_raw(P | A | NOYAW, frame=7), "frame"),
        (_raw(P | A | NOYAW, frame=12), "frame"),
        (_raw(P | A | NOYAW, frame=0), "frame"),
        (_raw(P | V | A | NOYAW), "all setpoint groups ignored"),
        (_raw(0b110111111011), "axis north has no setpoint"),  # position down only
        (_raw(0b110111000101), "north (velocity) and east (position+velocity)"),
        (_raw(V | NOYAW), "position+acceleration"),
        (_raw(P | A | NOYAW, vx=math.nan), "not finite"),
        (_raw(P | A | NOYAW, vy=math.inf), "not finite"),
        (_raw(P | A | NOYAW, vz=1e4), "beyond"),
        (_raw(V | A | NOYAW, x=1e9), "beyond"),
        (_raw(P | V | 2048, afx=0.0), "yaw"),  # yaw used... with finite 0.5: fine? see below
        (_raw(P | A | NOYAW, ts=2), "target_system"),
        (_raw(P | A | NOYAW, tc=9), "target_component"),
    ],
)
def test_rejected_setpoints_name_the_reason(msg, why):
    if why == "yaw":  # yaw 0.5 rad is valid; an absurd one is not
        msg.yaw = 1e6
    with pytest.raises(SetpointRejected) as e:
        decode_setpoint(msg, 1, 1)
    assert why in str(e.value)
    assert e.value.proof_of_life is False


def test_ignored_fields_may_hold_anything():
    sp = decode_setpoint(_raw(P | A | NOYAW, x=math.nan, afz=math.inf), 1, 1)
    assert sp.velocity_m_s == (4.0, 5.0, -0.5)


def test_encode_setpoint_round_trip_through_the_wire():
    pt = PositionTarget(
        42, velocity_m_s=(1.5, -2.0, 0.25), accel_m_s2=(0.5, 0.0, -0.125), yaw_rad=0.75
    )
    a = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191)
    b = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        (m,) = b.parse_datagram(a.pack(encode_setpoint(pt)))
        back = decode_setpoint(m, 1, 1)
        assert back == pt
        assert m.type_mask == P | 2048
    finally:
        a.close()
        b.close()


def test_encode_refuses_what_the_vehicle_would_drop():
    with pytest.raises(SetpointRejected):
        encode_setpoint(PositionTarget(0))
    with pytest.raises(SetpointRejected):
        encode_setpoint(PositionTarget(0, velocity_m_s=(math.nan, 0.0, 0.0)))


# ---- state messages ----------------------------------------------------------------


def test_decode_state_units_and_types():
    mav = mavlink2.MAVLink(None, 1, 1)
    hb = mavlink2.MAVLink_heartbeat_message(4, 12, 1 | 128, px4.OFFBOARD.custom_mode, 4, 3)
    hb.pack(mav)
    s = decode_state(hb)
    assert isinstance(s, Heartbeat) and s.armed and s.mode == px4.OFFBOARD
    lp = decode_state(mavlink2.MAVLink_local_position_ned_message(10, 1, 2, 3, 4, 5, 6))
    assert lp == LocalPositionNed(10, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    q = decode_state(mavlink2.MAVLink_attitude_quaternion_message(5, 1, 0, 0, 0, 0.1, 0, 0))
    assert isinstance(q, AttitudeQuaternion) and q.q_LB == (1.0, 0.0, 0.0, 0.0)
    imu = decode_state(
        mavlink2.MAVLink_highres_imu_message(7, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 12, 20, 0)
    )
    assert isinstance(imu, HighresImu) and imu.specific_force_frd_m_s2[2] == pytest.approx(-9.8)
    gp = decode_state(
        mavlink2.MAVLink_global_position_int_message(
            1, 323589000, -849485000, 150000, 50000, 150, -20, 5, 9000
        )
    )
    assert gp.lat_deg == pytest.approx(32.3589) and gp.relative_alt_m == 50.0
    assert gp.velocity_ned_m_s == (1.5, -0.2, 0.05) and gp.heading_deg == 90.0
    assert decode_state(mavlink2.MAVLink_vfr_hud_message(0, 0, 0, 0, 0, 0)) is None


# ---- connection strings, signing keys ------------------------------------------------


@pytest.mark.parametrize(
    "bad", ["udp:127.0.0.1", "tcp:127.0.0.1:5760", "udpin:h:port", "udpout:1.2.3.4:0", "x"]
)
def test_bad_connection_strings(bad):
    with pytest.raises(ConnectionStringError):
        parse_connection(bad)


def test_connection_string_modes():
    assert parse_connection("udpin:0.0.0.0:14540").mode == "udpin"
    assert parse_connection("udp:0.0.0.0:14540").mode == "udpin"
    assert parse_connection("udpout:127.0.0.1:14580").port == 14580


def test_signing_key_files(tmp_path):
    hexkey = tmp_path / "k.hex"
    hexkey.write_text(bytes(range(32)).hex() + "\n")
    assert load_signing_key(hexkey) == bytes(range(32))
    raw = tmp_path / "k.bin"
    raw.write_bytes(bytes(range(100, 132)))
    assert load_signing_key(raw) == bytes(range(100, 132))
    for content in (b"short", b"z" * 64):
        bad = tmp_path / "bad"
        bad.write_bytes(content)
        with pytest.raises(SigningKeyError, match="64 hex digits"):
            load_signing_key(bad)
    with pytest.raises(SigningKeyError, match="missing"):
        load_signing_key(tmp_path / "missing")


def test_forged_packet_cannot_lock_out_the_signed_sender():
    """pymavlink alone stores a packet's timestamp before checking its HMAC."""
    key = bytes(range(32))
    rx = MavUdp(
        "udpin:127.0.0.1:0", source_system=1, source_component=1, signing=SigningConfig(key)
    )
    good = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191,
                  signing=SigningConfig(key))  # fmt: skip
    forged = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191,
                    signing=SigningConfig(bytes(32)))  # fmt: skip
    try:
        forged.mav.signing.timestamp = good.mav.signing.timestamp + 10**9  # from the future
        hb = heartbeat_msg(px4.MAV_TYPE_GCS, px4.MAV_AUTOPILOT_INVALID)
        assert rx.parse_datagram(forged.pack(hb)) == []
        assert len(rx.parse_datagram(good.pack(hb))) == 1
        assert rx.stats.bad_signature == 1
        plain = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191)
        assert rx.parse_datagram(plain.pack(hb)) == []
        assert rx.stats.unsigned_rejected == 1
        plain.close()
    finally:
        for x in (rx, good, forged):
            x.close()


# ---- commands, heartbeat, timesync over loopback ---------------------------------------


class _Responder(threading.Thread):
    """A vehicle stand-in: ignores the first ``drop`` commands, then acks ACCEPTED."""

    def __init__(self, drop: int):
        super().__init__(daemon=True)
        self.link = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
        self.drop, self.seen = drop, []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            for m in self.link.recv(0.02):
                if m.get_type() == "COMMAND_LONG":
                    self.seen.append(m.confirmation)
                    if len(self.seen) > self.drop:
                        ack = mavlink2.MAVLink_command_ack_message(m.command, 0, 0, 0, 1, 191)
                        self.link.send(ack)
                elif m.get_type() == "TIMESYNC":
                    r = timesync_reply(m, time.monotonic_ns() + 5_000_000_000)
                    if r is not None:
                        self.link.send(r)
            self.link.send(heartbeat_msg(4, 12, 1, px4.POSCTL.custom_mode, 3))


@pytest.fixture
def responder():
    r = _Responder(drop=2)
    r.start()
    c = MavUdp(f"udpout:127.0.0.1:{r.link.local_address[1]}", source_system=1, source_component=191)
    yield r, c
    r.stop.set()
    r.join(2)
    r.link.close()
    c.close()


def test_command_retries_with_confirmation_then_acked(responder):
    r, c = responder
    c.send(heartbeat_msg(18, 8))
    ack = CommandClient(c, timeout_s=0.15, retries=3).arm()
    assert ack.accepted and r.seen == [0, 1, 2]


def test_command_timeout_after_retries(responder):
    r, c = responder
    r.drop = 100
    with pytest.raises(CommandTimeout, match="3 tries"):
        CommandClient(c, timeout_s=0.05, retries=2).set_mode(px4.OFFBOARD)
    assert r.seen == [0, 1, 2]


def test_heartbeat_wait_and_link_monitor(responder):
    _, c = responder
    c.send(heartbeat_msg(18, 8))
    hb = wait_heartbeat(c, 2.0, system=1)
    assert hb is not None and hb.mode == px4.POSCTL
    mon = LinkMonitor(timeout_s=1.0)
    m = c.recv_match("HEARTBEAT", 1.0)
    mon.on_message(m, now_s=10.0)
    assert mon.alive(10.5) and not mon.alive(11.2) and mon.count == 1
    assert wait_heartbeat(c, 0.3, system=42) is None


def test_timesync_estimator_finds_offset(responder):
    _, c = responder
    est = TimesyncEstimator()
    for _ in range(10):
        c.send(est.request(time.monotonic_ns()))
        m = c.recv_match("TIMESYNC", 0.5, lambda t: t.tc1 != 0)
        assert m is not None
        est.on_message(m, time.monotonic_ns())
    assert est.samples == 10
    assert abs(est.offset_ns - 5e9) < 5e6  # 5 s offset, within 5 ms on loopback
    with pytest.raises(RuntimeError):
        TimesyncEstimator().remote_ns(0)


def test_timesync_reply_roles():
    req = mavlink2.MAVLink_timesync_message(0, 777)
    rep = timesync_reply(req, 123)
    assert (rep.tc1, rep.ts1) == (123, 777)
    assert timesync_reply(rep, 5) is None  # replies are not answered
    assert timesync_reply(req, 0).tc1 == 1  # tc1 = 0 would read as a request
