"""mavlink_bridge.link under attack: per-datagram and per-poll parse budgets, the
companion's vehicle lock (spoofed HEARTBEATs from another port), signing timestamps."""

from __future__ import annotations

import itertools
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import (
    MAX_BYTES_PER_DATAGRAM,
    MAX_MESSAGES_PER_DATAGRAM,
    MAX_MESSAGES_PER_POLL,
    MavUdp,
    SigningConfig,
    VehicleLock,
    heartbeat_msg,
)

DEADLINE_S = 5.0


def _hb(system: int = 1, component: int = 1) -> mavlink2.MAVLink:
    """A pymavlink packer with these ids (no socket)."""
    return mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)


def _hb_bytes(packer: mavlink2.MAVLink) -> bytes:
    return bytes(heartbeat_msg(px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4).pack(packer))


def _wait_poll(link: MavUdp, until, deadline_s: float = DEADLINE_S) -> list:
    got: list = []
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and not until(got):
        got.extend(link.recv(0.05))
    return got


def test_a_datagram_packed_with_heartbeats_is_parsed_within_its_budget():
    """The issue's flood datagram: 65 kB of ~3,100 HEARTBEATs. Only the budget is parsed
    (and fast); the rest is dropped and counted."""
    packer = _hb()
    one = _hb_bytes(packer)
    flood = one * (65_000 // len(one))
    link = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        t0 = time.perf_counter()
        msgs = link.parse_datagram(flood, ("127.0.0.1", 5))
        dt = time.perf_counter() - t0
    finally:
        link.close()
    assert len(msgs) == MAX_MESSAGES_PER_DATAGRAM
    assert link.stats.over_budget == 1
    assert dt < 0.05, f"{dt * 1e3:.1f} ms for one datagram"
    assert MAX_BYTES_PER_DATAGRAM < len(flood)


def test_junk_datagram_costs_a_bounded_scan():
    link = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        t0 = time.perf_counter()
        assert link.parse_datagram(b"\x00" * 65_000, ("127.0.0.1", 5)) == []
        dt = time.perf_counter() - t0
    finally:
        link.close()
    assert dt < 0.05 and link.stats.over_budget == 1 and link.stats.datagrams_dropped == 1


def test_one_poll_parses_at_most_its_budget_and_the_rest_waits():
    rx = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    packer = _hb()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        n = MAX_MESSAGES_PER_POLL // MAX_MESSAGES_PER_DATAGRAM + 4
        data = _hb_bytes(packer) * MAX_MESSAGES_PER_DATAGRAM
        for _ in range(n):
            tx.sendto(data, rx.local_address)
        end = time.monotonic() + DEADLINE_S
        first: list = []
        while not first and time.monotonic() < end:
            first = rx.poll()
        # wait until everything is queued, then one poll stops at its budget
        got = len(first)
        polls = 1
        while got < n * MAX_MESSAGES_PER_DATAGRAM and time.monotonic() < end:
            got += len(rx.poll())
            polls += 1
        assert got == n * MAX_MESSAGES_PER_DATAGRAM  # nothing lost, only spread out
        assert len(first) <= MAX_MESSAGES_PER_POLL + MAX_MESSAGES_PER_DATAGRAM
    finally:
        tx.close()
        rx.close()


def test_companion_locks_onto_the_first_vehicle_heartbeat_and_ignores_spoofers():
    comp = MavUdp(
        "udpin:127.0.0.1:0",
        source_system=1,
        source_component=px4.MAV_COMP_ID_ONBOARD_COMPUTER,
        vehicle_lock=VehicleLock(system=1, silence_s=3.0),
    )
    vehicle = MavUdp(f"udpout:127.0.0.1:{comp.local_address[1]}", source_system=1,
                     source_component=1)  # fmt: skip
    spoofer = MavUdp(f"udpout:127.0.0.1:{comp.local_address[1]}", source_system=1,
                     source_component=1)  # fmt: skip
    try:
        vehicle.send(heartbeat_msg(px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4))
        got = _wait_poll(comp, lambda g: len(g) >= 1)
        assert got and comp.vehicle_address == vehicle.local_address
        for _ in range(50):
            spoofer.send(heartbeat_msg(px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4))
        vehicle.send(mavlink2.MAVLink_timesync_message(0, 7))
        got = _wait_poll(comp, lambda g: any(m.get_type() == "TIMESYNC" for m in g))
        assert [m.get_type() for m in got] == ["TIMESYNC"]
        end = time.monotonic() + DEADLINE_S
        while comp.stats.foreign < 50 and time.monotonic() < end:
            comp.recv(0.05)
        assert comp.stats.foreign == 50 and comp.peer == vehicle.local_address
        # replies go to the vehicle, never to the spoofer
        comp.send(heartbeat_msg(px4.MAV_TYPE_ONBOARD_CONTROLLER, px4.MAV_AUTOPILOT_INVALID))
        assert _wait_poll(vehicle, lambda g: len(g) >= 1)
        assert spoofer.recv(0.2) == []
    finally:
        for x in (comp, vehicle, spoofer):
            x.close()


def test_vehicle_lock_moves_only_after_the_old_peer_was_silent():
    now = [0.0]
    comp = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191,
                  vehicle_lock=VehicleLock(silence_s=3.0), clock=lambda: now[0])  # fmt: skip
    a, b = ("127.0.0.1", 40001), ("127.0.0.1", 40002)
    hb = _hb_bytes(_hb())
    other = _hb_bytes(_hb(system=7))
    try:
        assert comp.parse_datagram(other, b) == []  # not the expected system: no lock
        assert comp.vehicle_address is None
        assert len(comp.parse_datagram(hb, a)) == 1 and comp.vehicle_address == a
        now[0] = 2.9
        assert comp.parse_datagram(hb, b) == [] and comp.vehicle_address == a
        now[0] = 6.0  # a silent for 6 s > 3 s: b's heartbeat takes the lock
        assert len(comp.parse_datagram(hb, b)) == 1 and comp.vehicle_address == b
        assert comp.peer == b and comp.stats.peer_changes == 1
        assert comp.parse_datagram(hb, a) == []
    finally:
        comp.close()


