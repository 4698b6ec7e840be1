"""``visavoid run``: the companion-computer process.

    visavoid run --mavlink udpin:0.0.0.0:14540 --camera sim:0.0.0.0:5600 \\
                 --calibration CAL.yaml --mission MISSION.toml [--log DIR]

It connects to a PX4-style autopilot over MAVLink (waits for heartbeat and
position, time-syncs), keeps a short own-ship history, and for every camera
frame: interpolates the own-ship state at the frame's capture time, detects
the obstacles in the image, runs the :class:`~visavoid.avoider.Avoider`, and
sends one SET_POSITION_TARGET_LOCAL_NED (velocity + acceleration feed-forward)
stamped ``time_boot_ms`` = the frame's capture time on the vehicle clock.
Between frames the newest setpoint is repeated at ``KEEPALIVE_HZ`` (with its
original stamp), the proof of life PX4's offboard mode needs.

Mission lifecycle: stream setpoints, arm if the mission asks, switch to
OFFBOARD (retried, also after TEMPORARILY_REJECTED), fly each waypoint in
turn — avoiding legs with the avoider's guidance at the cruise speed along
north (a_x = 0 as in the paper; ramped up at the acceleration limit when the
leg begins from a hover), transit legs (the take-off from the ground) on a
straight line from rest to rest (:class:`TransitProfile`), the last leg
decelerating to a stop at its waypoint — then hand back to the autopilot's Hold
(AUTO.LOITER) and exit 0.
The companion knows of obstacles only what its camera shows.

Guidance to setpoint: the avoider's acceleration a (F_L) is integrated into a
velocity reference v_ref (north fixed at the cruise speed; kept within
``VREF_MAX_DEV_M_S`` of the measured velocity so it cannot wind up), and both
are sent: the autopilot's velocity loop removes drag and disturbances, the
feed-forward gives the response (DESIGN.md).

Own-ship acceleration for the EKF prediction: differenced velocity from
LOCAL_POSITION_NED (see :mod:`visavoid.ownship`).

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
companion respects it: it stops commanding and exits with code 3. SIGINT or
SIGTERM: request Hold, stop, close the log, exit 0.
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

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
from visavoid.complog import GUIDANCE_MODES, PHASES, CompanionLog
from visavoid.mission import Mission, MissionError, check_avoid_legs, load_mission
from visavoid.ownship import STRICT_GUARD_S, OwnShipHistory, StaleOwnShipError
from visavoid.types import InputError

if TYPE_CHECKING:  # frames (OpenCV, simplejpeg) is imported lazily at run time
    from visavoid.frames import JpegImage

KEEPALIVE_HZ = 20.0
#: ATTITUDE, GLOBAL_POSITION_INT, POSITION_TARGET_LOCAL_NED, HIGHRES_IMU, ODOMETRY: the
#: companion reads LOCAL_POSITION_NED and ATTITUDE_QUATERNION (and the control messages)
UNUSED_STREAMS = (30, 33, 85, 105, 331)
HEARTBEAT_HZ = 1.0
TIMESYNC_HZ = 1.0
LINK_TIMEOUT_S = 3.0
#: longest wait (wall s) for the own-ship stream to reach a frame's capture time
OWNSHIP_WAIT_S = 0.05
VREF_MAX_DEV_M_S = 3.0
#: frames of setpoint stream before the first OFFBOARD request, and between retries
OFFBOARD_AFTER_FRAMES = 2
OFFBOARD_RETRY_FRAMES = 15
#: end of mission: at the final point within this distance and speed, or after
#: STOP_SETTLE_MAX_S past the end of the deceleration profile
ARRIVE_TOL_M = 0.5
ARRIVE_SPEED_M_S = 0.3
STOP_SETTLE_MAX_S = 15.0
#: gain (1/s) of the stop profile's position feedback into the velocity reference
STOP_POS_GAIN_1_S = 0.5
#: drop counts (camera stream, MAVLink link) go to the events log at most this often (wall s)
DROPS_LOG_S = 1.0
#: signed packets failing (or unsigned ones) with none accepted for this long (wall s): an
#: error naming the cause
SIGNING_ERROR_S = 2.0
MS_PER_S = 1000.0
US_PER_S = 1e6
NS_PER_S = 1e9
EXIT_OK, EXIT_USAGE, EXIT_ERROR, EXIT_PILOT = 0, 2, 1, 3


def euler_to_R(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles (rad) -> (3,3) R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def R_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """(3,3) rotation body -> F_L -> (roll, pitch, yaw) rad, ZYX."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


