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
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import (
    ConnectionStringError,
    MavUdp,
    SigningConfig,
    SigningKeyError,
    TimesyncEstimator,
    VehicleLock,
    heartbeat_msg,
    load_signing_key,
    parse_host_port,
    timesync_reply,
)
from mavlink_bridge.messages import (
    AttitudeQuaternion,
    CommandAck,
    Heartbeat,
    LocalPositionNed,
    PositionTarget,
    StatusText,
    decode_state,
    encode_setpoint,
)
from mavlink_bridge.rotations import R_to_euler, euler_to_R
from visavoid.companion.complog import GUIDANCE_MODES, PHASES, CompanionLog
from visavoid.companion.mission import Mission, MissionError, load_mission
from visavoid.companion.mission_runner import COMMANDED_PHASES, MissionRunner, Phase
from visavoid.companion.ownship import STRICT_GUARD_S, OwnShipHistory, StaleOwnShipError
from visavoid.companion.setpoints import GuidanceCommand, position_target
from visavoid.core.legs import LegFrame
from visavoid.core.types import InputError
from visavoid.vision.sources import Frame, StreamAdapter, open_source

KEEPALIVE_HZ = 20.0
#: ATTITUDE, GLOBAL_POSITION_INT, POSITION_TARGET_LOCAL_NED, HIGHRES_IMU, ODOMETRY: the
#: companion reads LOCAL_POSITION_NED and ATTITUDE_QUATERNION (and the control messages)
UNUSED_STREAMS = (30, 33, 85, 105, 331)
HEARTBEAT_HZ = 1.0
TIMESYNC_HZ = 1.0
LINK_TIMEOUT_S = 3.0
#: a frame older than this (s) behind the vehicle clock when it arrives is not flown on
FRAME_MAX_AGE_S = 0.25
#: the reasons the companion refuses a frame it received, beside the stream's own
#: (mavlink_bridge.framestream.DROP_REASONS), as camera_drops() counts them
FRAME_REFUSALS = ("frames_out_of_order", "frames_too_late", "frames_unsynced")
#: longest wait (wall s) for the own-ship stream to reach a frame's capture time. It
#: ends as soon as the sample is in (well under a millisecond when the stream flows); on
#: a machine starved of CPU the vehicle's telemetry can trail its camera frame by tens of
#: ms, and a frame processed with an older own-ship state makes a lockstep flight's
#: figures depend on the machine's load (seen: 109.49 vs 109.75 ft on the paper's first
#: sphere, a flight on a worker pinned to one core).
OWNSHIP_WAIT_S = 0.5
#: a frame the companion stamps itself that is this far (s) ahead of the newest own-ship
#: sample was stamped before TIMESYNC mapped the clocks (the host's clock, hours ahead)
CLOCK_AHEAD_MAX_S = 1.0
#: after a wait that ran out (the stream stopped: a link gap), the following frames wait
#: only this long, until a sample is in time again, so a gap costs one long wait
OWNSHIP_WAIT_GAP_S = 0.05
#: frames of setpoint stream before the first OFFBOARD request, and between retries
OFFBOARD_AFTER_FRAMES = 2
OFFBOARD_RETRY_FRAMES = 15
#: drop counts (camera stream, MAVLink link) go to the events log at most this often (wall s)
DROPS_LOG_S = 1.0
#: signed packets failing (or unsigned ones) with none accepted for this long (wall s): an
#: error naming the cause
SIGNING_ERROR_S = 2.0
MS_PER_S = 1000.0
NS_PER_S = 1e9
EXIT_OK, EXIT_USAGE, EXIT_ERROR, EXIT_PILOT = 0, 2, 1, 3


@dataclass(frozen=True)
class _Det:
    u_px: float
    v_px: float
    sigma_px: float
    area_px: float = math.nan


def make_avoider(mission: Mission, camera):
    """The mission's avoidance parameters -> an :class:`~visavoid.core.avoider.Avoider`."""
    from visavoid.core.avoider import Avoider, AvoiderConfig

    p = mission.avoidance
    cfg = AvoiderConfig(
        d_m=p.d_m,
        margin_m=p.margin_m,
        T_s=p.time_to_go_threshold_s,
        ztest_threshold=p.ztest_threshold,
        r0_guess_m=tuple(p.r0_m),
        sigma_r_m=p.sigma_r_m,
        sigma_px=p.sigma_px,
        sigma_X=p.sigma_process_m,
        accel_limit_m_s2=p.accel_limit_m_s2,
        assignment=p.assignment,
        aim_search=p.aim_search,
        motion_model=p.obstacle_motion,
        sigma_v_m_s=p.obstacle_speed_sigma_m_s,
        sigma_accel_m_s=p.obstacle_accel_sigma_m_s,
        climb_rate_max_m_s=mission.climb_rate_max_m_s,
        descent_rate_max_m_s=mission.descent_rate_max_m_s,
    )
    return Avoider(cfg, camera)


