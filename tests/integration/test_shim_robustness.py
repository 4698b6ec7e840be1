"""Bad input and signing: the shim keeps serving and flies nothing it should not."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import CommandTimeout, MavUdp, SigningConfig
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from tests.shim_helpers import (
    Client,
    ServedVehicle,
    wait_received,
    wait_sim_elapsed,
    write_scenario,
)

VEL_SP = PositionTarget(0, velocity_m_s=(2.0, 1.0, 0.0))


def _valid_packets(packer: MavUdp) -> list[bytes]:
    """A few valid packets of different kinds, packed by a real pymavlink encoder."""
    msgs = [
        encode_setpoint(VEL_SP),
        mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3),
        mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mavlink2.MAVLink_timesync_message(0, 5),
    ]
    return [packer.pack(m) for m in msgs]


def _garbage(rng: np.random.Generator, valid: list[bytes], n: int) -> list[bytes]:
    """n bad datagrams: random bytes, truncated, bad CRC, wrong length byte, bad magic."""
    out = []
    for i in range(n):
        kind = i % 5
        base = bytearray(valid[int(rng.integers(len(valid)))])
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 300))))
        elif kind == 1:
            out.append(bytes(base[: int(rng.integers(1, len(base)))]))
        elif kind == 2:
            j = int(rng.integers(10, len(base)))
            base[j] ^= 1 + int(rng.integers(255))
            out.append(bytes(base))
        elif kind == 3:
            base[1] = (base[1] + int(rng.integers(1, 255))) % 256
            out.append(bytes(base))
        else:
            base[0] = 0xFD if base[0] != 0xFD else 0xFE
            out.append(bytes(base[: len(base) // 2]) + rng.bytes(8))
    return out


def _absurd_setpoints() -> list:
    bad = []
    for field in ("vx", "vy", "vz", "afx", "x"):
        for val in (math.nan, math.inf, -math.inf, 1e30, -3e5):
            f = dict(
                time_boot_ms=0,
                target_system=1,
                target_component=1,
                coordinate_frame=1,
                type_mask=0b110000000000,  # position + velocity + acceleration used
                x=0.0,
                y=0.0,
                z=-50.0,
                vx=0.0,
                vy=0.0,
                vz=0.0,
                afx=0.0,
                afy=0.0,
                afz=0.0,
                yaw=0.0,
                yaw_rate=0.0,
            )
            f[field] = val
            bad.append(mavlink2.MAVLink_set_position_target_local_ned_message(**f))
    bad.append(  # NaN yaw used
        mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0b100111000111, 0, 0, 0, 1, 0, 0, 0, 0, 0, math.nan, 0
        )
    )
    bad.append(  # absurd yaw rate used
        mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0b010111000111, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 1e9
        )
    )
    return bad


#: garbage datagrams sent before the sender waits for the server to have read them all: a
#: burst small enough for the server's socket buffer whenever the server is descheduled
FUZZ_BURST = 30


def _wait_read(sv: ServedVehicle, client: Client, n: int, deadline_s: float = 10.0) -> None:
    """Wait until the server's offboard link has read n datagrams in all."""
    st = sv.server.offboard.stats
    end = time.monotonic() + deadline_s
    while st.datagrams_in < n:
        assert sv.error is None, f"the server failed: {sv.error!r}"
        assert time.monotonic() < end, f"server read {st.datagrams_in} of {n} datagrams"
        client.pump(0.001)