@dataclass
class Frame:
    """A camera frame as the companion uses it: seq, capture time on the vehicle clock
    (s), the image (BGR (H, W, 3) uint8, or a :class:`visavoid.frames.JpegImage` still
    to decode, from the sim stream), and the wall time (perf_counter s) it was received."""

    seq: int
    time_s: float
    image: np.ndarray | JpegImage
    received_perf_s: float


@dataclass(frozen=True)
class _Det:
    u_px: float
    v_px: float
    sigma_px: float
    area_px: float = math.nan


def _fade_out(v0_m_s: np.ndarray, tau_s: float, fade_s: float):
    """A velocity v0 (F_L, m/s) faded to zero over fade_s as v0·(1 + cos(πτ/T))/2, so
    with no step in acceleration -> (velocity, acceleration) at τ, zeros after."""
    if tau_s >= fade_s:
        return np.zeros(3), np.zeros(3)
    w = math.pi / fade_s
    return v0_m_s * (0.5 * (1.0 + math.cos(w * tau_s))), -v0_m_s * (0.5 * w * math.sin(w * tau_s))


@dataclass(frozen=True)
class _Line:
    """A reference along the straight line start -> end (F_L, m) from vehicle time t0_s."""

    start_ned_m: np.ndarray
    end_ned_m: np.ndarray
    t0_s: float

    @property
    def length_m(self) -> float:
        """Distance start -> end (m)."""
        return float(np.linalg.norm(self.end_ned_m - self.start_ned_m))


