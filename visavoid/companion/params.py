"""The companion's timing constants, limits and exit codes (wall s unless noted).

Shared by the link intake (:mod:`visavoid.companion.intake`), the frame step
(:mod:`visavoid.companion.frame_step`), the setpoint output
(:mod:`visavoid.companion.commanding`), the loop (:mod:`visavoid.companion.run`) and the
command line (:mod:`visavoid.companion.entry`).
"""

from __future__ import annotations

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