# frames.csv keys of the 3-vectors (complog.FRAME_COLUMNS), F_L north, east, down
_POS_KEYS = ("pos_n_m", "pos_e_m", "pos_d_m")
_VEL_KEYS = ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")
_ACC_KEYS = ("acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2")
_VREF_KEYS = ("vref_n_m_s", "vref_e_m_s", "vref_d_m_s")
_ACMD_KEYS = ("acmd_n_m_s2", "acmd_e_m_s2", "acmd_d_m_s2")
# the own-ship position in the current leg frame F_L: along, right of, below the leg
_LEG_KEYS = ("leg_x_m", "leg_y_m", "leg_z_m")


def _put3(row: dict, keys: tuple[str, str, str], v) -> None:
    """row[keys[i]] = float(v[i]) for a 3-vector v (one conversion for the three)."""
    row.update(zip(keys, np.asarray(v, dtype=float).tolist(), strict=True))


class Companion:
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

    def _send_command(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.link.send(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p))

    def _set_mode(self, mode: px4.Px4Mode) -> None:
        self._send_command(
            px4.MAV_CMD_DO_SET_MODE,
            px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            mode.main_mode,
            mode.sub_mode,
        )
        self._event("command", f"set mode {mode.name}")

    @property
    def mode(self) -> px4.Px4Mode | None:
        """The autopilot's current mode (from its heartbeat) or None."""
        return self.hb.mode if self.hb is not None else None

    @property
    def armed(self) -> bool:
        """Autopilot armed (from its heartbeat)."""
        return bool(self.hb is not None and self.hb.armed)

    # ------------------------------------------------------------------ MAVLink in
    def handle_messages(self, msgs: list) -> None:
        """Feed received MAVLink messages into the state (own-ship history, mode, acks)."""
        now = time.monotonic()
        for msg in msgs:
            self.last_rx_wall = now
            if msg.get_type() == "TIMESYNC":
                reply = timesync_reply(msg, time.monotonic_ns())
                if reply is not None:
                    self.link.send(reply)
                else:
                    self.timesync.on_message(msg, time.monotonic_ns())
                continue
            if msg.get_srcSystem() != 1:
                continue
            st = decode_state(msg)
            if isinstance(st, Heartbeat):
                if st.component != px4.MAV_COMP_ID_AUTOPILOT1:
                    continue
                old = self.mode
                self.hb = st
                if st.mode != old:
                    self._event("mode", st.mode.name if st.mode else str(st.custom_mode))
                    self._on_mode_change(old, st.mode)
            elif isinstance(st, LocalPositionNed):
                t = st.time_boot_ms / MS_PER_S
                self.history.add_position(t, st.position_ned_m, st.velocity_ned_m_s)
                self.vehicle_time_s = max(self.vehicle_time_s, t)
            elif isinstance(st, AttitudeQuaternion):
                t = st.time_boot_ms / MS_PER_S
                self.history.add_attitude(t, st.q_LB, st.rates_frd_rad_s)
                self.vehicle_time_s = max(self.vehicle_time_s, t)
            elif isinstance(st, CommandAck):
                self._on_ack(st)
            elif isinstance(st, StatusText):
                self._event("statustext", st.text)

    def _on_mode_change(self, old, new) -> None:
        if new == px4.OFFBOARD:
            self.was_offboard = True
            self.offboard_pending = False
            self.runner.on_offboard()
        elif self.was_offboard and self.phase in COMMANDED_PHASES and self.link_up:
            name = new.name if new else new
            failsafe = self.hb is not None and self.hb.system_status == px4.MAV_STATE_CRITICAL
            if failsafe and self.m.on_offboard_loss == "reengage":
                # the autopilot's offboard-loss failsafe (our setpoints did not reach it):
                # the mission says fly on. Wait as before OFFBOARD (streaming what we would
                # fly from where the vehicle is), then ask for OFFBOARD again
                self._event("failsafe", f"vehicle left OFFBOARD for {name}: re-engaging")
                self.reengagements += 1
                self.was_offboard = False
                self.offboard_pending = False
                self.frames_since_request = 0
                self.runner.on_link_lost()
                return
            # the pilot or a failsafe took the vehicle: respect it
            self._event("handover", f"vehicle left OFFBOARD for {name}")
            self.streaming = False
            self.exit_code = EXIT_PILOT
        elif self.phase == Phase.HOLD and new == px4.AUTO_LOITER:
            self.runner.on_hold()
            self.exit_code = EXIT_OK

    def _on_ack(self, ack: CommandAck) -> None:
        self._event("ack", f"command {ack.command} result {ack.result}")
        if ack.command == px4.MAV_CMD_DO_SET_MODE and ack.result != px4.MAV_RESULT_ACCEPTED:
            self.offboard_pending = False  # retry on a later frame
        if ack.command == px4.MAV_CMD_COMPONENT_ARM_DISARM and not ack.accepted:
            self._event("arm_denied", f"result {ack.result}; retried")

    def log_drops(self, force: bool = False) -> None:
        """Write the camera stream's and the MAVLink link's drop counts by reason to the
        events log (``camera_dropped``, ``mavlink_dropped``: ``reason=count ...``) when
        they changed, at most every DROPS_LOG_S (``force``: now, if changed)."""
        now = time.monotonic()
        if not force and now - self._drops_log_wall < DROPS_LOG_S:
            return
        self._drops_log_wall = now
        cam = self.camera_drops()
        mav = self.link.stats.drops()
        if self._drops_logged == (cam, mav):
            return
        quiet = not any(cam.values()) and not any(mav.values())
        if self._drops_logged is None and quiet and not force:
            return
        self._drops_logged = (cam, mav)
        self._event("camera_dropped", _counts_text(cam))
        self._event("mavlink_dropped", _counts_text(mav))

    def camera_drops(self) -> dict[str, int]:
        """The camera drops by reason: the stream's (fragments, decode) and the frames the
        companion refused (FRAME_REFUSALS: out of order, too late, stamped before the
        clock sync)."""
        cam = dict(self.source.drops()) if hasattr(self.source, "drops") else {}
        cam["frames_out_of_order"] = self.frames_out_of_order
        cam["frames_too_late"] = self.frames_too_late
        cam["frames_unsynced"] = self.frames_unsynced
        return cam

    def accept_frame(self, fr: Frame) -> bool:
        """Whether to process frame ``fr``: not if it was captured at or before the newest
        frame processed (it arrived out of order: guidance on an older view than the one
        already acted on) nor if it is more than FRAME_MAX_AGE_S older than the vehicle's
        clock (the newest telemetry stamp): a late view of a moving scene. Counted."""
        if fr.time_s <= self._newest_frame_s:
            self.frames_out_of_order += 1
            self._event("frame_dropped", f"seq {fr.seq}: out of order")
            return False
        if math.isfinite(self.vehicle_time_s) and self.vehicle_time_s - fr.time_s > FRAME_MAX_AGE_S:
            self.frames_too_late += 1
            self._event(
                "frame_dropped", f"seq {fr.seq}: {self.vehicle_time_s - fr.time_s:.3f} s late"
            )
            return False
        self._newest_frame_s = fr.time_s
        return True

    def check_signing(self) -> None:
        """With signing on: packets from the vehicle that fail the signature check (or
        come unsigned) while none has been accepted for SIGNING_ERROR_S -> one error line
        (stderr and events) naming the cause."""
        st = self.link.stats
        if self.link.signing is None or self.signing_error is not None:
            return
        bad = st.bad_signature + st.unsigned_rejected
        if bad == 0 or st.messages_in > 0:
            self._signing_bad_since = None
            return
        now = time.monotonic()
        if self._signing_bad_since is None:
            self._signing_bad_since = now
            return
        if now - self._signing_bad_since < SIGNING_ERROR_S:
            return
        cause = (
            f"{st.bad_signature} packets failed the signature check: the vehicle signs with "
            "another key (--signing-key)"
            if st.bad_signature
            else f"{st.unsigned_rejected} packets came unsigned: the vehicle does not sign "
            "(start it with the same --signing-key)"
        )
        self.signing_error = f"MAVLink signing: no packet from the vehicle accepted; {cause}"
        print(f"visavoid run: error: {self.signing_error}", file=sys.stderr, flush=True)
        self._event("signing_error", self.signing_error)

    def check_link(self) -> None:
        """Link-loss tracking (wall clock): lost -> stop commanding, forget own-ship."""
        now = time.monotonic()
        up = now - self.last_rx_wall < LINK_TIMEOUT_S and self.hb is not None
        if up and not self.link_up:
            self.link_up = True
            self._event("link", "up")
            # streams the companion does not read: ask the autopilot to stop them on this
            # link (MAV_CMD_SET_MESSAGE_INTERVAL, -1), as a bandwidth-minded companion does
            for msg_id in UNUSED_STREAMS:
                self._send_command(px4.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)
        elif not up and self.link_up:
            self.link_up = False
            self.streaming = False
            self.was_offboard = False
            self.offboard_pending = False
            self.history.clear()
            self._newest_frame_s = -math.inf  # the vehicle may come back rebooted
            self.hb = None
            self.runner.on_link_lost()
            self._event("link", "lost: stopped commanding; waiting for the vehicle")

    # ------------------------------------------------------------------ frames
    def process_frame(self, fr: Frame) -> None:
        """One camera frame -> avoider step -> one setpoint (see module docstring)."""
        t = fr.time_s
        self.frames_processed += 1
        runner = self.runner
        if not self.link_up or self.phase == Phase.DONE:
            return
        if runner.start_ned_m is None and self.history.ready():
            # a vehicle armed and holding (AUTO.LOITER) is one whose mission is under way:
            # an airborne start is in POSCTL and a ground start disarmed (sim.autopilot.shim), so
            # this
            # is a restarted companion (or a re-engagement after a failsafe hold): rejoin
            rejoin = self.armed and self.mode == px4.AUTO_LOITER
            try:
                runner.begin(self.history.at(t), rejoin=rejoin)
            except StaleOwnShipError:
                pass
            except MissionError as e:  # a leg that cannot be flown: nothing flies
                self._event("mission_error", str(e))
                print(f"visavoid run: {e}", file=sys.stderr, flush=True)
                self.exit_code = EXIT_USAGE
                return
        try:
            own = self.history.at(t, strict=True)
        except StaleOwnShipError:
            own = None
        row: dict[str, object] = {
            "seq": fr.seq,
            "t_s": t,
            "leg": runner.leg,
            "decode_ms": self.decode_ms,
        }
        meas, step = [], None
        frame = runner.frame  # the leg frame the avoider's step is in
        if runner.avoider_reset:
            self.avoider.reset()
            runner.avoider_reset = False
        if runner.runs_avoider and own is not None and frame is not None:
            t0 = time.perf_counter()
            meas = self._measurements(fr.image, t)
            t1 = time.perf_counter()
            try:
                step = self.avoider.step(frame.own_to_leg(own), meas, frame.waypoint_leg_m)
            except InputError as e:  # never fly on bad input; keep the last reference
                self._event("avoider_error", str(e))
                step, meas = None, []
            row.update(
                detect_ms=(t1 - t0) * MS_PER_S, avoid_ms=(time.perf_counter() - t1) * MS_PER_S
            )
        cmd = runner.update(t, own, step)
        if runner.finished and self.exit_code is None:
            self.exit_code = EXIT_OK
        if cmd is None:
            return
        # mode commands go out before this frame's setpoint (deterministic in lockstep)
        self._lifecycle_commands(fr)
        self._send_setpoint(position_target(cmd, t))
        latency_ms = (time.perf_counter() - fr.received_perf_s) * MS_PER_S
        self.latencies_ms.append(latency_ms)
        row.update(
            latency_ms=latency_ms,
            phase=PHASES[self.phase.value],
            n_meas=len(meas),
            cpu_s=time.process_time(),
            received_s=fr.received_perf_s,
        )
        if self.log is not None:
            self._log_frame(row, own, step, meas, cmd, frame)

    def _measurements(self, image, t_s: float = math.inf) -> list:
        """The detections of ``image`` (captured at t_s, vehicle clock) as measurements."""
        from visavoid.core.types import PixelMeasurement

        out = []
        cam = self.camera
        try:
            dets = self.detect(image)
        except Exception as e:  # a detector fault must not stop the flight
            self._event("detector_error", f"{type(e).__name__}: {e}")
            return out
        # largest blob first: tracks born in the same frame take the mission's range
        # guesses (r0, in creation order) nearest-looking first, as when obstacles come
        # into view one after another (the paper's 300 ft, then 800 ft)
        dets = sorted(dets, key=lambda d: -float(getattr(d, "area_px", 0.0) or 0.0))
        extra = self.extra_sigma_px(t_s)
        for d in dets:
            u, v = float(d.u_px), float(d.v_px)
            # a centre fitted to a sphere cut by the border may fall outside the image:
            # the measurement model cannot use it (the track is only predicted)
            if not (math.isfinite(u) and math.isfinite(v) and cam.pixel_in_image(u, v)):
                self.dropped_measurements += 1
                continue
            s = getattr(d, "sigma_px", None)
            if extra > 0.0:
                s = math.hypot(self.avoider.config.sigma_px if s is None else float(s), extra)
            out.append(PixelMeasurement(u, v, s))
        return out

    def extra_sigma_px(self, t_s: float = math.inf) -> float:
        """Pixel noise (1 sigma) a measurement of a frame captured at ``t_s`` carries
        beyond the detector's: the camera mount's stated uncertainty (the mission's
        camera_mount_sigma_deg) and the attitude error left in the own-ship state at t_s
        (a noisy attitude stream, OwnShipHistory.attitude_error_at: of the samples up to
        the frame only, so a lockstep flight does not depend on the telemetry's timing),
        both angles seen at the focal length (t_s = inf: after every sample held). 0 for a
        calibrated mount and a clean stream."""
        ang = math.hypot(self.m.camera_mount_sigma_rad, self.history.attitude_error_at(t_s))
        return float(self.camera.fx) * ang if ang > 0.0 else 0.0

    def _lifecycle_commands(self, fr: Frame) -> None:
        self.frames_since_request += 1
        if self.phase == Phase.HOLD:
            if self.hold_sent_frame is None or self.frames_since_request >= OFFBOARD_RETRY_FRAMES:
                self._set_mode(px4.AUTO_LOITER)
                self.hold_sent_frame = fr.seq
                self.frames_since_request = 0
            return
        if self.phase not in (Phase.WAIT, *COMMANDED_PHASES) or self.mode == px4.OFFBOARD:
            return
        if self.was_offboard:
            return
        # arm, and again every OFFBOARD_RETRY_FRAMES frames while it has not taken: PX4
        # denies arming until its preflight checks pass (the estimator needs a few
        # seconds after boot), and disarms by itself when left on the ground
        retry = self.frames_since_request >= OFFBOARD_RETRY_FRAMES
        if self.m.arm and not self.armed and (not self.arm_sent or retry):
            if self.frames_streamed >= 1:
                self._send_command(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                self.arm_sent = True
                self.frames_since_request = 0
                self._event("command", "arm")
            return
        ready = self.frames_streamed >= OFFBOARD_AFTER_FRAMES
        if ready and (
            not self.offboard_pending or self.frames_since_request >= OFFBOARD_RETRY_FRAMES
        ):
            if self.m.arm and not self.armed:
                return
            self._set_mode(px4.OFFBOARD)
            self.offboard_pending = True
            self.frames_since_request = 0

    def _send_setpoint(self, sp: PositionTarget) -> None:
        if self.phase == Phase.DONE or self.exit_code == EXIT_PILOT:
            return
        msg = encode_setpoint(sp)
        self.link.send(msg)
        self.last_sp = sp
        self.last_sp_wall = time.monotonic()
        self.last_frame_wall = self.last_sp_wall
        self.streaming = True
        self.frames_streamed += 1

    def keepalive_due(self, now: float) -> float:
        """Monotonic time (s) the newest setpoint is next due to be repeated; inf while
        there is none to repeat (not streaming, link down, or no frame for 0.5 s), so
        that the loop then sleeps until a datagram or timer instead of spinning."""
        if not (self.streaming and self.last_sp is not None and self.link_up):
            return math.inf
        if now - self.last_frame_wall >= 0.5:
            return math.inf
        return self.last_sp_wall + 1.0 / KEEPALIVE_HZ

    def keepalive(self) -> None:
        """Repeat the newest setpoint (same stamp) if frames are still coming."""
        now = time.monotonic()
        if now >= self.keepalive_due(now):
            self.link.send(encode_setpoint(self.last_sp))
            self.last_sp_wall = now

    # ------------------------------------------------------------------ logging
    def _log_frame(self, row, own, step, meas, cmd: GuidanceCommand, frame) -> None:
        """frames.csv (NED, and the leg frame's coordinates on avoiding legs) and the step's
        tables; ``frame``: the leg frame the step was computed in."""
        log = self.log
        if own is not None:
            r, p, y = R_to_euler(own.R_LB)
            _put3(row, _POS_KEYS, own.position_ned_m)
            _put3(row, _VEL_KEYS, own.velocity_ned_m_s)
            _put3(row, _ACC_KEYS, own.accel_ned_m_s2)
            row.update(roll_rad=r, pitch_rad=p, yaw_rad=y)
            if frame is not None:
                _put3(row, _LEG_KEYS, frame.point_to_leg(own.position_ned_m))
        if cmd.velocity_ned_m_s is not None:
            _put3(row, _VREF_KEYS, cmd.velocity_ned_m_s)
        if cmd.accel_ned_m_s2 is not None:
            _put3(row, _ACMD_KEYS, cmd.accel_ned_m_s2)
        if cmd.yaw_rad is not None:
            row["yaw_sp_rad"] = float(cmd.yaw_rad)
        if step is not None and frame is not None:
            log_step(log, row, step, meas, frame)
        log.frame(row)

    def _stamped_ahead(self, t_s: float) -> bool:
        """A frame the companion stamped (stamps_by_companion) more than CLOCK_AHEAD_MAX_S
        after the newest own-ship sample: stamped on its own clock before the sync."""
        if not self.stamps_by_companion:
            return False
        latest = self.history.latest_position_time_s
        return math.isfinite(latest) and t_s > latest + CLOCK_AHEAD_MAX_S

    def _await_ownship(self, t_s: float) -> None:
        """Read MAVLink until a position sample stamped within STRICT_GUARD_S of ``t_s`` or
        later is in (at most OWNSHIP_WAIT_S of wall time). Messages on one socket arrive in
        the order sent, so then every sample of the earlier physics steps is in too, and
        the strict own-ship state at the frame does not depend on how the two streams'
        datagrams interleave (lockstep determinism)."""
        wait = OWNSHIP_WAIT_GAP_S if self._ownship_was_late else OWNSHIP_WAIT_S
        deadline = time.perf_counter() + wait
        self._ownship_was_late = False
        while True:
            # usually already in (drained when the frame woke us): then the telemetry the
            # vehicle sent during the decode waits until after the setpoint, off the
            # latency path (it is stamped after the frame: the strict view ignores it)
            if self.history.latest_position_time_s >= t_s - STRICT_GUARD_S:
                return
            self.handle_messages(self.link.poll())
            if self.history.latest_position_time_s >= t_s - STRICT_GUARD_S:
                return
            left = deadline - time.perf_counter()
            if left <= 0:
                self.ownship_late += 1
                self._ownship_was_late = True
                return
            select.select([self.link.fileno()], [], [], min(left, 0.005))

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
            + (f"; {self.frames_unsynced} before the clock sync" if self.frames_unsynced else ""),
        )
        return self.exit_code if self.exit_code is not None else EXIT_OK