@dataclass(frozen=True)
class StopProfile(_Line):
    """A smooth stop along a straight line from start to the final point.

    Speed along the line falls as u(τ) = u0·(1 + cos(πτ/T))/2 over T = 2·length/u0, so
    the deceleration starts and ends at zero (no step in the acceleration feed-forward
    for the rotor to ring on) and peaks at π·u0²/(4·length) halfway. Velocity across the
    line at the start (the guidance arrives at its waypoint at an angle) fades out the
    same way over ``perp_fade_s``; the companion's position feedback brings the vehicle
    back onto the line.
    start_ned_m, end_ned_m: (3,) F_L; t0_s: vehicle time it begins; speed0_m_s: initial
    speed along the line (m/s); below 0.1 m/s the profile is a position hold at the end.
    """

    speed0_m_s: float
    #: initial velocity across the line (F_L, m/s), faded out over perp_fade_s the same way
    v_perp0_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    perp_fade_s: float = 2.0

    @property
    def duration_s(self) -> float:
        """Time from start to standstill (s); 0 for a hold."""
        if self.speed0_m_s < 0.1 or self.length_m < 1e-3:
            return 0.0
        return 2.0 * self.length_m / self.speed0_m_s

    @property
    def peak_decel_m_s2(self) -> float:
        """Largest deceleration along the way (m/s²)."""
        T = self.duration_s
        return math.pi * self.speed0_m_s / (2.0 * T) if T > 0 else 0.0

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (position m, velocity m/s, acceleration m/s²) in F_L at vehicle time t."""
        T = self.duration_s
        if T <= 0.0:
            return self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        tau = min(max(t_s - self.t0_s, 0.0), T)
        if tau >= T:
            return self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        u0, w = self.speed0_m_s, math.pi / T
        dirn = (self.end_ned_m - self.start_ned_m) / self.length_m
        s = 0.5 * u0 * (tau + math.sin(w * tau) / w)
        v = dirn * (0.5 * u0 * (1.0 + math.cos(w * tau)))
        a = dirn * (-0.5 * u0 * w * math.sin(w * tau))
        dv, da = _fade_out(self.v_perp0_m_s, tau, self.perp_fade_s)  # the crossing velocity
        return self.start_ned_m + dirn * s, v + dv, a + da


@dataclass(frozen=True)
class TransitProfile(_Line):
    """A straight flight from rest to rest: start -> end in F_L, for transit legs
    (take-off and climb, repositioning).

    Speed along the line u(τ) = u_pk·(1 - cos(2πτ/T))/2 over T = 2·length/u_pk: the
    acceleration starts and ends at zero and peaks at π·u_pk/T. u_pk is the mission's
    transit speed, lowered so that the height rate stays within its climb / descent
    rate. A velocity the vehicle still has at the start (v0_m_s) fades out over
    ``fade_s`` as in :class:`StopProfile`. start_ned_m, end_ned_m: (3,) m; t0_s: vehicle
    time it begins (s).
    """

    speed_m_s: float
    climb_rate_m_s: float
    descent_rate_m_s: float
    v0_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fade_s: float = 2.0

    @property
    def peak_speed_m_s(self) -> float:
        """Speed at the middle of the line (m/s), within every limit."""
        L = self.length_m
        if L < 1e-3:
            return 0.0
        up = -(self.end_ned_m[2] - self.start_ned_m[2]) / L  # climb per metre of line
        rate = self.climb_rate_m_s if up > 0 else self.descent_rate_m_s
        return min(self.speed_m_s, rate / abs(up)) if abs(up) > 1e-9 else self.speed_m_s

    @property
    def duration_s(self) -> float:
        """Time from start to standstill at the end (s); 0 for a zero-length line."""
        u = self.peak_speed_m_s
        return 2.0 * self.length_m / u if u > 0 else 0.0

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (position m, velocity m/s, acceleration m/s²) in F_L at vehicle time t."""
        T = self.duration_s
        tau = max(t_s - self.t0_s, 0.0)
        if T <= 0.0 or tau >= T:
            pos, v, a = self.end_ned_m.copy(), np.zeros(3), np.zeros(3)
        else:
            u, w = self.peak_speed_m_s, 2.0 * math.pi / T
            dirn = (self.end_ned_m - self.start_ned_m) / self.length_m
            pos = self.start_ned_m + dirn * (0.5 * u * (tau - math.sin(w * tau) / w))
            v = dirn * (0.5 * u * (1.0 - math.cos(w * tau)))
            a = dirn * (0.5 * u * w * math.sin(w * tau))
        dv, da = _fade_out(self.v0_m_s, tau, self.fade_s)
        return pos, v + dv, a + da


def make_avoider(mission: Mission, camera):
    """The mission's avoidance parameters -> an :class:`~visavoid.avoider.Avoider`."""
    from visavoid.avoider import Avoider, AvoiderConfig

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
    )
    return Avoider(cfg, camera)


class StreamAdapter:
    """Wraps a :mod:`visavoid.frames` source as ``fileno()`` + non-blocking ``poll()``.

    The sim stream is polled with ``read(0)`` when select says its socket is readable.
    A source without a socket (VideoCapture) is read on its own thread
    (:class:`visavoid.frames.CaptureThread`), whose wake-up descriptor is selected on
    instead: the loop wakes as a frame arrives and never blocks in OpenCV. (The thread
    keeps only the newest frame, so a file must be played back in real time, as
    :func:`open_source` opens it, or most of its frames would be skipped.)
    ``to_vehicle_s``: capture time_usec -> vehicle-clock seconds.
    """

    def __init__(self, source, to_vehicle_s=None):
        from visavoid.frames import CaptureThread

        sock = getattr(source, "sock", None)
        self.src = source if sock is not None else CaptureThread(source)
        self._fd = self.src.fileno() if sock is None else sock.fileno()
        self.to_vehicle_s = to_vehicle_s or (lambda t_usec: t_usec / US_PER_S)

    def fileno(self) -> int:
        """Descriptor for select: readable when a frame may be waiting."""
        return self._fd

    @property
    def dropped(self) -> int:
        """Frames the capture thread replaced by newer ones before we read them."""
        return getattr(self.src, "dropped", 0)

    def drops(self) -> dict[str, int]:
        """The frame stream's drop counters by reason ({} for a source without them)."""
        stats = getattr(self.src, "stats", None)
        return stats.drops() if stats is not None and hasattr(stats, "drops") else {}

    def poll(self) -> list[Frame]:
        """Every frame available now (never blocks)."""
        out = []
        for _ in range(64):
            f = self.src.read(0.0)
            if f is None:
                break
            image = f.encoded if f.encoded is not None else f.image_bgr
            out.append(Frame(int(f.seq), self.to_vehicle_s(f.time_usec), image, 0.0))
        return out

    def close(self) -> None:
        """Close the underlying source (and its capture thread)."""
        self.src.close()


