"""What comes in from the vehicle: MAVLink messages, link health and the own-ship wait.

:class:`LinkIntake` is a mixin of :class:`visavoid.companion.run.Companion` (it works on the
companion's state: ``link``, ``history``, ``hb``, ``runner``, the counters). MAVLink
messages feed the own-ship history (LOCAL_POSITION_NED, ATTITUDE_QUATERNION: vehicle clock
s, NED m, m/s), the autopilot's mode and acks; link loss and signing failures are tracked
on the wall clock; drop counts (camera stream, MAVLink) go to the events log.
"""

from __future__ import annotations

import math
import select
import sys
import time

from mavlink_bridge import px4
from mavlink_bridge.link import timesync_reply
from mavlink_bridge.messages import (
    AttitudeQuaternion,
    CommandAck,
    Heartbeat,
    LocalPositionNed,
    StatusText,
    decode_state,
)
from visavoid.companion.mission_runner import COMMANDED_PHASES, Phase
from visavoid.companion.ownship import STRICT_GUARD_S
from visavoid.companion.params import (
    DROPS_LOG_S,
    EXIT_OK,
    EXIT_PILOT,
    LINK_TIMEOUT_S,
    MS_PER_S,
    OWNSHIP_WAIT_GAP_S,
    OWNSHIP_WAIT_S,
    SIGNING_ERROR_S,
    UNUSED_STREAMS,
)


def _counts_text(counts: dict[str, int], nonzero: bool = False) -> str:
    """{'corrupt': 2, ...} -> 'corrupt=2 ...' (``nonzero``: only those > 0, 'none' if all 0)."""
    items = [(k, v) for k, v in counts.items() if v or not nonzero]
    return " ".join(f"{k}={v}" for k, v in items) if items else "none"


class LinkIntake:
    """MAVLink in, link and signing health, own-ship wait, drop reports (a mixin of
    :class:`visavoid.companion.run.Companion`)."""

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
