"""One camera frame through the companion: accept it, measure it, step the avoider, command.

:class:`FrameStep` is a mixin of :class:`visavoid.companion.run.Companion`. A frame (capture
time on the vehicle clock, s) is refused if out of order or too late; otherwise the own-ship
state at its capture time (strict: earlier physics steps only), the detections as pixel
measurements (px, 1-sigma px), the avoider's step in the leg frame F_L and the mission
runner's command give one setpoint (:mod:`visavoid.companion.commanding`), and the frame's
row goes to the log (:mod:`visavoid.companion.framelog`).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from mavlink_bridge import px4
from visavoid.companion.checkpoint import (
    CHECKPOINT_PERIOD_S,
    CheckpointError,
    read_checkpoint,
    restore,
    write_checkpoint,
)
from visavoid.companion.complog import PHASES
from visavoid.companion.framelog import log_frame
from visavoid.companion.mission import MissionError
from visavoid.companion.mission_runner import Phase
from visavoid.companion.ownship import StaleOwnShipError
from visavoid.companion.params import (
    CLOCK_AHEAD_MAX_S,
    EXIT_OK,
    EXIT_USAGE,
    FRAME_MAX_AGE_S,
    MS_PER_S,
)
from visavoid.companion.setpoints import position_target
from visavoid.core.types import InputError
from visavoid.vision.sources import Frame


class FrameStep:
    """Frame acceptance, measurements and the per-frame step (a mixin of
    :class:`visavoid.companion.run.Companion`)."""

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

    def _stamped_ahead(self, t_s: float) -> bool:
        """A frame the companion stamped (stamps_by_companion) more than CLOCK_AHEAD_MAX_S
        after the newest own-ship sample: stamped on its own clock before the sync."""
        if not self.stamps_by_companion:
            return False
        latest = self.history.latest_position_time_s
        return math.isfinite(latest) and t_s > latest + CLOCK_AHEAD_MAX_S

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
                if rejoin:
                    self._restore_tracks(t)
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
            log_frame(self.log, row, own, step, meas, cmd, frame)
        # after the setpoint went out (no latency); the runner may have moved to the next
        # leg, whose frame the tracks are in now
        if step is not None and self.state_path is not None and runner.frame is not None:
            self._checkpoint(t, runner.frame, own)

    def _checkpoint(self, t_s: float, frame, own) -> None:
        """Write the tracks' checkpoint (``state_path``) if CHECKPOINT_PERIOD_S of vehicle
        time passed since the last; a write that fails is logged, never fatal."""
        if t_s - self._state_written_s < CHECKPOINT_PERIOD_S:
            return
        self._state_written_s = t_s
        try:
            write_checkpoint(
                self.state_path, self.state_digest, t_s, self.runner.leg,
                self.avoider.tracker, frame, own.position_ned_m,
            )  # fmt: skip
        except OSError as e:
            self._event("checkpoint_error", f"{self.state_path}: {e}")

    def _restore_tracks(self, t_s: float) -> None:
        """A restarted companion rejoining its mission: take back the tracks of a fresh
        checkpoint (``state_path``) into the rejoined leg's frame, or log why not."""
        frame = self.runner.frame
        if self.state_path is None or frame is None:
            return
        try:
            ck = read_checkpoint(self.state_path, self.state_digest, t_s)
            if ck.leg == self.runner.leg and ck.leg_origin_ned_m is not None:
                # the leg goes on in the frame it was flown in
                self.runner.resume_frame(np.array(ck.leg_origin_ned_m))
                frame = self.runner.frame
            # the vehicle where the rejoined mission starts (runner.begin's own-ship state)
            n = restore(ck, self.avoider.tracker, frame, self.runner.start_ned_m, t_s)
        except CheckpointError as e:
            self._event("checkpoint_unused", str(e))
            return
        self._event("tracks_restored", f"{n} tracks of vehicle time {ck.time_s:.2f} s")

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
        if math.isnan(extra):  # the attitude's error not known yet (OwnShipHistory)
            self.frames_attitude_unsettled += 1
            return out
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
            # the blob's radius (NaN: cut by the border), for the tracker's depth order
            r = float(getattr(d, "radius_px", math.nan))
            out.append(PixelMeasurement(u, v, s, r if math.isfinite(r) and r > 0.0 else None))
        return out

    def extra_sigma_px(self, t_s: float = math.inf) -> float:
        """Pixel noise (1 sigma) a measurement of a frame captured at ``t_s`` carries
        beyond the detector's: the camera mount's stated uncertainty (the mission's
        camera_mount_sigma_deg) and the attitude error left in the own-ship state at t_s
        (a noisy attitude stream, OwnShipHistory.attitude_error_at: of the samples up to
        the frame only, so a lockstep flight does not depend on the telemetry's timing),
        both angles seen at the focal length (t_s = inf: after every sample held). 0 for a
        calibrated mount and a clean stream. A mount the avoider's tracks carry as states
        (AvoiderConfig.mount_states) adds no noise here."""
        mount = 0.0 if self.avoider.config.mount_states else self.m.camera_mount_sigma_rad
        att = self.history.attitude_error_at(t_s)
        if math.isnan(att):
            return math.nan
        ang = math.hypot(mount, att)
        return float(self.camera.fx) * ang if ang > 0.0 else 0.0
