"""Lockstep: the sim does not advance past a frame time until the matching setpoint
arrives (or the timeout, logged and counted); latency is applied in sim time."""

from __future__ import annotations

import math
import time

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from tests.shim_helpers import Client, ServedVehicle, write_scenario

PHYS_DT = 1.0 / 120.0


class RecordingSink:
    """A FrameSink that remembers each call: (seq, time_usec, truth time, wall time)."""

    def __init__(self):
        self.frames: list[tuple[int, int, float, float]] = []

    def on_frame(self, seq, time_usec, truth):
        self.frames.append((seq, time_usec, truth.time_s, time.monotonic()))

    def close(self):
        pass


def _sp(ms: int, vx: float = 1.0) -> bytes:
    return encode_setpoint(PositionTarget(ms, velocity_m_s=(vx, 0.0, 0.0)))


def test_lockstep_waits_for_first_packet_then_for_each_frames_setpoint(tmp_path):
    path = write_scenario(tmp_path, lockstep=True, lockstep_timeout_s=1.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            # heartbeats flow while the sim waits at t = 0 for its first packet
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
            client.pump(0.2)
            assert sv.server.stats.steps == 0 and sink.frames == []
            client.link.send(client.link.mav.heartbeat_encode(18, 8, 0, 0, 0))
            client.pump(0.2)
            # frame 0 at t = 0 captured; nothing advances without a setpoint
            assert [f[:2] for f in sink.frames] == [(0, 0)]
            assert sv.server.stats.steps == 0
            client.link.send(_sp(0))
            client.pump(0.2)
            assert [f[:2] for f in sink.frames] == [(0, 0), (1, 33333)]
            assert sv.server.stats.steps == 4 and math.isclose(sv.shim.now_s, 4 * PHYS_DT)
            # a setpoint stamped before the frame does not release it
            client.link.send(_sp(20))
            client.pump(0.2)
            assert len(sink.frames) == 2 and sv.server.stats.steps == 4
            # no telemetry from beyond the frame time was sent
            t_max = max(
                m.time_boot_ms for _, m in client.log if m.get_type() == "LOCAL_POSITION_NED"
            )
            assert t_max <= 33
            client.link.send(_sp(33))
            client.pump(0.2)
            assert [f[:2] for f in sink.frames][-1] == (2, 66667)
            assert sv.server.stats.steps == 8
            assert sv.server.stats.lockstep_stalls == 0
            # silence: after lockstep_timeout_s of wall time a stall is logged and counted
            t_wait0 = sink.frames[-1][3]
            client.pump(1.3)
            assert sv.server.stats.lockstep_stalls >= 1
            assert any("lockstep stall" in line for line in sv.lines)
            assert len(sink.frames) >= 3
            assert sink.frames[3][3] - t_wait0 >= 0.95
            assert sink.frames[3][1] == 100000
    finally:
        client.close()


def test_lockstep_latency_delays_setpoints_in_sim_time(tmp_path):
    latency = 0.1
    path = write_scenario(tmp_path, lockstep=True, latency_s=latency, lockstep_timeout_s=2.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            flown: list[tuple[float, float]] = []

            def hook(truth):
                sp = sv.shim.flown_sp
                flown.append((truth.time_s, math.nan if sp is None else sp.velocity_ned_m_s[0]))

            sv.server.step_hook = hook
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
            client.link.send(_sp(0, 1.0))
            assert client.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
            # act as a lockstep companion: answer each frame with a setpoint stamped at its
            # capture time; the velocity names the frame
            answered = 1
            t_end = time.monotonic() + 10.0
            while answered < 25 and time.monotonic() < t_end:
                if len(sink.frames) > answered:
                    seq, usec = sink.frames[answered][:2]
                    client.link.send(_sp(usec // 1000, 1.0 + 0.01 * seq))
                    answered += 1
                client.pump(0.002)
            assert answered == 25 and sv.server.stats.lockstep_stalls == 0
            for seq in range(2, 20):
                usec = sink.frames[seq][1]
                vx = 1.0 + 0.01 * seq
                seen = sorted({v for _, v in flown if not math.isnan(v)})
                first = next((t for t, v in flown if math.isclose(v, vx, abs_tol=1e-5)), None)
                assert first is not None, (seq, seen, sv.shim.mode_log)
                expect = (usec // 1000) / 1000.0 + latency
                # applied before the step that ends at the first physics tick >= expect
                assert expect - 1e-9 <= first - PHYS_DT <= expect + PHYS_DT, (seq, first, expect)
    finally:
        client.close()
