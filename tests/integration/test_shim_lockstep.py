"""Lockstep: the sim does not advance past a frame time until the matching setpoint
arrives (or the timeout, logged and counted); latency is applied in sim time.

With a latency L > 0 the lockstep is pipelined: the sim runs ahead of frame k up to
floor_ms(t_k) + L, holds a rendered frame k+1 until frame k is answered, and its
physics is the strict lockstep's (same setpoint at every step)."""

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


def _settle(client: Client, cond, window_s: float, deadline_s: float = 10.0) -> None:
    """Receive for window_s of wall time (what the sim must not do, it would do in it),
    then on until cond() holds (what it must do: on a busy machine the server may not
    have run yet) or deadline_s has passed; the test's asserts follow."""
    client.pump(window_s)
    client.pump_until(cond, deadline_s)


def _all_read(sv: ServedVehicle, client: Client):
    """A condition: the server's offboard link has read every datagram client sent."""
    return lambda: sv.server.offboard.stats.datagrams_in >= client.link.stats.messages_out


def _start_pipelined(sv: ServedVehicle, client: Client, sink: RecordingSink) -> None:
    """The companion's first packet, then frame 0 out at t = 0 and no step before its
    answer (pipelined lockstep answers the first frame first)."""
    assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    client.link.send(client.link.mav.heartbeat_encode(18, 8, 0, 0, 0))
    _settle(client, lambda: len(sink.frames) >= 1, 0.3)
    assert [f[:2] for f in sink.frames] == [(0, 0)] and sv.server.stats.steps == 0


def _sp(ms: int, vx: float = 1.0) -> bytes:
    return encode_setpoint(PositionTarget(ms, velocity_m_s=(vx, 0.0, 0.0)))


