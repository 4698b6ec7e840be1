"""What goes out to the vehicle: setpoints, their keep-alive repeats and mode commands.

:class:`Commanding` is a mixin of :class:`visavoid.companion.run.Companion`. Each processed
frame sends one SET_POSITION_TARGET_LOCAL_NED (stamped with the frame's capture time on the
vehicle clock); between frames the newest is repeated at ``KEEPALIVE_HZ``. Mode commands
(arm, OFFBOARD, Hold) are issued on frame events, before that frame's setpoint, so a
lockstep simulator meets them at the same simulated instant every run.
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from visavoid.companion.mission_runner import COMMANDED_PHASES, Phase
from visavoid.companion.params import (
    EXIT_PILOT,
    KEEPALIVE_HZ,
    OFFBOARD_AFTER_FRAMES,
    OFFBOARD_RETRY_FRAMES,
)
from visavoid.vision.sources import Frame


class Commanding:
    """Setpoint output, keep-alive and mode commands (a mixin of
    :class:`visavoid.companion.run.Companion`)."""

    @property
    def mode(self) -> px4.Px4Mode | None:
        """The autopilot's current mode (from its heartbeat) or None."""
        return self.hb.mode if self.hb is not None else None

    @property
    def armed(self) -> bool:
        """Autopilot armed (from its heartbeat)."""
        return bool(self.hb is not None and self.hb.armed)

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
