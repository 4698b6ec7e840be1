"""``visavoid run``: the companion-computer process.

    visavoid run --mavlink udpin:0.0.0.0:14540 --camera sim:0.0.0.0:5600 \\
                 --calibration CAL.yaml --mission MISSION.toml [--log DIR]

It connects to a PX4-style autopilot over MAVLink (waits for heartbeat and
position, time-syncs), keeps a short own-ship history, and for every camera
frame: interpolates the own-ship state at the frame's capture time, detects
the obstacles in the image, runs the :class:`~visavoid.core.avoider.Avoider`, and
sends one SET_POSITION_TARGET_LOCAL_NED (velocity + acceleration feed-forward)
stamped ``time_boot_ms`` = the frame's capture time on the vehicle clock.
Between frames the newest setpoint is repeated at ``KEEPALIVE_HZ`` (with its
original stamp), the proof of life PX4's offboard mode needs.

Mission lifecycle: stream setpoints, arm if the mission asks, switch to
OFFBOARD (retried, also after TEMPORARILY_REJECTED), fly each waypoint in
turn — avoiding legs with the avoider's guidance at the cruise speed along the
leg, facing it (a_x = 0 as in the paper, in the leg's frame F_L; ramped up at the
gentle acceleration when the leg begins from a hover), transit legs (the take-off
from the ground) on a straight line from rest to rest, the last leg decelerating to
a stop at its waypoint — then hand back to the autopilot's Hold (AUTO.LOITER) and
exit 0. The phases, legs and profiles are :mod:`visavoid.companion.mission_runner` (a state
machine, pure logic); this module is the loop, the link and the log around it.
The companion knows of obstacles only what its camera shows.

Guidance to setpoint: the avoider runs in the current leg's frame
(:mod:`visavoid.core.legs`); the runner integrates its acceleration into a velocity
reference (the along-track part fixed at the cruise speed) and converts both to NED,
and :mod:`visavoid.companion.setpoints` builds the SET_POSITION_TARGET_LOCAL_NED (velocity,
acceleration feed-forward and the leg's heading as yaw): the autopilot's velocity
loop removes drag and disturbances, the feed-forward gives the response (DESIGN.md).

Own-ship acceleration for the EKF prediction: differenced velocity from
LOCAL_POSITION_NED (see :mod:`visavoid.companion.ownship`).

Determinism (lockstep regression flights): nothing that shapes a setpoint
depends on wall-clock time. Mode commands are issued on frame events, before
that frame's setpoint, so the simulator meets them at the same simulated
instant every run; before a frame is processed the companion waits (at most
``OWNSHIP_WAIT_S``) for the own-ship stream to reach its capture time and then
uses only samples of earlier physics steps (``OwnShipHistory.at(strict=True)``),
so how the two sockets' datagrams interleave does not matter. Wall clock is used
only for link-loss detection, heartbeats, keep-alive repeats and latency figures.
Tracks born in the same frame are created largest blob first (they take the
mission's range guesses in that order).

Link loss (no MAVLink message for ``LINK_TIMEOUT_S``): stop commanding, forget
the own-ship history, wait for the vehicle again and re-engage. If the
vehicle leaves OFFBOARD while the link is up (pilot or failsafe), the
companion respects it: it stops commanding and exits with code 3 — unless it was
the autopilot's offboard-loss failsafe (the heartbeat's system_status CRITICAL) and
the mission says ``on_offboard_loss = "reengage"``: then it waits as before OFFBOARD
(streaming what it would fly from the vehicle's state) and asks for OFFBOARD again. SIGINT or
SIGTERM: request Hold, stop, close the log, exit 0.

Layout: this module is the loop (:class:`Companion`: its state and :meth:`Companion.run`);
its parts are mixins in :mod:`visavoid.companion.intake` (MAVLink in, link health, the
own-ship wait), :mod:`visavoid.companion.frame_step` (one frame: accept, measure, step),
:mod:`visavoid.companion.commanding` (setpoints, keep-alive, mode commands), with
:mod:`visavoid.companion.framelog` (the log rows), :mod:`visavoid.companion.params` (the
constants) and :mod:`visavoid.companion.entry` (the command line, ``main``).
"""

from __future__ import annotations

import math
import select
import time
from pathlib import Path

from mavlink_bridge import px4
from mavlink_bridge.link import MavUdp, TimesyncEstimator, heartbeat_msg
from mavlink_bridge.messages import Heartbeat, PositionTarget
from visavoid.companion.commanding import Commanding
from visavoid.companion.entry import build_parser, main, make_avoider, warm_up
from visavoid.companion.frame_step import FrameStep
from visavoid.companion.framelog import log_step
from visavoid.companion.intake import LinkIntake, _counts_text
from visavoid.companion.mission import Mission
from visavoid.companion.mission_runner import MissionRunner, Phase
from visavoid.companion.ownship import OwnShipHistory
from visavoid.companion.params import (
    CLOCK_AHEAD_MAX_S,
    DROPS_LOG_S,
    EXIT_ERROR,
    EXIT_OK,
    EXIT_PILOT,
    EXIT_USAGE,
    FRAME_MAX_AGE_S,
    FRAME_REFUSALS,
    HEARTBEAT_HZ,
    KEEPALIVE_HZ,
    LINK_TIMEOUT_S,
    MS_PER_S,
    NS_PER_S,
    OFFBOARD_AFTER_FRAMES,
    OFFBOARD_RETRY_FRAMES,
    OWNSHIP_WAIT_GAP_S,
    OWNSHIP_WAIT_S,
    SIGNING_ERROR_S,
    TIMESYNC_HZ,
    UNUSED_STREAMS,
)
from visavoid.core.legs import LegFrame