def test_lockstep_waits_for_first_packet_then_for_each_frames_setpoint(tmp_path):
    path = write_scenario(tmp_path, lockstep=True, lockstep_timeout_s=1.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            # heartbeats flow while the sim waits at t = 0 for its first packet
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
            client.pump(0.2)
            assert sv.server.stats.steps == 0 and sink.frames == []
            client.link.send(client.link.mav.heartbeat_encode(18, 8, 0, 0, 0))
            _settle(client, lambda: len(sink.frames) >= 1, 0.2)
            # frame 0 at t = 0 captured; nothing advances without a setpoint
            assert [f[:2] for f in sink.frames] == [(0, 0)]
            assert sv.server.stats.steps == 0
            client.link.send(_sp(0))
            _settle(client, lambda: len(sink.frames) >= 2 and sv.server.stats.steps >= 4, 0.2)
            assert [f[:2] for f in sink.frames] == [(0, 0), (1, 33333)]
            assert sv.server.stats.steps == 4 and math.isclose(sv.shim.now_s, 4 * PHYS_DT)
            # a setpoint stamped before the frame does not release it
            client.link.send(_sp(20))
            _settle(client, _all_read(sv, client), 0.2)
            client.pump(0.05)  # read: now handled too
            assert len(sink.frames) == 2 and sv.server.stats.steps == 4
            # no telemetry from beyond the frame time was sent
            t_max = max(
                m.time_boot_ms for _, m in client.log if m.get_type() == "LOCAL_POSITION_NED"
            )
            assert t_max <= 33
            client.link.send(_sp(33))
            _settle(client, lambda: len(sink.frames) >= 3 and sv.server.stats.steps >= 8, 0.2)
            assert [f[:2] for f in sink.frames][-1] == (2, 66667)
            assert sv.server.stats.steps == 8
            assert sv.server.stats.lockstep_stalls == 0
            # silence: after lockstep_timeout_s of wall time a stall is logged and counted
            t_wait0 = sink.frames[-1][3]
            _settle(
                client, lambda: sv.server.stats.lockstep_stalls >= 1 and len(sink.frames) >= 4, 1.3
            )
            assert sv.server.stats.lockstep_stalls >= 1
            assert any("lockstep stall" in line for line in sv.lines)
            assert len(sink.frames) >= 3
            assert sink.frames[3][3] - t_wait0 >= 0.95
            assert sink.frames[3][1] == 100000
            # it polled before blocking, a few ms a wait, and then blocked (no busy stall)
            st = sv.server.stats
            assert 0 < st.lockstep_spin_s < 0.1 < 0.95 < st.lockstep_wait_s, (
                f"spin {st.lockstep_spin_s} s of wait {st.lockstep_wait_s} s"
            )
    finally:
        client.close()


def test_flight_wall_time_ends_at_the_last_step_not_at_the_stop(tmp_path):
    """The real-time factor's wall time is the flight's: a lockstep sim left waiting for
    a companion that has gone quiet (a finished flight, until the run is stopped)
    simulates nothing, and that wait is not flight time."""
    path = write_scenario(tmp_path, lockstep=True, lockstep_timeout_s=5.0)
    client = Client()
    sink = RecordingSink()
    silence_s = 0.6
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
            client.link.send(client.link.mav.heartbeat_encode(18, 8, 0, 0, 0))
            for ms in (0, 33, 66):
                client.pump(0.1)
                client.link.send(_sp(ms))
            _settle(client, lambda: sv.server.stats.steps >= 12, 0.1)
            t_quiet = time.monotonic()
            client.pump(silence_s)
            assert sv.server.stats.steps == 12 and sv.server.stats.lockstep_stalls == 0
        st = sv.server.stats
        assert st.wall_s - st.flight_wall_s >= silence_s, (
            f"flight_wall_s {st.flight_wall_s:.3f} s of wall_s {st.wall_s:.3f} s: it should "
            f"leave out the {silence_s} s wait after the last step"
        )
        # it ends after the last step, which followed the last setpoint
        assert 0 < st.flight_wall_s <= st.wall_s - (time.monotonic() - t_quiet) + 0.1
        assert st.lockstep_wait_s - st.flight_lockstep_wait_s >= silence_s, (
            f"flight_lockstep_wait_s {st.flight_lockstep_wait_s:.3f} s of "
            f"lockstep_wait_s {st.lockstep_wait_s:.3f} s"
        )
        assert 0 < st.flight_lockstep_wait_s < st.flight_wall_s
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
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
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


# ---- pipelined lockstep (latency L > 0): the sim runs ahead, the physics does not change


def test_pipelined_runs_ahead_at_most_to_the_latency_bound(tmp_path):
    # L = 20 ms < one frame (33 ms): after frame k the sim may begin steps only before
    # floor_ms(t_k) + L; the step that would begin at or past it waits for frame k's setpoint
    latency = 0.02
    path = write_scenario(tmp_path, lockstep=True, latency_s=latency, lockstep_timeout_s=2.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            assert sv.server.pipelined
            _start_pipelined(sv, client, sink)  # the first frame's rule: the next test
            client.link.send(_sp(0))
            _settle(client, lambda: len(sink.frames) >= 2 and sv.server.stats.steps >= 7, 0.3)
            # frame 1 (33.3 ms) sent on the way; now blocked before 58.3 ms >= 33 + 20 ms
            assert [f[:2] for f in sink.frames] == [(0, 0), (1, 33333)]
            assert sv.server.stats.steps == 7
            # a setpoint stamped before frame 1 does not release it
            client.link.send(_sp(20))
            _settle(client, _all_read(sv, client), 0.3)
            client.pump(0.05)  # read: now handled too
            assert sv.server.stats.steps == 7
            t_max = max(
                m.time_boot_ms for _, m in client.log if m.get_type() == "LOCAL_POSITION_NED"
            )
            assert t_max <= 59  # no telemetry from past the latency bound
            client.link.send(_sp(33))
            _settle(client, lambda: len(sink.frames) >= 3 and sv.server.stats.steps >= 11, 0.3)
            assert [f[:2] for f in sink.frames][-1] == (2, 66667)
            assert sv.server.stats.steps == 11  # 91.7 ms >= 66 + 20 ms
            assert sv.server.stats.lockstep_stalls == 0
    finally:
        client.close()


def test_what_the_companion_sends_before_its_first_setpoint_acts_at_t0(tmp_path):
    # the sim starts on the companion's first packet (a heartbeat or TIMESYNC, as its wall
    # clock has it); its link-up commands may come before or after. Pipelined, the sim
    # would run ahead of frame 0 to the latency bound and read them there: a 10 ms later
    # start for the streams they change, and other figures (session 14: 7 of 70 flights of
    # the faults' golden set moved between two runs on a busy machine). The first frame is
    # answered before any step: what comes before the first setpoint acts at t = 0.
    path = write_scenario(tmp_path, lockstep=True, latency_s=0.02, lockstep_timeout_s=2.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            _start_pipelined(sv, client, sink)
            # after the start: stop ATTITUDE (100 Hz) on this link, then answer frame 0
            stop = client.link.mav.command_long_encode(
                1, 1, px4.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, -1, 0, 0, 0, 0, 0
            )
            client.link.send(stop)
            client.link.send(_sp(0))
            _settle(client, lambda: sv.server.stats.steps >= 7, 0.3)
            assert sv.server.stats.steps == 7

            def stamps(kind: str) -> list[int]:
                return [m.time_boot_ms for _, m in client.log if m.get_type() == kind]

            assert max(stamps("LOCAL_POSITION_NED")) >= 33  # the streams went on ...
            late = [t for t in stamps("ATTITUDE") if t > 0]
            assert not late, f"ATTITUDE after the stop at t = 0, at {late} ms"  # ... but not it
    finally:
        client.close()


def test_pipelined_holds_the_next_frame_until_the_previous_is_answered(tmp_path):
    # L = 0.12 s > one frame: the sim renders frame k+1 and waits there (never two
    # frames unanswered), so a companion that reads the newest frame never skips one
    path = write_scenario(tmp_path, lockstep=True, latency_s=0.12, lockstep_timeout_s=2.0)
    client = Client()
    sink = RecordingSink()
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:
            _start_pipelined(sv, client, sink)
            client.link.send(_sp(0))
            _settle(client, lambda: len(sink.frames) >= 2 and sv.server.stats.steps >= 8, 0.3)
            assert [f[:2] for f in sink.frames] == [(0, 0), (1, 33333)]
            assert sv.server.stats.steps == 8
    finally:
        client.close()


def _answer_frames(sv, client, sink, n_frames: int) -> list[tuple[float, int, float]]:
    """Act as a lockstep companion for n_frames: answer each frame sent with a setpoint
    stamped as the companion stamps (ceil ms of the capture time), vx naming the frame.
    Returns per physics step (step end time, setpoints accepted, vx of the newest due
    setpoint) — what the physics saw, independent of the mode."""
    rows: list[tuple[float, int, float]] = []

    def hook(truth):
        sp = sv.shim.latest_due_sp
        vx = math.nan if sp is None else sp.velocity_ned_m_s[0]
        rows.append((truth.time_s, sv.shim.counters.setpoints_accepted, vx))

    sv.server.step_hook = hook
    assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    client.link.send(client.link.mav.heartbeat_encode(18, 8, 0, 0, 0))
    answered = 0
    t_end = time.monotonic() + 20.0
    while answered < n_frames and time.monotonic() < t_end:
        if len(sink.frames) > answered:
            seq, usec = sink.frames[answered][:2]
            client.link.send(_sp(math.ceil(usec / 1000), 1.0 + 0.01 * seq))
            answered += 1
        client.pump(0.002)
    assert answered == n_frames and sv.server.stats.lockstep_stalls == 0
    # pipelined, the answers act a latency after their frames: let the physics get past
    # the last one the test checks (frame n - 3) before stopping; on a busy machine the
    # stop could otherwise come first. (Strict lockstep already stepped past it.)
    t_needed = (n_frames - 3) / 30.0 + sv.shim.cfg.latency_s + 2 * PHYS_DT
    while sv.server.pipelined and (not rows or rows[-1][0] < t_needed):
        assert time.monotonic() < t_end, f"the sim stopped at {rows[-1][0] if rows else 0} s"
        client.pump(0.002)
        client.pump(0.002)
    sv.server.stop()
    sv.thread.join(5.0)
    return rows


def test_pipelined_setpoints_arrive_late_but_act_exactly_as_in_strict_lockstep(tmp_path):
    latency = 0.1
    n = 20
    runs = {}
    for pipeline in (False, True):
        path = write_scenario(tmp_path, lockstep=True, latency_s=latency, lockstep_timeout_s=2.0)
        client = Client()
        sink = RecordingSink()
        try:
            with ServedVehicle(
                path, client, lockstep=True, frame_sink=sink, pipeline=pipeline
            ) as sv:
                assert sv.server.pipelined is pipeline
                runs[pipeline] = (_answer_frames(sv, client, sink, n), list(sink.frames))
        finally:
            client.close()
    (strict, strict_frames), (piped, piped_frames) = runs[False], runs[True]
    # the same frames at the same capture times
    assert [f[:2] for f in piped_frames[:n]] == [f[:2] for f in strict_frames[:n]]
    # and the physics saw the same setpoint at every step
    m = min(len(strict), len(piped), int((n - 1) / 30.0 * 120))
    assert m > 60
    assert [(t, v) for t, _, v in strict[:m]] == [(t, v) for t, _, v in piped[:m]]
    for seq in range(1, n - 2):
        usec = piped_frames[seq][1]
        t_frame = usec / 1e6
        # pipelined: frame seq's setpoint was read at the next frame's time (the sim ran
        # ahead), strict: at the frame's own time
        got = {
            name: next(t - PHYS_DT for t, c, _ in rows if c >= seq + 1)
            for name, rows in (("strict", strict), ("piped", piped))
        }
        assert math.isclose(got["strict"], t_frame, abs_tol=1e-6), (seq, got)
        assert math.isclose(got["piped"], piped_frames[seq + 1][1] / 1e6, abs_tol=1e-6), got
        # ... yet it acted at the first physics tick at or after t_frame + L, not later
        vx = 1.0 + 0.01 * seq
        first = next(t - PHYS_DT for t, _, v in piped if math.isclose(v, vx, abs_tol=1e-5))
        assert t_frame + latency - 1e-6 <= first < t_frame + latency + PHYS_DT - 1e-6, (seq, first)


def _fly_until_stopped(tmp_path, early: bool) -> tuple[float, int, int]:
    """A pipelined lockstep run whose 'companion' (this test) answers frames 0..10 and then
    stops answering, as one that has ended; the stop comes either while the sim still
    steps towards its next blocking point (``early``, from the step hook) or once it is
    blocked there -> (the last step's sim time, steps, frames sent)."""
    tmp_path.mkdir()
    path = write_scenario(tmp_path, lockstep=True, latency_s=0.1, lockstep_timeout_s=5.0)
    client = Client()
    sink = RecordingSink()
    last_answered = 10
    t_stop = (last_answered + 1) / 30.0 + 2 * PHYS_DT  # between frames 11 and 12
    try:
        with ServedVehicle(path, client, lockstep=True, frame_sink=sink) as sv:

            def hook(truth):
                sv.truths.append(truth)
                if early and truth.time_s >= t_stop - 1e-9:
                    sv.server.stop()

            sv.server.step_hook = hook
            assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
            client.link.send(_sp(0, 1.0))
            assert client.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
            answered, t_end = 1, time.monotonic() + 30.0
            while answered <= last_answered and time.monotonic() < t_end:
                if len(sink.frames) > answered:
                    client.link.send(_sp(sink.frames[answered][1] // 1000, 1.0))
                    answered += 1
                client.pump(0.002)
            assert answered == last_answered + 1, f"answered {answered - 1} frames"
            if not early:  # wait until the sim is held at frame 12 (frame 11 unanswered)
                t12 = (last_answered + 2) / 30.0
                while sv.sim_time_s < t12 - 1e-9 and time.monotonic() < t_end:
                    client.pump(0.01)
                assert sv.sim_time_s >= t12 - 1e-9, f"sim at {sv.sim_time_s:.4f} s"
                client.pump(0.2)  # held there: it cannot step on without frame 11's answer
                sv.server.stop()
            sv.thread.join(10.0)
            assert not sv.thread.is_alive() and sv.error is None, sv.error
            return sv.truths[-1].time_s, sv.server.stats.steps, len(sink.frames)
    finally:
        client.close()


def test_a_stop_ends_the_lockstep_run_where_the_frame_schedule_says(tmp_path):
    """fly stops the simulator (SIGTERM) when the companion has ended; the last steps
    must not depend on how late that comes (warm and cold flights, or a loaded machine,
    gave truth.csv files a few rows apart): the run ends at the blocking point of the
    first frame nobody answered."""
    early = _fly_until_stopped(tmp_path / "early", early=True)
    late = _fly_until_stopped(tmp_path / "late", early=False)
    t12 = 12 / 30.0
    assert math.isclose(early[0], t12, abs_tol=1e-9), f"early stop: ends at {early[0]:.4f} s"
    assert early == late, f"(end s, steps, frames): early {early}, late {late}"