def test_fuzz_10000_bad_datagrams_and_absurd_setpoints(tmp_path):
    rng = np.random.default_rng(20240)
    client = Client()
    path = write_scenario(tmp_path)
    # made before the flight: on a busy machine making them took over COM_OF_LOSS_T of
    # sim time between the last setpoint of the settling stream and the storm's first
    valid = _valid_packets(client.link)
    garbage = _garbage(rng, valid, 10_500)
    absurd = _absurd_setpoints()
    try:
        with ServedVehicle(path, client) as sv:
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
            for _ in range(6):
                client.link.send(encode_setpoint(VEL_SP))
                client.pump(0.05)
            assert client.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
            t_settled = sv.sim_time_s + 2.5  # let the velocity settle before the storm
            while sv.sim_time_s < t_settled:
                client.link.send(encode_setpoint(VEL_SP))
                wait_sim_elapsed(sv, client, 0.05)
            dest = sv.server.offboard.local_address
            sock = client.link.sock
            in0 = sv.server.offboard.stats.datagrams_in
            msgs0 = sv.server.offboard.stats.messages_in
            n_valid = n_absurd_sent = 0
            rej0 = sv.shim.counters.setpoints_rejected
            # paced: a small burst, then wait until the server has read all that was sent,
            # so that no datagram is lost to a full socket buffer (the kernel's, not ours)
            n_sent = in0
            for k in range(0, len(garbage), 150):
                for b in range(k, min(k + 150, len(garbage)), FUZZ_BURST):
                    for g in garbage[b : min(b + FUZZ_BURST, k + 150)]:
                        sock.sendto(g, dest)
                        n_sent += 1
                    _wait_read(sv, client, n_sent)
                for j in range(3):
                    assert client.link.send(absurd[(k // 50 + j) % len(absurd)])
                    n_valid += 1
                    n_absurd_sent += 1
                    n_sent += 1
                assert client.link.send(encode_setpoint(VEL_SP))  # the valid stream goes on
                n_valid += 1
                n_sent += 1
            wait_received(sv, client, n_sent)  # read, and handled
            assert sv.shim.mode == px4.OFFBOARD and sv.shim.counters.offboard_losses == 0
            # nothing flown from the bad input: only the valid setpoint, finite truth
            assert sv.shim.flown_sp.velocity_ned_m_s == (2.0, 1.0, 0.0)
            assert sv.shim.counters.setpoints_vehicle_rejected == 0
            tail = sv.truths[-60:]
            assert all(np.all(np.isfinite(tr.position_ned_m)) for tr in sv.truths)
            v = np.mean([tr.velocity_ned_m_s for tr in tail], axis=0)
            assert np.allclose(v, (2.0, 1.0, 0.0), atol=0.2), v
            st = sv.server.offboard.stats
            assert sv.error is None and sv.thread.is_alive()
            assert st.datagrams_in - in0 >= 10_000
            # no garbage datagram produced a message: only the valid ones arrived
            assert st.messages_in - msgs0 == n_valid
            assert st.bad_data + st.truncated >= 9_000
            n_absurd = sv.shim.counters.setpoints_rejected - rej0
            assert n_absurd == n_absurd_sent  # every one of them rejected
            texts = [m.text for _, m in client.log if m.get_type() == "STATUSTEXT"]
            assert any("ignored" in t for t in texts)
            # still serving: heartbeats flow, commands are answered, mode is OFFBOARD
            assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    finally:
        client.close()


KEY = bytes(range(32))


@pytest.fixture
def signed_server(tmp_path):
    signed = Client(signing=SigningConfig(KEY))
    path = write_scenario(tmp_path)
    with ServedVehicle(path, signed, signing_key=KEY) as sv:
        yield sv, signed
    signed.close()


def test_signing_unsigned_ignored_and_counted_signed_work(signed_server):
    sv, signed = signed_server
    hb = signed.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    assert hb is not None
    # signed commands work (and this client becomes the link's peer)
    assert signed.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
    unsigned = MavUdp(
        f"udpout:127.0.0.1:{sv.server.offboard.local_address[1]}",
        source_system=1,
        source_component=191,
    )
    wrong = MavUdp(
        f"udpout:127.0.0.1:{sv.server.offboard.local_address[1]}",
        source_system=1,
        source_component=191,
        signing=SigningConfig(bytes(32 * [7])),
    )
    try:
        st = sv.server.offboard.stats
        acc0 = sv.shim.counters.setpoints_accepted
        cmd0 = sv.shim.counters.commands
        u0, b0 = st.unsigned_rejected, st.bad_signature
        n_sent = st.datagrams_in
        for _ in range(20):
            unsigned.send(encode_setpoint(VEL_SP))
            unsigned.send(mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
            wrong.send(encode_setpoint(VEL_SP))
            n_sent += 3
            signed.pump(0.01)
        wait_received(sv, signed, n_sent)
        assert st.unsigned_rejected - u0 == 40
        assert st.bad_signature - b0 == 20
        assert sv.shim.counters.setpoints_accepted == acc0
        assert sv.shim.counters.commands == cmd0
        assert sv.shim.mode == px4.POSCTL
        # signed setpoints and mode change work
        n_sent = st.datagrams_in
        for _ in range(5):
            signed.link.send(encode_setpoint(VEL_SP))
            n_sent += 1
            signed.pump(0.05)
        wait_received(sv, signed, n_sent)
        assert sv.shim.counters.setpoints_accepted - acc0 == 5
        assert signed.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
        # an unsigned client gets no answer to its commands
        from mavlink_bridge.link import CommandClient

        with pytest.raises(CommandTimeout):
            CommandClient(unsigned, timeout_s=0.2, retries=1).arm()
    finally:
        unsigned.close()
        wrong.close()


def test_signing_outgoing_is_signed(signed_server):
    _, signed = signed_server
    signed.pump_until(lambda: signed.counts["LOCAL_POSITION_NED"] > 5, 10.0)
    s = signed.link.mav.signing
    # everything the shim sent carried a signature that verified with the key
    assert signed.counts["LOCAL_POSITION_NED"] > 5
    assert s.sig_count > 5 and s.goodsig_count == s.sig_count and s.badsig_count == 0


COMMAND_IDS = (400, 176, 22, 512, 511, 520, 410, 31010)
BAD_PARAMS = (math.nan, math.inf, -math.inf, 1e30, -1e30, -1.0, 3.5)


def test_commands_with_nan_inf_absurd_params_answered_and_harmless(tmp_path):
    client = Client()
    path = write_scenario(tmp_path, velocity_m_s=(1.0, 0.0, 0.0))
    try:
        with ServedVehicle(path, client) as sv:
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
            acks = 0
            for cmd in COMMAND_IDS:
                for bad in BAD_PARAMS:
                    for kind in ("COMMAND_LONG", "COMMAND_INT"):
                        if kind == "COMMAND_LONG":
                            m = mavlink2.MAVLink_command_long_message(1, 1, cmd, 0, *[bad] * 7)
                        else:
                            m = mavlink2.MAVLink_command_int_message(
                                1, 1, 0, cmd, 0, 0, *[bad] * 4, 2**31 - 1, -(2**31), bad
                            )
                        client.link.send(m)
                        ack = client.wait_for(
                            lambda a, c=cmd: a.get_type() == "COMMAND_ACK" and a.command == c, 5.0
                        )
                        assert ack is not None, (kind, cmd, bad)
                        acks += 1
            for bad_mode in (0xFFFFFFFF, 0, 7 << 16, 99 << 16):
                client.link.send(mavlink2.MAVLink_set_mode_message(1, 1, bad_mode))
            client.link.send(mavlink2.MAVLink_timesync_message(0, -1))
            client.link.send(mavlink2.MAVLink_timesync_message(2**63 - 1, 2**63 - 1))
            wait_received(sv, client, client.link.stats.messages_out)
            assert sv.error is None and sv.thread.is_alive()
            assert sv.shim.counters.handler_errors == 0
            assert acks == len(COMMAND_IDS) * len(BAD_PARAMS) * 2
            # none of it changed what the vehicle does: still armed, cruising in POSCTL
            assert sv.shim.mode == px4.POSCTL and sv.shim.armed
            assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
            assert np.allclose(sv.truths[-1].velocity_ned_m_s, (1.0, 0.0, 0.0), atol=0.05)
    finally:
        client.close()