def _counts_text(counts: dict[str, int], nonzero: bool = False) -> str:
    """{'corrupt': 2, ...} -> 'corrupt=2 ...' (``nonzero``: only those > 0, 'none' if all 0)."""
    items = [(k, v) for k, v in counts.items() if v or not nonzero]
    return " ".join(f"{k}={v}" for k, v in items) if items else "none"


def _sigmas(var: np.ndarray) -> list[float]:
    """Standard deviations from variances (a variance a hair below 0 from rounding: 0)."""
    return [math.sqrt(v) if v >= 0 else (math.nan if math.isnan(v) else 0.0) for v in var]


def log_step(log: CompanionLog, row: dict, step, meas, frame: LegFrame) -> None:
    """Write an AvoiderStep's diagnostics (tracks, z-tests, assignments) to the log,
    unflushed: :meth:`CompanionLog.frame` writes the frame's row and flushes them all.
    The step is in the leg frame ``frame``; the log is in NED."""
    seq, t = row["seq"], row["t_s"]
    row["n_tracks"] = len(step.tracks)
    row["critical_track"] = -1 if step.critical_track_id is None else int(step.critical_track_id)
    if step.aiming_point_ned_m is not None:
        aim = frame.point_to_ned(step.aiming_point_ned_m)
        row.update(aim_n_m=float(aim[0]), aim_e_m=float(aim[1]), aim_d_m=float(aim[2]))
    row["t_go_s"] = math.nan if step.t_go_s is None else float(step.t_go_s)
    row["t_f_s"] = float(step.t_f_s) if math.isfinite(step.t_f_s) else math.nan
    row["guidance"] = GUIDANCE_MODES.get(step.mode, -1)
    born = set(step.born_track_ids)
    for i, m in enumerate(meas):
        tid = step.measurement_track_ids[i] if i < len(step.measurement_track_ids) else None
        log.measurements.row(
            {
                "seq": seq,
                "t_s": t,
                "meas": i,
                "u_px": m.u_px,
                "v_px": m.v_px,
                "sigma_px": math.nan if m.sigma_px is None else m.sigma_px,
                "track": -1 if tid is None else int(tid),
                "new_track": int(tid is not None and tid in born),
            },
            flush=False,
        )
    z = np.asarray(step.ztest, dtype=float)
    if z.ndim == 2 and z.size:
        for i, zi in enumerate(z.tolist()):
            for j, tid in enumerate(step.ztest_track_ids):
                log.ztest.row(
                    {"seq": seq, "t_s": t, "meas": i, "track": int(tid), "ztest": zi[j]},
                    flush=False,
                )
    R_NL = frame.R_NL
    for tr in step.tracks:
        rel = frame.to_ned(tr.position_rel_ned_m).tolist()
        P_L = np.asarray(tr.covariance_ned_m2, dtype=float)
        sig = _sigmas(np.diagonal(R_NL @ P_L @ R_NL.T))
        sig_L = _sigmas(np.diagonal(P_L))
        obs = frame.point_to_ned(tr.obstacle_position_ned_m).tolist()
        w = frame.to_ned(tr.velocity_ned_m_s).tolist()
        log.tracks.row(
            {
                "obs_vel_n_m_s": w[0],
                "obs_vel_e_m_s": w[1],
                "obs_vel_d_m_s": w[2],
                "seq": seq,
                "t_s": t,
                "track": int(tr.track_id),
                "rel_n_m": rel[0],
                "rel_e_m": rel[1],
                "rel_d_m": rel[2],
                "obs_n_m": obs[0],
                "obs_e_m": obs[1],
                "obs_d_m": obs[2],
                "sigma_n_m": sig[0],
                "sigma_e_m": sig[1],
                "sigma_d_m": sig[2],
                "sigma_x_m": sig_L[0],
                "sigma_y_m": sig_L[1],
                "sigma_z_m": sig_L[2],
                "updated": int(tr.updated),
                "critical": int(tr.critical),
            },
            flush=False,
        )