def test_fixed_vehicle_address_never_moves():
    now = [0.0]
    comp = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191,
                  vehicle_lock=VehicleLock(address=("127.0.0.1", 40001)),
                  clock=lambda: now[0])  # fmt: skip
    hb = _hb_bytes(_hb())
    try:
        assert comp.peer == ("127.0.0.1", 40001)  # can send before hearing anything
        now[0] = 100.0
        assert comp.parse_datagram(hb, ("127.0.0.1", 40002)) == []
        assert comp.stats.foreign == 1 and comp.vehicle_address == ("127.0.0.1", 40001)
        assert len(comp.parse_datagram(hb, ("127.0.0.1", 40001))) == 1
    finally:
        comp.close()


def test_signing_timestamp_increases_across_restarts():
    """A link opened again in the same process goes on past the stamps the last one
    sent, however far a burst of packets ran its counter ahead of the wall clock (one
    tick a packet: 100 packets in under 1 ms, as a fast machine packs them, put it up to
    1 ms ahead; here a lead of 1 s is made by hand)."""
    key = bytes(range(32))
    stamps = []
    for _ in range(2):
        link = MavUdp("udpout:127.0.0.1:9", source_system=1, source_component=191,
                      signing=SigningConfig(key))  # fmt: skip
        for _ in range(100):
            pkt = link.pack(heartbeat_msg(px4.MAV_TYPE_ONBOARD_CONTROLLER, 8))
            stamps.append(int.from_bytes(pkt[-12:-6], "little"))
        link.mav.signing.timestamp += 100_000  # a 1 s lead over the wall clock
        stamps.append(link.mav.signing.timestamp - 1)  # as if the burst's last packet
        link.close()
    assert all(b > a for a, b in itertools.pairwise(stamps)), "a signing stamp repeated"