def open_source(spec: str, clock_usec=None, latency_s: float = 0.0):
    """--camera SPEC -> a visavoid.frames source. ``sim:HOST:PORT`` is the simulator's
    stream; an integer is a device index; anything else a file or URL for VideoCapture
    (a file is played back in real time, as a stand-in camera). clock_usec: for
    VideoCapture sources, the vehicle-clock estimate in us; latency_s: their exposure to
    delivery time, taken off their stamps (the sim stream carries capture times)."""
    from visavoid import frames

    if spec.startswith("sim:"):
        host, _, port = spec[4:].rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"expected sim:HOST:PORT, got {spec!r}")
        # frames stay JPEG until the detector decodes what it needs (MultiScaleDetector)
        return frames.SimStreamSource((host, int(port)), lazy=True)
    kw: dict = {"time_offset_usec": -round(latency_s * 1e6)}
    if clock_usec:
        kw["clock_usec"] = clock_usec
    if spec.isdigit():
        return frames.VideoCaptureSource(int(spec), **kw)
    if "://" not in spec and not Path(spec).is_file():
        raise ValueError(f"camera source not found: {spec}")
    # a file plays back as a live camera would: in real time, each frame stamped when due
    return frames.VideoCaptureSource(spec, playback=True, **kw)


# frames.csv keys of the 3-vectors (complog.FRAME_COLUMNS), F_L north, east, down
_POS_KEYS = ("pos_n_m", "pos_e_m", "pos_d_m")
_VEL_KEYS = ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")
_ACC_KEYS = ("acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2")
_VREF_KEYS = ("vref_n_m_s", "vref_e_m_s", "vref_d_m_s")
_ACMD_KEYS = ("acmd_n_m_s2", "acmd_e_m_s2", "acmd_d_m_s2")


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
        # mission state
        self.leg = 0
        self.phase = "wait"
        self.stop_profile: StopProfile | TransitProfile | None = None
        self.v_ref: np.ndarray | None = None
        #: north velocity reference while an avoiding leg ramps up from rest (after a
        #: transit leg), m/s; None at the cruise speed
        self.v_north_ramp: float | None = None
        self.prev_frame_t: float | None = None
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
        self.waypoint_events: list[tuple[int, float, np.ndarray]] = []
        self.frames_processed = 0
        self.frames_skipped = 0
        self.dropped_measurements = 0
        self.decode_ms = math.nan
        self.start_ned_m: np.ndarray | None = None
        # drop counts last written to the events log, and when (wall s)
        self._drops_logged: tuple[dict, dict] | None = None
        self._drops_log_wall = -math.inf
        self._signing_bad_since: float | None = None
        self.signing_error: str | None = None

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
            if self.phase == "wait":
                self._enter_leg_phase()
        elif self.was_offboard and self.phase in ("avoid", "stop", "transit") and self.link_up:
            # the pilot or a failsafe took the vehicle: respect it
            self._event("handover", f"vehicle left OFFBOARD for {new.name if new else new}")
            self.streaming = False
            self.exit_code = EXIT_PILOT
        elif self.phase == "hold" and new == px4.AUTO_LOITER:
            self.phase = "done"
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
        cam = self.source.drops() if hasattr(self.source, "drops") else {}
        mav = self.link.stats.drops()
        if self._drops_logged == (cam, mav):
            return
        quiet = not any(cam.values()) and not any(mav.values())
        if self._drops_logged is None and quiet and not force:
            return
        self._drops_logged = (cam, mav)
        self._event("camera_dropped", _counts_text(cam))
        self._event("mavlink_dropped", _counts_text(mav))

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
            self.hb = None
            self.v_ref = None
            if self.phase in ("avoid", "stop"):
                self.phase = "wait"
            self._event("link", "lost: stopped commanding; waiting for the vehicle")

    # ------------------------------------------------------------------ frames
    def process_frame(self, fr: Frame) -> None:
        """One camera frame -> avoider step -> one setpoint (see module docstring)."""
        t = fr.time_s
        self.frames_processed += 1
        if not self.link_up or self.phase == "done":
            return
        if self.start_ned_m is None and self.history.ready():
            try:
                self.start_ned_m = self.history.at(t).position_ned_m.copy()
                check_avoid_legs(self.m, self.start_ned_m)
            except StaleOwnShipError:
                self.start_ned_m = None
        wp = self.m.waypoints[self.leg]
        dt = 0.0 if self.prev_frame_t is None else max(0.0, t - self.prev_frame_t)
        self.prev_frame_t = t
        try:
            own = self.history.at(t, strict=True)
        except StaleOwnShipError:
            own = None
        row: dict[str, object] = {
            "seq": fr.seq,
            "t_s": t,
            "leg": self.leg,
            "decode_ms": self.decode_ms,
        }
        meas, step = [], None
        pos = vel = acc = None
        if self.phase in ("wait", "avoid") and wp.avoid:
            if self.v_ref is None:
                self.v_ref = np.array([self.m.cruise_speed_m_s, 0.0, 0.0])
            v_north, a_north = self._north_reference(dt)
            a_cmd = np.zeros(3)
            if own is not None:
                t0 = time.perf_counter()
                meas = self._measurements(fr.image)
                t1 = time.perf_counter()
                try:
                    step = self.avoider.step(own, meas, wp.position_ned_m)
                except InputError as e:  # never fly on bad input; keep the last reference
                    self._event("avoider_error", str(e))
                    step, meas = None, []
                row.update(
                    detect_ms=(t1 - t0) * MS_PER_S, avoid_ms=(time.perf_counter() - t1) * MS_PER_S
                )
            if step is not None:
                a_cmd = np.asarray(step.accel_cmd_ned_m_s2, dtype=float).copy()
                a_cmd[0] = 0.0
                self.v_ref = self.v_ref + a_cmd * dt
                self.v_ref[0] = v_north
                dev = self.v_ref - own.velocity_ned_m_s
                self.v_ref = own.velocity_ned_m_s + np.clip(
                    dev, -VREF_MAX_DEV_M_S, VREF_MAX_DEV_M_S
                )
            self.v_ref[0] = v_north
            a_cmd[0] = a_north
            vel, acc = self.v_ref.copy(), a_cmd
            if own is not None and own.position_ned_m[0] >= wp.position_ned_m[0]:
                self._waypoint_reached(fr, own)
        elif self.phase in ("wait", "stop", "transit", "hold"):
            if self.stop_profile is None and own is None and self.phase == "wait":
                # no own-ship state yet (the first frame): answer with a zero velocity,
                # which does nothing before OFFBOARD, so a lockstep sim is not kept waiting
                vel, acc = np.zeros(3), np.zeros(3)
            elif self.stop_profile is None and own is None:
                return
            elif self.stop_profile is None and wp.transit:
                # before OFFBOARD: hold where the vehicle is; the line starts with it
                self._begin_transit(own, t, hold=self.phase == "wait")
            elif self.stop_profile is None:
                self._begin_stop(own, t)
            prof = self.stop_profile
            if prof is not None:
                pos, vel, acc = prof.at(t)
            if prof is not None and own is not None and t < prof.t0_s + prof.duration_s:
                # along the profile: velocity + feed-forward with a soft position feedback
                # of our own; a position setpoint now would meet the vehicle the processing
                # latency further on and brake it with a jolt
                vel = vel + STOP_POS_GAIN_1_S * (pos - own.position_ned_m)
                pos = None
            if prof is not None and own is not None and self.phase in ("stop", "transit"):
                self._check_arrival(fr, own, t)
        sp = PositionTarget(
            time_boot_ms=math.ceil(t * MS_PER_S - 1e-6),
            position_m=None if pos is None else tuple(pos),
            velocity_m_s=None if vel is None else tuple(vel),
            accel_m_s2=None if acc is None else tuple(acc),
            target_system=1,
            target_component=1,
        )
        # mode commands go out before this frame's setpoint (deterministic in lockstep)
        self._lifecycle_commands(fr)
        self._send_setpoint(sp)
        latency_ms = (time.perf_counter() - fr.received_perf_s) * MS_PER_S
        self.latencies_ms.append(latency_ms)
        row.update(
            latency_ms=latency_ms,
            phase=PHASES[self.phase],
            n_meas=len(meas),
            cpu_s=time.process_time(),
            received_s=fr.received_perf_s,
        )
        if self.log is not None:
            self._log_frame(row, own, step, meas, vel, acc)

    def _measurements(self, image) -> list:
        from visavoid.types import PixelMeasurement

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
        for d in dets:
            u, v = float(d.u_px), float(d.v_px)
            # a centre fitted to a sphere cut by the border may fall outside the image:
            # the measurement model cannot use it (the track is only predicted)
            if not (math.isfinite(u) and math.isfinite(v) and cam.pixel_in_image(u, v)):
                self.dropped_measurements += 1
                continue
            out.append(PixelMeasurement(u, v, getattr(d, "sigma_px", None)))
        return out

    def _waypoint_reached(self, fr: Frame, own) -> None:
        wp = self.m.waypoints[self.leg]
        miss = own.position_ned_m - wp.position_ned_m
        self.waypoint_events.append((self.leg, fr.time_s, own.position_ned_m.copy()))
        self._event(
            "waypoint",
            f"leg {self.leg} reached at north {own.position_ned_m[0]:.2f} m, "
            f"cross-track miss {float(np.hypot(miss[1], miss[2])):.2f} m",
        )
        self.leg += 1
        if self.leg >= len(self.m.waypoints):
            self.leg = len(self.m.waypoints) - 1
            self._begin_stop(own, fr.time_s, at_current=True)
        elif self.m.waypoints[self.leg].transit:
            self._begin_transit(own, fr.time_s)
        elif not self.m.waypoints[self.leg].avoid:
            self._begin_stop(own, fr.time_s)
        else:
            self.phase = "avoid"

    def _enter_leg_phase(self) -> None:
        """On entering OFFBOARD: the phase of the current leg. A transit leg's line starts
        at the next frame from where the vehicle then is (the wait phase held it)."""
        wp = self.m.waypoints[self.leg]
        if wp.avoid:
            self.phase = "avoid"
        elif wp.transit:
            self.phase = "transit"
            self.stop_profile = None
        else:
            self.phase = "stop"

    def _north_reference(self, dt: float) -> tuple[float, float]:
        """(north velocity reference m/s, north acceleration feed-forward m/s²) on an
        avoiding leg: the cruise speed, or after a transit leg a ramp up to it at the
        mission's acceleration limit (a leg entered at rest does not ask for a step of
        the whole cruise speed)."""
        cruise = self.m.cruise_speed_m_s
        if self.v_north_ramp is None:
            return cruise, 0.0
        a = self.m.avoidance.accel_limit_m_s2
        self.v_north_ramp = min(cruise, self.v_north_ramp + a * dt)
        if self.v_north_ramp >= cruise:
            self.v_north_ramp = None
            return cruise, 0.0
        return self.v_north_ramp, a

    def _begin_transit(self, own, t: float, hold: bool = False) -> None:
        """Start the current (transit) leg's straight line from the vehicle's position,
        fading out the velocity it has; ``hold``: a zero-length line (hold here)."""
        end = own.position_ned_m.copy() if hold else self.m.waypoints[self.leg].position_ned_m
        self.stop_profile = TransitProfile(
            own.position_ned_m.copy(),
            np.array(end, dtype=float),
            t,
            self.m.transit_speed_m_s,
            self.m.transit_climb_rate_m_s,
            self.m.transit_descent_rate_m_s,
            v0_m_s=np.zeros(3) if hold else own.velocity_ned_m_s.copy(),
        )
        if not hold:
            self.phase = "transit"
            self._event(
                "phase",
                f"transit to {end.round(2).tolist()} in {self.stop_profile.duration_s:.1f} s",
            )

    def _begin_stop(self, own, t: float, at_current: bool = False) -> None:
        end = own.position_ned_m.copy() if at_current else self.m.waypoints[self.leg].position_ned_m
        d = end - own.position_ned_m
        L = float(np.linalg.norm(d))
        speed = float(own.velocity_ned_m_s @ d / L) if L > 1e-3 else 0.0
        v_perp = own.velocity_ned_m_s - (speed * d / L if L > 1e-3 else 0.0)
        self.stop_profile = StopProfile(
            own.position_ned_m.copy(), end.copy(), t, max(speed, 0.0), np.array(v_perp)
        )
        self.phase = "stop"
        self._event("phase", f"stop at {end.round(2).tolist()} in {L:.1f} m")

    def _check_arrival(self, fr: Frame, own, t: float) -> None:
        prof = self.stop_profile
        assert prof is not None
        err = float(np.linalg.norm(own.position_ned_m - prof.end_ned_m))
        speed = float(np.linalg.norm(own.velocity_ned_m_s))
        settled = err < ARRIVE_TOL_M and speed < ARRIVE_SPEED_M_S
        timeout = t > prof.t0_s + prof.duration_s + STOP_SETTLE_MAX_S
        if t >= prof.t0_s + prof.duration_s and (settled or timeout):
            self._event("arrived", f"final error {err:.2f} m, speed {speed:.2f} m/s")
            if self.phase == "transit" and self.leg + 1 < len(self.m.waypoints):
                self._next_leg_after_transit(own, t)
                return
            if self.m.hold_at_end:
                self.phase = "hold"
            else:
                self.phase = "done"
                self.exit_code = EXIT_OK

    def _next_leg_after_transit(self, own, t: float) -> None:
        """A transit leg settled at its waypoint: begin the next leg from rest."""
        self.waypoint_events.append((self.leg, t, own.position_ned_m.copy()))
        self.leg += 1
        self.stop_profile = None
        wp = self.m.waypoints[self.leg]
        if wp.avoid:
            self.phase = "avoid"
            self.v_ref = None
            self.v_north_ramp = max(0.0, float(own.velocity_ned_m_s[0]))
        elif wp.transit:
            self._begin_transit(own, t)
        else:
            self._begin_stop(own, t)

    def _lifecycle_commands(self, fr: Frame) -> None:
        self.frames_since_request += 1
        if self.phase == "hold":
            if self.hold_sent_frame is None or self.frames_since_request >= OFFBOARD_RETRY_FRAMES:
                self._set_mode(px4.AUTO_LOITER)
                self.hold_sent_frame = fr.seq
                self.frames_since_request = 0
            return
        if self.phase not in ("wait", "avoid", "stop", "transit") or self.mode == px4.OFFBOARD:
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
        if self.phase == "done" or self.exit_code == EXIT_PILOT:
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
    def _log_frame(self, row, own, step, meas, vel, acc) -> None:
        log = self.log
        if own is not None:
            r, p, y = R_to_euler(own.R_LB)
            _put3(row, _POS_KEYS, own.position_ned_m)
            _put3(row, _VEL_KEYS, own.velocity_ned_m_s)
            _put3(row, _ACC_KEYS, own.accel_ned_m_s2)
            row.update(roll_rad=r, pitch_rad=p, yaw_rad=y)
        if vel is not None:
            _put3(row, _VREF_KEYS, vel)
        if acc is not None:
            _put3(row, _ACMD_KEYS, acc)
        if step is not None:
            log_step(log, row, own, step, meas)
        log.frame(row)

    def _await_ownship(self, t_s: float) -> None:
        """Read MAVLink until a position sample stamped within STRICT_GUARD_S of ``t_s`` or
        later is in (at most OWNSHIP_WAIT_S of wall time). Messages on one socket arrive in
        the order sent, so then every sample of the earlier physics steps is in too, and
        the strict own-ship state at the frame does not depend on how the two streams'
        datagrams interleave (lockstep determinism)."""
        deadline = time.perf_counter() + OWNSHIP_WAIT_S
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
                if frames:
                    self.frames_skipped += len(frames) - 1
                    fr = frames[-1]
                    self._await_ownship(fr.time_s)
                    self.check_link()
                    fr.received_perf_s = received
                    self.process_frame(fr)
                    # drain what the vehicle sent meanwhile (the physics steps after our
                    # setpoint) now, off the next frame's latency path
                    self.handle_messages(self.link.poll())
        if self.stop_requested and self.link_up and self.was_offboard and self.phase != "done":
            self._set_mode(px4.AUTO_LOITER)
            self._event("stop", "signal: requested Hold and stopped commanding")
        skipped = self.frames_skipped + getattr(self.source, "dropped", 0)
        self.log_drops(force=True)
        cam = self.source.drops() if hasattr(self.source, "drops") else {}
        self._event(
            "exit",
            f"code {self.exit_code if self.exit_code is not None else 0}; "
            f"{self.frames_processed} frames processed, {skipped} skipped for newer ones; "
            f"camera frames dropped: {_counts_text(cam, nonzero=True)}; "
            f"MAVLink datagrams dropped: {_counts_text(self.link.stats.drops(), nonzero=True)}",
        )
        return self.exit_code if self.exit_code is not None else EXIT_OK