__all__ = [
    "CLOCK_AHEAD_MAX_S",
    "DROPS_LOG_S",
    "EXIT_ERROR",
    "EXIT_OK",
    "EXIT_PILOT",
    "EXIT_USAGE",
    "FRAME_MAX_AGE_S",
    "FRAME_REFUSALS",
    "HEARTBEAT_HZ",
    "KEEPALIVE_HZ",
    "LINK_TIMEOUT_S",
    "MS_PER_S",
    "NS_PER_S",
    "OFFBOARD_AFTER_FRAMES",
    "OFFBOARD_RETRY_FRAMES",
    "OWNSHIP_WAIT_GAP_S",
    "OWNSHIP_WAIT_S",
    "SIGNING_ERROR_S",
    "TIMESYNC_HZ",
    "UNUSED_STREAMS",
    "Companion",
    "build_parser",
    "log_step",
    "main",
    "make_avoider",
    "warm_up",
]


class Companion(LinkIntake, FrameStep, Commanding):
    """The companion's loop; see the module docstring.

    link: a MavUdp to the autopilot. source: a frame source with ``fileno()`` and
    ``poll() -> list[Frame]`` (non-blocking). camera: CameraModel. detect: image -> list
    of detections with u_px, v_px, sigma_px. log: CompanionLog or None.
    """

    def __init__(self, mission: Mission, link: MavUdp, source, camera, detect, avoider, log):
        self.m = mission
        self.link = link
        self.source = source
        self.camera = camera
        self.detect = detect
        self.avoider = avoider
        self.log = log
        self.history = OwnShipHistory()
        self.timesync = TimesyncEstimator()
        self.stop_requested = False
        # vehicle state
        self.hb: Heartbeat | None = None
        self.last_rx_wall = -math.inf
        self.link_up = False
        self.vehicle_time_s = -math.inf
        self.was_offboard = False
        # mission state: the phases, legs and profiles (visavoid.companion.mission_runner)
        self.runner = MissionRunner(mission, emit=self._event, on_new_frame=self._on_new_frame)
        self.frames_streamed = 0
        self.frames_since_request = 10**9
        self.offboard_pending = False
        self.arm_sent = False
        self.hold_sent_frame: int | None = None
        self.last_sp: PositionTarget | None = None
        self.last_sp_wall = -math.inf
        self.last_frame_wall = -math.inf
        self.streaming = False
        self.exit_code: int | None = None
        self.latencies_ms: list[float] = []
        self.frames_processed = 0
        self.frames_skipped = 0
        #: frames processed with an own-ship state older than their capture time (the
        #: stream had not reached it within the wait)
        self.ownship_late = 0
        self._ownship_was_late = False
        #: the source's frames are stamped by the companion's clock mapped to the
        #: vehicle's (a live camera, a video file), not by the vehicle (the sim stream)
        self.stamps_by_companion = bool(getattr(source, "stamps_by_companion", False))
        #: such frames dropped because TIMESYNC had no clock offset yet
        self.frames_unsynced = 0
        self.dropped_measurements = 0
        #: frames whose detections were not used: the attitude stream's noise not yet known
        self.frames_attitude_unsettled = 0
        #: times the offboard-loss failsafe was answered by re-engaging (mission says so)
        self.reengagements = 0
        #: frames refused: captured before the newest one processed, or older than
        #: FRAME_MAX_AGE_S behind the vehicle clock when they arrived
        self.frames_out_of_order = 0
        self.frames_too_late = 0
        self._newest_frame_s = -math.inf
        self.decode_ms = math.nan
        # drop counts last written to the events log, and when (wall s)
        self._drops_logged: tuple[dict, dict] | None = None
        self._drops_log_wall = -math.inf
        self._signing_bad_since: float | None = None
        self.signing_error: str | None = None
        #: the tracks' checkpoint file (``--state``, :mod:`visavoid.companion.checkpoint`),
        #: None: none kept; its mission digest, and the vehicle time of the last write
        self.state_path: Path | None = None
        self.state_digest = ""
        self._state_written_s = -math.inf

    @property
    def phase(self) -> Phase:
        """The mission phase (:class:`~visavoid.companion.mission_runner.Phase`)."""
        return self.runner.phase

    def _on_new_frame(self, old: LegFrame | None, new: LegFrame) -> None:
        """The runner moved to a new leg frame: the avoider's tracks follow it, and the log
        records the frame (legs.csv)."""
        if old is not None:
            self.avoider.rotate_frame(new.R_NL.T @ old.R_NL)
        if self.log is not None:
            self.log.leg(self.vehicle_time_s, self.runner.leg, new)

    # ------------------------------------------------------------------ helpers
    def _event(self, kind: str, text: str = "") -> None:
        if self.log is not None:
            self.log.event(
                self.vehicle_time_s if math.isfinite(self.vehicle_time_s) else math.nan, kind, text
            )

    # ------------------------------------------------------------------ loop
    def run(self, max_wall_s: float | None = None) -> int:
        """Run until the mission ends, the pilot takes over or a stop is requested."""
        t_start = time.monotonic()
        next_hb = next_ts = 0.0
        # Wake on camera frames (and timers) only; MAVLink is drained at every wake-up
        # (<= 50 ms apart) and before each frame. Waking for each of the ~400 telemetry
        # datagrams a second cost the lockstep flight a context switch per datagram.
        # Until the link is up (no frames yet) the MAVLink socket wakes us too.
        src_fd = self.source.fileno()
        self._event("start", f"mission {self.m.name}")
        while self.exit_code is None and not self.stop_requested:
            now = time.monotonic()
            if max_wall_s is not None and now - t_start > max_wall_s:
                self._event("timeout", "max wall time")
                self.exit_code = EXIT_ERROR
                break
            if now >= next_hb:
                self.link.send(
                    heartbeat_msg(
                        px4.MAV_TYPE_ONBOARD_CONTROLLER,
                        px4.MAV_AUTOPILOT_INVALID,
                        0,
                        0,
                        px4.MAV_STATE_ACTIVE,
                    )
                )
                next_hb = now + 1.0 / HEARTBEAT_HZ
            if now >= next_ts and self.link.peer is not None:
                self.link.send(self.timesync.request(time.monotonic_ns()))
                next_ts = now + 1.0 / TIMESYNC_HZ
            self.keepalive()
            now = time.monotonic()
            # timers that cannot fire (no peer to time-sync with yet) must not wake us
            ts_due = next_ts if self.link.peer is not None else math.inf
            wait = min(next_hb, ts_due, self.keepalive_due(now)) - now
            try:
                fds = [src_fd] if src_fd is not None and self.link_up else [self.link.fileno()]
                if src_fd is not None and src_fd not in fds:
                    fds.append(src_fd)
                ready, _, _ = select.select(fds, [], [], min(max(wait, 0.0), 0.05))
            except InterruptedError:
                continue
            self.handle_messages(self.link.poll())
            self.check_link()
            self.check_signing()
            self.log_drops()
            if src_fd is None or src_fd in ready:
                received = time.perf_counter()
                frames = self.source.poll()
                self.decode_ms = (time.perf_counter() - received) * MS_PER_S
                if frames and self.stamps_by_companion and self.timesync.offset_ns is None:
                    # stamped on our own clock: meaningless on the vehicle's until TIMESYNC
                    # maps one to the other (a frame stamped 4 h ahead, the host's uptime,
                    # would set the clock of every later step)
                    self.frames_unsynced += len(frames)
                elif frames and self._stamped_ahead(max(f.time_s for f in frames)):
                    self.frames_unsynced += len(frames)  # grabbed before the sync
                elif frames:
                    self.frames_skipped += len(frames) - 1
                    fr = max(frames, key=lambda f: f.time_s)  # the newest view
                    self._await_ownship(fr.time_s)
                    self.check_link()
                    fr.received_perf_s = received
                    if self.accept_frame(fr):
                        self.process_frame(fr)
                    # drain what the vehicle sent meanwhile (the physics steps after our
                    # setpoint) now, off the next frame's latency path
                    self.handle_messages(self.link.poll())
        if self.stop_requested and self.link_up and self.was_offboard and self.phase != Phase.DONE:
            self._set_mode(px4.AUTO_LOITER)
            self._event("stop", "signal: requested Hold and stopped commanding")
        skipped = self.frames_skipped + getattr(self.source, "dropped", 0)
        self.log_drops(force=True)
        cam = self.camera_drops()
        self._event(
            "exit",
            f"code {self.exit_code if self.exit_code is not None else 0}; "
            f"{self.frames_processed} frames processed, {skipped} skipped for newer ones; "
            f"camera frames dropped: {_counts_text(cam, nonzero=True)}; "
            f"MAVLink datagrams dropped: {_counts_text(self.link.stats.drops(), nonzero=True)}; "
            f"own-ship state late for {self.ownship_late} frames"
            + (f"; {self.frames_unsynced} before the clock sync" if self.frames_unsynced else "")
            + (
                f"; detections of {self.frames_attitude_unsettled} not used before the attitude "
                "noise was known"
                if self.frames_attitude_unsettled
                else ""
            ),
        )
        return self.exit_code if self.exit_code is not None else EXIT_OK
