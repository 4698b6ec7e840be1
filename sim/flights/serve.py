"""``visavoid-sim serve SCENARIO [--realtime | --lockstep]``: the vehicle as a SITL.

Starts the scenario's vehicle (JSBSim or point mass) and the PX4-style autopilot shim
(:mod:`sim.autopilot.shim`) and serves MAVLink 2 on UDP like PX4 SITL:

* offboard link (companion, MAVSDK): binds 14580, sends to 127.0.0.1:14540;
* GCS link (QGC, MAVProxy): binds 18570, sends to 127.0.0.1:14550;

each replying to the source of the first valid packet it receives. Camera frames
(the renderer, :mod:`sim.camera.in_loop`) go as JPEG over UDP to 127.0.0.1:5600 at
``scenario.camera.rate_hz`` of sim time. All ports are options, so tests and
parallel runs can stay off the defaults.

Time (DESIGN.md "Lockstep and real time"): one sim clock; every MAVLink stamp and
every frame's capture time is on it.

* ``--realtime``: the sim paces itself to the wall clock; nothing waits. A sim that
  falls more than ``REALTIME_MAX_LAG_S`` behind (the host stalled it) slips its pacing
  instead of catching up, counted in :class:`ServeStats`.
* ``--lockstep``: the sim stays at t = 0 (sending heartbeats once a second) until
  the first MAVLink packet arrives on the offboard link (``--start-timeout-s``;
  after it the sim starts anyway, logged). After each camera frame captured at t it
  does not advance until a SET_POSITION_TARGET_LOCAL_NED with time_boot_ms >= t has
  arrived, or ``lockstep_timeout_s`` of wall time has passed (a logged, counted
  lockstep stall). Between frames it runs as fast as it can.
* ``--lockstep`` with a processing latency L > 0 (pipelined, the default then;
  ``--no-pipeline`` keeps the strict wait): a setpoint stamped t_k cannot act on
  the physics before t_k + L, so after sending frame k the sim keeps stepping and
  renders frame k+1, and blocks only before it would begin a step at or past
  t_k + L, or send frame k+1, without frame k's setpoint. Its physics is the
  strict one: every setpoint still takes effect at min(stamp, t_k) + L. For
  determinism the sim reads the companion's messages only at those blocking
  points (its commands therefore take effect there, at the next frame time
  instead of at t_k: a mode switch acts one frame period later than in strict
  lockstep) and never has more than one frame unanswered, so a companion that
  takes the newest frame never skips one. Sim and companion then work at the
  same time, one core each.

With ``--no-camera`` no frames are rendered or sent, but in lockstep the frame
schedule still paces the waits (a companion that stamps its setpoints with the
telemetry's time_boot_ms keeps the sim going).

Faults (the scenario's ``[faults]``, :mod:`sim.flights.faults`, injected by
:mod:`sim.flights.fault_inject`): a dropped camera frame is neither rendered nor sent nor waited
for; a delayed one (``frame_latency_jitter_s``) waits in the pipelined loop's delivery
queue until its capture time + delay (the strict loop sends it at once), and its
setpoint still acts at capture time + L when it comes before that (the delay is part
of the modelled latency), else when it arrives; one overtaken by a newer frame is sent
but not waited for. Telemetry faults filter what the offboard link sends. In an offboard
outage the companion's messages are read and dropped, their setpoint stamps still pace
the lockstep (so the flight stays deterministic). ``companion_kill_at_s`` (lockstep
only): the companion (``companion_pid``) is SIGKILLed at the first frame answered at or
after that time, frames are not waited for while it is dead, and at the restart time
``restart_hook`` is called and the sim holds until the new companion speaks, before the
frame of that time is sent (the new companion answers it: no lockstep stall).

A setpoint takes effect ``latency_s`` of sim time after its stamp (scenario
``sim.latency_s``, ``--latency-s`` overrides). Ctrl-C / SIGTERM stop cleanly (exit
0, a summary line on stdout); an error inside the simulation stops it with exit 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mavlink_bridge import px4
from mavlink_bridge.link import MavUdp, SigningConfig, load_signing_key, parse_host_port
from mavlink_bridge.units import US_PER_S
from sim.autopilot.shim import LOSS_ACTIONS, AutopilotShim, ShimConfig
from sim.flights.fault_inject import FaultEvents, TelemetryFaults
from sim.flights.faults import COMPANION_RESTART_S
from sim.scenarios.scenario import HomePoint, Scenario, ScenarioError, check_home, load_scenario
from sim.vehicle.base import Vehicle, VehicleTruth

US_PER_MS = 1000
MS_PER_S = 1000
START_HEARTBEAT_PERIOD_S = 1.0
#: lockstep: poll for the awaited setpoint this long (wall s) before blocking. Measured on
#: a 2-vCPU VM (8 interleaved paper flights each): blocking at once, the simulator's
#: halted vCPU woke late and cold; polling for 3 ms raised the real-time factor by 6%
LOCKSTEP_SPIN_S = 0.003
#: --realtime: a sim more than this far (wall s) behind the wall clock (the host stalled
#: the process) gives the lag up rather than stepping flat out to catch up. A catch-up
#: sprint would advance sim time while the clients, stalled too, sent nothing: at
#: --speed 4 a 0.3 s stall became 1.2 s of sim time without a setpoint, an offboard loss.
REALTIME_MAX_LAG_S = 0.1


class FrameSink(Protocol):
    """Called by the serve loop at each camera frame time (sim clock)."""

    def on_frame(self, seq: int, time_usec: int, truth: VehicleTruth) -> None:
        """Render/send frame ``seq`` captured at ``time_usec`` (vehicle clock, µs)."""

    def close(self) -> None:
        """Release resources."""


class CameraFrameSink:
    """The real camera: :class:`sim.camera.in_loop.SimCamera` + ``FrameSender`` to ``addr``.

    Besides ``on_frame`` it offers the split the pipelined lockstep uses:
    :meth:`prepare` (render + JPEG-encode, done while the companion works) and
    :meth:`send_prepared` (the datagrams, sent once the previous frame is answered).
    """

    def __init__(
        self,
        scenario: Scenario,
        addr: tuple[str, int],
        rng: np.random.Generator,
        events: FaultEvents | None = None,
    ):
        from sim.camera.in_loop import FrameSender, SimCamera

        self.cam = SimCamera(scenario, rng, events)
        self.sender = FrameSender(addr)
        self.quality = scenario.camera.jpeg_quality
        self.errors = 0

    def rendered(self, seq: int, frame) -> None:
        """Called with each rendered frame (a ``RenderedFrame``) before it is encoded."""

    def fate(self, seq: int, time_usec: int) -> float | None:
        """Frame ``seq``'s fate under the scenario's camera faults: None = dropped (never
        rendered or sent), else its extra delivery delay, sim s (0 without faults)."""
        cf = self.cam.camera_faults
        return 0.0 if cf is None else cf.fate(seq, time_usec / US_PER_S)

    def prepare(self, seq: int, time_usec: int, truth: VehicleTruth) -> list[bytes]:
        """Render frame ``seq`` for ``truth`` and encode it -> its datagrams (not sent)."""
        cal = self.cam.calibration
        enc = self.sender.encoder(cal.width_px, cal.height_px, self.quality)
        # bands the encoder holds are not even painted
        frame = self.cam.render(truth, enc.cached_bands if enc.banded else None)
        self.rendered(seq, frame)
        return self.sender.datagrams(
            seq, frame.time_usec, frame.image_bgr, self.quality, frame.band_keys
        )

    def send_prepared(self, datagrams: list[bytes]) -> None:
        """Send what :meth:`prepare` returned; a datagram the OS refuses is counted (in
        ``errors`` and the sender's ``send_errors``) and the rest of the frame dropped."""
        refused = self.sender.send_errors
        self.sender.send_datagrams(datagrams)
        if self.sender.send_errors != refused:
            self.errors += 1

    def on_frame(self, seq: int, time_usec: int, truth: VehicleTruth) -> None:
        """Render the frame for ``truth`` and send it; send errors are counted."""
        try:
            self.send_prepared(self.prepare(seq, time_usec, truth))
        except OSError:
            self.errors += 1

    def close(self) -> None:
        """Close the sender's socket."""
        self.sender.close()


@dataclass(frozen=True)
class ServeOptions:
    """How to serve. Ports 0 = OS-assigned; gcs_bind_port None = no GCS link.

    latency_s / lockstep_timeout_s: None = the scenario's value.
    duration_s: stop after this much sim time (None: run until stopped).
    speed: real-time factor for --realtime pacing (1 = wall clock).
    pipeline: in lockstep with a latency > 0, run ahead of the companion by up to the
    latency (module doc); False keeps the strict wait at every frame.
    lockstep_spin_s: in lockstep, how long (wall s) to poll the links for the awaited
    setpoint before blocking in select (0: block at once). On a virtual machine an idle
    vCPU halts, and waking it again costs more than the poll (see LOCKSTEP_SPIN_S).
    realtime_max_lag_s: in --realtime, the most the sim may fall behind the wall clock
    (wall s) before it gives the time up instead of catching up (REALTIME_MAX_LAG_S).
    """

    lockstep: bool
    bind_host: str = "127.0.0.1"
    offboard_bind_port: int = 14580
    offboard_remote: tuple[str, int] = ("127.0.0.1", 14540)
    gcs_bind_port: int | None = 18570
    gcs_remote: tuple[str, int] = ("127.0.0.1", 14550)
    latency_s: float | None = None
    lockstep_timeout_s: float | None = None
    start_timeout_s: float = 60.0
    duration_s: float | None = None
    com_of_loss_t_s: float = 1.0
    loss_action: str = "hold"
    signing_key: bytes | None = None
    speed: float = 1.0
    pipeline: bool = True
    lockstep_spin_s: float = LOCKSTEP_SPIN_S
    realtime_max_lag_s: float = REALTIME_MAX_LAG_S


@dataclass
class ServeStats:
    """What a run did: steps, sim and wall time, frames, lockstep stalls and waits."""

    steps: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    frames: int = 0
    lockstep_stalls: int = 0
    lockstep_wait_s: float = 0.0
    #: of lockstep_wait_s, the time spent polling before blocking (CPU, not idle)
    lockstep_spin_s: float = 0.0
    started: bool = False
    start_wait_s: float = 0.0
    #: wall seconds of the flight itself: from the end of the start wait to the end of
    #: the last physics step. It leaves out what follows the last step (in lockstep, the
    #: wait for a companion that has finished, until the run is stopped): nothing is
    #: simulated then. The real-time factor is sim_time_s over this.
    flight_wall_s: float = 0.0
    #: of lockstep_wait_s, the part before the end of the last physics step
    flight_lockstep_wait_s: float = 0.0
    #: CPU seconds this process used from the start (after start_wait_s) to the end
    cpu_s: float = 0.0
    #: --realtime: times the sim fell more than realtime_max_lag_s behind the wall clock
    #: and gave the lag up, and the wall seconds given up in all
    realtime_slips: int = 0
    realtime_slipped_s: float = 0.0
    #: wall seconds held for a restarted companion ([faults] companion_kill_at_s): left
    #: out of flight_wall_s (nothing is simulated meanwhile)
    restart_wait_s: float = 0.0


class Server:
    """Vehicle + shim + links + frame schedule; :meth:`run` is the loop.

    vehicle: built with ``sim.vehicle.factory.make_vehicle(scenario)`` when None.
    frame_sink: None = no camera.
    """

    def __init__(
        self,
        scenario: Scenario,
        options: ServeOptions,
        *,
        vehicle: Vehicle | None = None,
        frame_sink: FrameSink | None = None,
        log: Callable[[str], None] | None = None,
        fault_events: FaultEvents | None = None,
    ):
        self.scenario = scenario
        self.opt = options
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        if vehicle is None:
            from sim.vehicle.factory import make_vehicle

            vehicle = make_vehicle(scenario)
        self.vehicle = vehicle
        self.frame_sink = frame_sink
        signing = SigningConfig(options.signing_key) if options.signing_key else None
        self.offboard = MavUdp(
            f"udpin:{options.bind_host}:{options.offboard_bind_port}",
            source_system=1,
            source_component=px4.MAV_COMP_ID_AUTOPILOT1,
            initial_peer=options.offboard_remote,
            lock_peer=True,
            signing=signing,
        )
        links = {"offboard": self.offboard}
        self.gcs: MavUdp | None = None
        if options.gcs_bind_port is not None:
            self.gcs = MavUdp(
                f"udpin:{options.bind_host}:{options.gcs_bind_port}",
                source_system=1,
                source_component=px4.MAV_COMP_ID_AUTOPILOT1,
                initial_peer=options.gcs_remote,
                lock_peer=True,
                signing=signing,
            )
            links["gcs"] = self.gcs
        self.links = links
        latency = scenario.sim.latency_s if options.latency_s is None else options.latency_s
        self.lockstep_timeout_s = (
            scenario.sim.lockstep_timeout_s
            if options.lockstep_timeout_s is None
            else options.lockstep_timeout_s
        )
        cfg = ShimConfig(
            home=scenario.home,
            mav_type=px4.MAV_TYPES[scenario.mav_type],
            com_of_loss_t_s=options.com_of_loss_t_s,
            loss_action=options.loss_action,
            latency_s=latency,
        )
        self.shim = AutopilotShim(
            self.vehicle, cfg, links, airborne_start=scenario.start.airborne, log=self.log
        )
        self.stats = ServeStats()
        # monotonic s: the flight's start (after the start wait) and its last step's end
        self._flight_start_s = self._last_step_end_s = 0.0
        self.frame_period_s = 1.0 / scenario.camera.rate_hz
        self.dt = 1.0 / self.vehicle.physics_hz
        self._stop = threading.Event()
        self.step_hook: Callable[[VehicleTruth], None] | None = None
        #: called whenever the loop is about to wait (for the companion or the wall
        #: clock): a cheap moment to flush logs
        self.wait_hook: Callable[[], None] | None = None
        self.pipelined = bool(options.lockstep and options.pipeline and latency > 0)
        #: pipelined lockstep: the next frame sent is answered before any physics step.
        #: Set at the start and after a companion restart: the sim starts on the
        #: companion's first packet, and what it sends until its first setpoint (its
        #: link-up commands: SET_MESSAGE_INTERVAL, a heartbeat or TIMESYNC first, as the
        #: wall clock has it) is then all read at that frame's time, not at a later one
        self._answer_first = True
        # ---- injected faults ([faults], sim.flights.faults; sim.flights.fault_inject)
        self.fault_events = fault_events or FaultEvents()
        self.faults = scenario.faults
        if self.faults.telemetry_faults:
            tf = TelemetryFaults(self.faults, scenario.seed, self.fault_events)
            raw_send = self.offboard.send

            def send_faulty(msg) -> bool:
                out = tf.apply(msg, self.shim.now_s)
                return False if out is None else raw_send(out)

            self.offboard.send = send_faulty  # type: ignore[method-assign]
        #: sim-time window in which the companion's packets are dropped
        f = self.faults
        self._outage = (
            (f.offboard_outage_at_s, f.offboard_outage_at_s + f.offboard_outage_s)
            if f.offboard_outage_at_s is not None
            else None
        )
        self._outage_state = "before"
        #: newest setpoint stamp among the dropped packets: lockstep still paces on it, so
        #: a flight with an outage stays deterministic
        self._dropped_sp_stamp_ms = -1
        #: companion kill: (kill time, restart time) sim s; the pid to kill; the hook that
        #: starts it again (fly.py), called when the restart is due
        self._kill = (
            (f.companion_kill_at_s, f.companion_kill_at_s + COMPANION_RESTART_S)
            if f.companion_kill_at_s is not None
            else None
        )
        self._kill_state = "before"
        self.companion_pid: int | None = None
        self.restart_hook: Callable[[], None] | None = None

    # ---- addresses ----------------------------------------------------------------
    def describe(self) -> str:
        """Where to connect, one line per link."""
        ob = self.offboard.local_address
        rem = self.opt.offboard_remote
        mode = "lockstep" if self.opt.lockstep else "real time"
        if self.pipelined:
            mode += f" (pipelined, latency {self.shim.cfg.latency_s:g} s)"
        lines = [
            f"visavoid-sim serve: scenario {self.scenario.name!r} "
            f"({self.scenario.vehicle_model}, {self.scenario.mav_type}), {mode}, "
            f"physics {self.vehicle.physics_hz:g} Hz, start mode {self.shim.mode.name}",
            f"  offboard link: bound {ob[0]}:{ob[1]}, sending to {rem[0]}:{rem[1]} "
            f"(companion: udpin:0.0.0.0:{rem[1]}; MAVSDK: udpin://0.0.0.0:{rem[1]})",
        ]
        if self.gcs is not None:
            g, gr = self.gcs.local_address, self.opt.gcs_remote
            lines.append(
                f"  GCS link: bound {g[0]}:{g[1]}, sending to {gr[0]}:{gr[1]} "
                f"(MAVProxy: --master=udpin:0.0.0.0:{gr[1]})"
            )
        if self.frame_sink is not None:
            lines.append(f"  camera: frames at {self.scenario.camera.rate_hz:g} Hz (sim time)")
        else:
            lines.append("  camera: off")
        return "\n".join(lines)

    def stop(self) -> None:
        """Ask the loop to end (thread- and signal-safe)."""
        self._stop.set()

    # ---- I/O ------------------------------------------------------------------------
    def _fds(self) -> list[MavUdp]:
        return list(self.links.values())

    def service(self) -> int:
        """Handle every pending message on every link; returns how many. In an offboard
        outage ([faults]) the companion's messages are read and dropped."""
        n = 0
        drop = self._outage is not None and self._in_outage()
        for name, link in self.links.items():
            for m in link.poll():
                n += 1
                if drop and name == "offboard":
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                        self._dropped_sp_stamp_ms = max(
                            self._dropped_sp_stamp_ms, int(m.time_boot_ms)
                        )
                    continue
                self.shim.handle(name, m)
        return n

    def _in_outage(self) -> bool:
        a, b = self._outage  # type: ignore[misc]
        now = self.shim.now_s
        inside = a - 1e-9 <= now < b - 1e-9
        if inside and self._outage_state == "before":
            self._outage_state = "in"
            self.fault_events.emit(now, "offboard_outage", f"begins: {b - a:g} s")
        elif not inside and self._outage_state == "in":
            self._outage_state = "after"
            self.fault_events.emit(now, "offboard_outage", "ends")
        return inside

    def _answered_ms(self) -> int:
        """The newest setpoint stamp from the companion, dropped ones included (ms)."""
        return max(self.shim.last_sp_stamp_ms, self._dropped_sp_stamp_ms)

    def _kill_companion(self) -> None:
        """[faults] companion_kill_at_s has come: SIGKILL the companion (at a frame's
        answer, so that what it did before is the same every run)."""
        self._kill_state = "dead"
        now = self.shim.now_s
        if self.companion_pid is not None:
            import os

            try:
                os.kill(self.companion_pid, signal.SIGKILL)
            except OSError:
                pass
        self.fault_events.emit(now, "companion_kill", f"pid {self.companion_pid}")
        self.log(f"t={now:.3f}s companion killed (fault)")

    def _restart_companion(self) -> None:
        """The restart is due: start it again (``restart_hook``, fly.py's) and hold the sim
        until it speaks."""
        self._kill_state = "done"
        now = self.shim.now_s
        self.fault_events.emit(now, "companion_restart", "")
        self.log(f"t={now:.3f}s companion restarting (fault)")
        if self.restart_hook is not None:
            t0 = time.monotonic()
            before = self.offboard.stats.messages_in
            self.restart_hook()
            self._wait_restart(before)
            self.stats.restart_wait_s += time.monotonic() - t0
            # the held sim's telemetry went to the dead companion: the new one gets the
            # vehicle's state now, so that its first frame does not wait out
            # OWNSHIP_WAIT_S for it and the frame after does not race the telemetry
            self.shim.telemetry.send_snapshot("offboard")
        self._answer_first = True  # the new companion's link-up lands before any step

    def _wait_restart(self, messages_before: int) -> None:
        """Hold the sim (heartbeats at 1 Hz of wall time) until the restarted companion
        speaks on the offboard link, or the start timeout."""
        t0 = time.monotonic()
        next_hb = t0
        while not self._stop.is_set() and time.monotonic() - t0 < self.opt.start_timeout_s:
            if self.offboard.stats.messages_in > messages_before:
                return
            if time.monotonic() >= next_hb:
                self.offboard.send(self.shim.heartbeat())
                next_hb = time.monotonic() + START_HEARTBEAT_PERIOD_S
            self._wait_io(0.02)
        self.log("companion restart: no packet from it within the start timeout")

    def _wait_io(self, timeout_s: float) -> None:
        if timeout_s > 0:
            try:
                select.select(self._fds(), [], [], timeout_s)
            except (InterruptedError, ValueError, OSError):
                pass
        self.service()

    # ---- the loop -------------------------------------------------------------------
    def _wait_start(self) -> None:
        t0 = time.monotonic()
        next_hb = t0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.offboard.stats.messages_in > 0:
                self.stats.started = True
                break
            if now - t0 > self.opt.start_timeout_s:
                self.log(
                    f"lockstep: no MAVLink packet on the offboard link after "
                    f"{self.opt.start_timeout_s:g} s; starting anyway"
                )
                break
            if now >= next_hb:
                for link in self.links.values():
                    link.send(self.shim.heartbeat())
                next_hb = now + START_HEARTBEAT_PERIOD_S
            self._wait_io(min(0.05, max(0.0, next_hb - time.monotonic())))
        self.stats.start_wait_s = time.monotonic() - t0

    def _sent_to_dead(self, frame_usec: int) -> bool:
        """Was the frame captured at ``frame_usec`` (µs) sent to a killed companion, before
        its restart time (so nobody answers it)?"""
        kill = self._kill
        return kill is not None and self._kill_state != "before" and frame_usec / US_PER_S < kill[1]

    def _lockstep_wait(self, frame_usec: int) -> None:
        need_ms = frame_usec // US_PER_MS
        kill = self._kill
        if self._sent_to_dead(frame_usec):
            self.service()  # a frame sent to a dead companion: nobody answers it
            return
        if self.wait_hook is not None:
            self.wait_hook()
        t0 = time.monotonic()
        deadline = t0 + self.lockstep_timeout_s
        self.service()
        if self.opt.lockstep_spin_s > 0 and self._answered_ms() < need_ms:
            # poll before blocking: the answer is usually a fraction of a millisecond away
            spin_end = t0 + self.opt.lockstep_spin_s
            now = t0
            while self._answered_ms() < need_ms and now < spin_end:
                self.service()
                now = time.monotonic()
            self.stats.lockstep_spin_s += now - t0
        while self._answered_ms() < need_ms and not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.lockstep_stalls += 1
                self.log(
                    f"lockstep stall #{self.stats.lockstep_stalls}: no setpoint with "
                    f"time_boot_ms >= {need_ms} within {self.lockstep_timeout_s:g} s "
                    f"(newest {self._answered_ms()})"
                )
                break
            self._wait_io(min(left, 0.05))
        self.stats.lockstep_wait_s += time.monotonic() - t0
        if kill is not None and self._kill_state == "before" and self.shim.now_s + 1e-9 >= kill[0]:
            self._kill_companion()

    def _restart_if_due(self) -> None:
        """Restart the killed companion once its restart time is reached. The loops call
        this before they capture the frame of the current sim time: a frame sent to the
        dead companion is never answered, so the frame at the restart time must go to the
        new one (else the sim would wait out lockstep_timeout_s for it, a stall)."""
        if self._kill_state == "dead" and self.shim.now_s + 1e-9 >= self._kill[1]:  # type: ignore[index]
            self._restart_companion()

    def _step(self) -> VehicleTruth:
        self._restart_if_due()  # a step between frames may reach it first
        self.shim.before_step()
        truth = self.vehicle.step()
        self.shim.after_step(truth)
        if self.step_hook is not None:
            self.step_hook(truth)
        self.stats.steps += 1
        self._last_step_end_s = time.monotonic()
        self.stats.flight_lockstep_wait_s = self.stats.lockstep_wait_s
        return truth

    def run(self) -> ServeStats:
        """Serve until stopped (or duration_s of sim time); returns the stats."""
        wall_start = time.monotonic()
        truth = self.vehicle.truth()
        t_start = truth.time_s
        self.shim.after_step(truth)  # t = 0 streams (heartbeat first)
        if self.opt.lockstep:
            self._wait_start()
        else:
            self.stats.started = True
        cpu0 = time.process_time()
        self._flight_start_s = self._last_step_end_s = time.monotonic()
        if self.pipelined:
            try:
                self._run_pipelined(truth, t_start)
            finally:
                self._finish_stats(wall_start, cpu0)
            return self.stats
        next_frame_s = t_start
        seq = 0
        wall0 = time.monotonic()
        speed = self.opt.speed
        eps = 1e-6
        try:
            # lockstep: a stop (SIGTERM, Ctrl-C) takes effect at the next frame time, after
            # that frame is sent (see _run_pipelined): where the flight ends is then the
            # frame schedule's, not the moment the signal came
            while self.opt.lockstep or not self._stop.is_set():
                self.service()
                if self.frame_sink is not None or self.opt.lockstep:
                    if truth.time_s + eps >= next_frame_s:
                        self._restart_if_due()
                        usec = round(truth.time_s * US_PER_S)
                        fate = self._fate(seq, usec)  # strict loop: a delay is not modelled
                        if self.frame_sink is not None and fate is not None:
                            self.frame_sink.on_frame(seq, usec, truth)
                        self.stats.frames += 1
                        seq += 1
                        next_frame_s = t_start + seq * self.frame_period_s
                        if self.opt.lockstep and fate is not None:
                            self._lockstep_wait(usec)  # at once if stopped
                        if self._stop.is_set():
                            break
                truth = self._step()
                self.stats.sim_time_s = truth.time_s - t_start
                if self.opt.duration_s is not None and self.stats.sim_time_s >= (
                    self.opt.duration_s - eps
                ):
                    break
                if not self.opt.lockstep:
                    target = wall0 + self.stats.sim_time_s / speed
                    lag = time.monotonic() - target
                    if lag > self.opt.realtime_max_lag_s:
                        # behind (the host stalled us): slip, do not sprint to catch up
                        wall0 += lag
                        target += lag
                        self.stats.realtime_slips += 1
                        self.stats.realtime_slipped_s += lag
                    if self.wait_hook is not None and target > time.monotonic():
                        self.wait_hook()
                    while not self._stop.is_set():
                        left = target - time.monotonic()
                        if left <= 0:
                            break
                        self._wait_io(left)
        finally:
            self._finish_stats(wall_start, cpu0)
        return self.stats

    def _finish_stats(self, wall_start: float, cpu0: float) -> None:
        self.stats.wall_s = time.monotonic() - wall_start
        self.stats.flight_wall_s = (
            self._last_step_end_s - self._flight_start_s - self.stats.restart_wait_s
        )
        self.stats.cpu_s = time.process_time() - cpu0

    def _fate(self, seq: int, usec: int) -> float | None:
        """Frame ``seq``'s fate under the camera faults: None dropped, else its extra
        delivery delay (sim s)."""
        fate = getattr(self.frame_sink, "fate", None)
        return 0.0 if fate is None else fate(seq, usec)

    def _run_pipelined(self, truth: VehicleTruth, t_start: float) -> None:
        """Lockstep with latency L > 0 (module doc). Invariants: at most one frame is
        sent and unanswered (``pending``); rendered frames wait in ``queue`` for their
        delivery time (capture time + the camera fault's extra delay, 0 without one) and
        for the pending frame's answer; no step begins at or past ``floor_ms(t_k) + L``
        while frame k is unanswered (no setpoint stamped >= t_k could be due by then: each
        takes effect at min(stamp, t_k) + L >= floor_ms(t_k) + L); the links are read only
        while blocked, so every message is handled at a sim time the frame schedule fixes.
        A frame delivered after a newer one (out of order, by its delay) is sent but not
        waited for: the companion drops it. A dropped frame is neither rendered nor sent.

        A stop (SIGTERM from ``fly`` when the companion has ended, Ctrl-C) takes effect at
        the next blocking point, or at a frame time with nothing sent and unanswered: the
        sim cannot pass the blocking point of a frame nobody answers, so a flight whose
        companion has ended stops at the same step however late the signal comes (its
        truth.csv and camera_truth.csv end on the same row, warm or cold, loaded or not)."""
        sink = self.frame_sink
        latency = self.shim.cfg.latency_s
        eps = 1e-6
        seq = 0
        next_frame_s = t_start
        # the sent, unanswered frame: (capture time µs, its exact sim time s)
        pending: tuple[int, float] | None = None
        # rendered, not yet sent: (delivery sim time s, capture µs, capture sim time, send)
        queue: list[tuple[float, int, float, Callable[[], None]]] = []
        newest_sent_usec = -1

        def frame_sender(seq: int, usec: int, tr: VehicleTruth):
            if sink is None:
                return lambda: None
            prepare = getattr(sink, "prepare", None)
            if prepare is None:  # a sink without the split renders when it sends
                return lambda: sink.on_frame(seq, usec, tr)
            data = prepare(seq, usec, tr)
            return lambda: sink.send_prepared(data)

        def deliver(now_s: float) -> None:
            nonlocal pending, newest_sent_usec
            while pending is None and queue and queue[0][0] <= now_s + eps:
                _, usec, t_cap, send = queue.pop(0)
                send()
                if usec > newest_sent_usec:
                    newest_sent_usec = usec
                    pending = (usec, t_cap)

        while True:
            if truth.time_s + eps >= next_frame_s:
                if self._stop.is_set() and pending is None and not queue:
                    return  # nothing outstanding to stop at (frames dropped): stop here
                self._restart_if_due()
                usec = round(truth.time_s * US_PER_S)
                delay = self._fate(seq, usec)
                if delay is not None:
                    queue.append((truth.time_s + delay, usec, truth.time_s,
                                  frame_sender(seq, usec, truth)))  # fmt: skip
                    queue.sort(key=lambda q: (q[0], q[1]))
                self.stats.frames += 1
                seq += 1
                next_frame_s = t_start + seq * self.frame_period_s
            deliver(truth.time_s)
            # block: before a second frame would be outstanding, or before a step that
            # could need the unanswered frame's setpoint
            while pending is not None and (
                self._answer_first
                or (queue and queue[0][0] <= truth.time_s + eps)
                or truth.time_s + eps >= (pending[0] // US_PER_MS) / MS_PER_S + latency
            ):
                # the clamp strict lockstep applies (it reads the answer at the frame's
                # time): exactly the frame's sim time, not its rounded µs stamp
                self.shim.stamp_ceiling_s = pending[1]
                try:
                    self._lockstep_wait(pending[0])
                finally:
                    self.shim.stamp_ceiling_s = None
                if not self._sent_to_dead(pending[0]):
                    self._answer_first = False
                pending = None
                if self._stop.is_set():
                    return
                deliver(truth.time_s)
            truth = self._step()
            self.stats.sim_time_s = truth.time_s - t_start
            if self.opt.duration_s is not None and self.stats.sim_time_s >= (
                self.opt.duration_s - eps
            ):
                return

    def close(self) -> None:
        """Close links and the frame sink."""
        for link in self.links.values():
            link.close()
        if self.frame_sink is not None:
            self.frame_sink.close()

    def summary(self) -> str:
        """One-paragraph account of the run (counters of shim, links, lockstep)."""
        c, s = self.shim.counters, self.stats
        rtf = s.sim_time_s / s.flight_wall_s if s.flight_wall_s > 0 else math.nan
        link_txt = "; ".join(
            f"{n}: in {lk.stats.messages_in} msgs/{lk.stats.datagrams_in} datagrams, "
            f"bad {lk.stats.bad_data}, unsigned rejected {lk.stats.unsigned_rejected}, "
            f"bad signature {lk.stats.bad_signature}, out {lk.stats.messages_out}, "
            f"datagrams dropped {lk.stats.datagrams_dropped} (over budget "
            f"{lk.stats.over_budget}, truncated {lk.stats.truncated}, unknown "
            f"{lk.stats.unknown}), polls over budget {lk.stats.poll_budget_hits}"
            for n, lk in self.links.items()
        )
        return (
            f"serve done: sim {s.sim_time_s:.2f} s in {s.flight_wall_s:.2f} s of flight "
            f"(x{rtf:.2f}; {s.wall_s:.2f} s wall in all), {s.steps} steps, {s.frames} frames, "
            f"{s.lockstep_stalls} lockstep stalls; setpoints accepted {c.setpoints_accepted}, "
            f"rejected {c.setpoints_rejected}, wrong target {c.setpoints_wrong_target}; "
            f"commands {c.commands}; offboard losses {c.offboard_losses}; {link_txt}"
        )


def _host_port(s: str) -> tuple[str, int]:
    try:
        return parse_host_port(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _port(s: str) -> int:
    if not s.isdigit() or not 0 <= int(s) <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {s!r}")
    return int(s)


def parse_home(s: str) -> HomePoint:
    """``LAT,LON,ALT`` (deg, deg, m AMSL) -> the home point (argparse type)."""
    try:
        lat, lon, alt = (float(x) for x in s.split(","))
        return check_home(HomePoint(lat, lon, alt))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--home LAT,LON,ALT: {e} (got {s!r})") from None


def build_parser() -> argparse.ArgumentParser:
    """The ``serve`` command line."""
    ap = argparse.ArgumentParser(
        prog="visavoid-sim serve",
        description="Run a scenario's vehicle and the PX4-style autopilot shim (MAVLink 2/UDP).",
    )
    ap.add_argument("scenario", help="built-in name (e.g. paper) or a .toml path")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--realtime", action="store_true", help="pace to the wall clock")
    g.add_argument("--lockstep", action="store_true", help="wait for the companion per frame")
    ap.add_argument("--bind-host", default="127.0.0.1", help="address the links bind to")
    ap.add_argument("--offboard-port", type=_port, default=14580, help="offboard bind port")
    ap.add_argument(
        "--offboard-to",
        type=_host_port,
        default=("127.0.0.1", 14540),
        help="where the offboard link sends until a client speaks (HOST:PORT)",
    )
    ap.add_argument("--gcs-port", type=_port, default=18570, help="GCS bind port")
    ap.add_argument("--gcs-to", type=_host_port, default=("127.0.0.1", 14550), help="GCS target")
    ap.add_argument("--no-gcs", action="store_true", help="no GCS link")
    ap.add_argument(
        "--camera-to", type=_host_port, default=("127.0.0.1", 5600), help="frame stream target"
    )
    ap.add_argument("--no-camera", action="store_true", help="do not render or send frames")
    ap.add_argument("--latency-s", type=float, help="setpoint latency, sim s (default: scenario)")
    ap.add_argument("--lockstep-timeout-s", type=float, help="wall s per frame before a stall")
    ap.add_argument("--start-timeout-s", type=float, default=60.0, help="lockstep start wait")
    ap.add_argument("--duration-s", type=float, help="stop after this sim time (default: never)")
    ap.add_argument("--com-of-loss-t", type=float, default=1.0, help="offboard loss timeout, s")
    ap.add_argument("--loss-action", choices=sorted(LOSS_ACTIONS), default="hold")
    ap.add_argument("--signing-key", help="file with a MAVLink 2 signing key (64 hex digits)")
    ap.add_argument("--vehicle-model", choices=("jsbsim", "point_mass"), help="override model")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time factor (--realtime)")
    ap.add_argument(
        "--home",
        type=parse_home,
        help="home LAT,LON,ALT (deg, deg, m AMSL) instead of the scenario's "
        "(a scenario without [home] starts at PX4 SITL's, 47.397742,8.545594,488)",
    )
    ap.add_argument(
        "--lockstep-spin-ms",
        type=float,
        default=LOCKSTEP_SPIN_S * MS_PER_S,
        help="lockstep: poll for the awaited setpoint this long before blocking "
        f"(default {LOCKSTEP_SPIN_S * MS_PER_S:g}; 0 blocks at once)",
    )
    ap.add_argument(
        "--no-pipeline",
        action="store_true",
        help="lockstep: wait at every frame even with a latency (no running ahead)",
    )
    return ap


def options_from_args(args: argparse.Namespace, scenario: Scenario) -> ServeOptions:
    """argparse result -> ServeOptions (lockstep default: the scenario's sim.lockstep)."""
    lockstep = scenario.sim.lockstep if not (args.realtime or args.lockstep) else args.lockstep
    for name in ("latency_s", "lockstep_timeout_s", "duration_s", "lockstep_spin_ms"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    for name in ("com_of_loss_t", "start_timeout_s", "speed"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    return ServeOptions(
        lockstep=lockstep,
        bind_host=args.bind_host,
        offboard_bind_port=args.offboard_port,
        offboard_remote=args.offboard_to,
        gcs_bind_port=None if args.no_gcs else args.gcs_port,
        gcs_remote=args.gcs_to,
        latency_s=args.latency_s,
        lockstep_timeout_s=args.lockstep_timeout_s,
        start_timeout_s=args.start_timeout_s,
        duration_s=args.duration_s,
        com_of_loss_t_s=args.com_of_loss_t,
        loss_action=args.loss_action,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
        speed=args.speed,
        pipeline=not args.no_pipeline,
        lockstep_spin_s=args.lockstep_spin_ms / MS_PER_S,
    )


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim serve``; returns the exit code (0 after a clean stop)."""
    args = build_parser().parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        if args.vehicle_model:
            scenario = dataclasses.replace(scenario, vehicle_model=args.vehicle_model)
        if args.home is not None:
            scenario = dataclasses.replace(scenario, home=args.home)
        opts = options_from_args(args, scenario)
    except (ScenarioError, ValueError) as e:
        print(f"visavoid-sim serve: {e}", file=sys.stderr)
        return 2
    sink = None
    if not args.no_camera:
        sink = CameraFrameSink(scenario, args.camera_to, np.random.default_rng(scenario.seed))
    try:
        server = Server(scenario, opts, frame_sink=sink)
    except OSError as e:
        print(f"visavoid-sim serve: cannot bind: {e}", file=sys.stderr)
        if sink is not None:
            sink.close()
        return 1
    print(server.describe(), flush=True)
    if sink is not None:
        print(f"  camera frames to {args.camera_to[0]}:{args.camera_to[1]}", flush=True)

    def on_signal(signum, _frame):
        server.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        server.run()
    except Exception as e:  # e.g. the FDM diverged: say so, close cleanly, exit 1
        print(f"visavoid-sim serve: stopped: {type(e).__name__}: {e}", file=sys.stderr)
        rc = 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        server.close()
    print(server.summary(), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