def warm_up(mission: Mission, camera, detect) -> None:
    """Run decode, detection and a throwaway avoider once before the vehicle is heard,
    so the first frames are not slowed by first-call imports and caches (in lockstep a
    first frame that took longer than the simulator's timeout would be a stall)."""
    import cv2

    from visavoid.core.types import OwnShipState, PixelMeasurement
    from visavoid.vision.frames import JpegImage

    W, H = camera.width_px, camera.height_px
    img = np.zeros((H, W, 3), np.uint8)
    img[H // 2 - 20 : H // 2 + 20, W // 2 - 20 : W // 2 + 20] = (30, 30, 220)  # a big blob
    big = img.copy()
    img[10:13, 10:13] = (30, 30, 220)  # and a small one: both of the detector's paths
    for im in (img, big):
        ok, buf = cv2.imencode(".jpg", im)
        images = [im] + ([JpegImage(buf.tobytes(), W, H)] if ok else [])
        for x in images:
            try:
                detect(x)
            except Exception:  # a detector fault is handled per frame in flight
                pass
    av = make_avoider(mission, camera)
    wp = np.array([100.0, 0.0, 0.0])  # a leg frame's waypoint
    for k in range(3):
        own = OwnShipState(k / 30.0, [k * 0.5, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0] * 3, np.eye(3))
        av.step(own, [PixelMeasurement(camera.cx + 3.0, camera.cy, 2.0)], wp)


# ---------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The ``visavoid run`` argument parser."""
    ap = argparse.ArgumentParser(prog="visavoid run", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--mavlink",
        default="udpin:0.0.0.0:14540",
        help="MAVLink connection (default: PX4 SITL's offboard link, udpin:0.0.0.0:14540)",
    )
    ap.add_argument(
        "--camera",
        default="sim:0.0.0.0:5600",
        help="frame source: sim:HOST:PORT (the simulator's stream), a device index, "
        "a video file or URL (OpenCV VideoCapture)",
    )
    ap.add_argument("--calibration", help="camera calibration file (default: the mission's)")
    ap.add_argument("--mission", required=True, help="mission TOML file")
    ap.add_argument("--log", help="directory for the companion log")
    ap.add_argument(
        "--signing-key",
        help="MAVLink 2 signing key file (64 hex digits, as visavoid-sim serve --signing-key): "
        "sign what we send, accept only signed packets from the vehicle",
    )
    ap.add_argument(
        "--vehicle-address",
        help="HOST:PORT of the vehicle: listen to it only (default: the first sender of a "
        "HEARTBEAT from system 1)",
    )
    ap.add_argument("--max-wall-s", type=float, default=None, help="give up after this long")
    ap.add_argument(
        "--check", action="store_true", help="only validate the mission and calibration, then exit"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``visavoid run`` entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    stop_early: list[int] = []  # a signal before the loop is up still stops cleanly

    def _early(signum, _frame):
        stop_early.append(signum)

    signal.signal(signal.SIGINT, _early)
    signal.signal(signal.SIGTERM, _early)
    try:
        mission = load_mission(args.mission)
    except MissionError as e:
        print(f"visavoid run: {e}", file=sys.stderr)
        return EXIT_USAGE
    from visavoid.core.camera import CameraModel

    cal = Path(args.calibration) if args.calibration else mission.calibration
    if not cal.is_file():
        print(f"visavoid run: --calibration: file not found: {cal}", file=sys.stderr)
        return EXIT_USAGE
    try:
        camera = CameraModel.from_file(
            cal, R_BC=euler_to_R(*np.radians(mission.camera_mount_rpy_deg))
        )
    except ValueError as e:
        print(f"visavoid run: --calibration: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.check:
        print(f"visavoid run: mission {mission.source} and calibration {cal} are valid")
        return EXIT_OK
    comp_ref: list[Companion] = []

    def vehicle_clock_usec() -> int:
        # live cameras are stamped on our monotonic clock; TIMESYNC maps it to the vehicle's
        now_ns = time.monotonic_ns()
        ts = comp_ref[0].timesync if comp_ref else None
        if ts is None or ts.offset_ns is None:
            return now_ns // 1000
        return int(ts.remote_ns(now_ns)) // 1000

    try:
        source = StreamAdapter(
            open_source(args.camera, vehicle_clock_usec, mission.camera_latency_s),
            stamps_by_companion=not args.camera.startswith("sim:"),
        )
    except (ValueError, OSError) as e:
        print(f"visavoid run: --camera: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        signing = SigningConfig(load_signing_key(args.signing_key)) if args.signing_key else None
    except SigningKeyError as e:
        print(f"visavoid run: --signing-key: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        address = parse_host_port(args.vehicle_address) if args.vehicle_address else None
        lock = VehicleLock(
            system=1,
            component=px4.MAV_COMP_ID_AUTOPILOT1,
            address=address,
            silence_s=LINK_TIMEOUT_S,
        )
    except ValueError as e:
        print(f"visavoid run: --vehicle-address: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        link = MavUdp(
            args.mavlink,
            source_system=1,
            source_component=px4.MAV_COMP_ID_ONBOARD_COMPUTER,
            signing=signing,
            vehicle_lock=lock,
        )
    except (ConnectionStringError, OSError) as e:
        print(f"visavoid run: --mavlink: {e}", file=sys.stderr)
        return EXIT_USAGE
    from visavoid.vision.detector import MultiScaleDetector

    detector = MultiScaleDetector(camera)
    floor = mission.avoidance.sigma_px

    def detect(image):
        # the detector's own noise estimate, floored by the mission's sigma_px: it
        # models shading/JPEG/motion errors the detector cannot see in one image
        out = []
        for d in detector.detect(image):
            out.append(_Det(d.u_px, d.v_px, max(float(d.sigma_px), floor), float(d.area_px)))
        return out

    warm_up(mission, camera, detect)
    detector.frames_half = detector.frames_full = detector.frames_plain = 0
    log = CompanionLog(args.log) if args.log else None
    comp = Companion(mission, link, source, camera, detect, make_avoider(mission, camera), log)
    comp_ref.append(comp)

    if stop_early:
        comp.stop_requested = True

    def _stop(signum, _frame):
        comp.stop_requested = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(
        f"visavoid run: mission {mission.name}, MAVLink {args.mavlink}, camera {args.camera}",
        flush=True,
    )
    try:
        code = comp.run(args.max_wall_s)
    finally:
        if log is not None:
            log.close()
        link.close()
        source.close()
    lat = np.array(comp.latencies_ms) if comp.latencies_ms else np.array([math.nan])
    print(
        f"visavoid run: exit {code}; {comp.frames_processed} frames, "
        f"latency median {np.median(lat):.2f} ms p99 {np.percentile(lat, 99):.2f} ms; "
        f"detector: {detector.frames_half} JPEG frames measured at half resolution, "
        f"{detector.frames_full} at full, {detector.frames_plain} plain images; "
        f"camera frames dropped: {_counts_text(comp.camera_drops(), nonzero=True)}; "
        f"MAVLink datagrams dropped: {_counts_text(link.stats.drops(), nonzero=True)}",
        flush=True,
    )
    return code