def _counts_text(counts: dict[str, int], nonzero: bool = False) -> str:
    """{'corrupt': 2, ...} -> 'corrupt=2 ...' (``nonzero``: only those > 0, 'none' if all 0)."""
    items = [(k, v) for k, v in counts.items() if v or not nonzero]
    return " ".join(f"{k}={v}" for k, v in items) if items else "none"


def log_step(log: CompanionLog, row: dict, own, step, meas) -> None:
    """Write an AvoiderStep's diagnostics (tracks, z-tests, assignments) to the log,
    unflushed: :meth:`CompanionLog.frame` writes the frame's row and flushes them all."""
    seq, t = row["seq"], row["t_s"]
    row["n_tracks"] = len(step.tracks)
    row["critical_track"] = -1 if step.critical_track_id is None else int(step.critical_track_id)
    if step.aiming_point_ned_m is not None:
        aim = step.aiming_point_ned_m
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
    for tr in step.tracks:
        rel = np.asarray(tr.position_rel_ned_m, dtype=float).tolist()
        var = np.diagonal(np.asarray(tr.covariance_ned_m2, dtype=float)).tolist()
        sig = [math.sqrt(v) if v >= 0 else (math.nan if math.isnan(v) else 0.0) for v in var]
        obs = np.asarray(tr.obstacle_position_ned_m, dtype=float).tolist()
        log.tracks.row(
            {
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

    from visavoid.frames import JpegImage
    from visavoid.types import OwnShipState, PixelMeasurement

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
    wp = mission.waypoints[0].position_ned_m
    for k in range(3):
        own = OwnShipState(k / 30.0, [k * 0.5, 0.0, wp[2]], [15.0, 0.0, 0.0], [0.0] * 3, np.eye(3))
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
    from visavoid.camera import CameraModel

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
            open_source(args.camera, vehicle_clock_usec, mission.camera_latency_s)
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
    from visavoid.detector import MultiScaleDetector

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
        f"camera frames dropped: {_counts_text(source.drops(), nonzero=True)}; "
        f"MAVLink datagrams dropped: {_counts_text(link.stats.drops(), nonzero=True)}",
        flush=True,
    )
    return code
