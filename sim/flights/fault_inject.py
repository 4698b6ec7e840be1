"""Fault injection on the vehicle side: what :mod:`sim.flights.faults` specifies, done.

Each part draws from its own Generator seeded with the flight's seed
(:func:`sim.flights.faults.fault_rng`), in the order the frames and messages occur, so a flight
with the same scenario and seed meets the same faults. Everything injected goes to a
:class:`FaultEvents` (``faults.csv`` in a recorded run: sim time s, fault, detail).

* :class:`CameraFaults`: per frame its fate (dropped, in bursts; or delivered after an
  extra delay), and the image changes (exposure step, motion blur).
* :class:`DistractorBoxes`: red boxes on the ground near the start heading, drawn into
  the frame after the spheres (they lie on the ground, far below anything the spheres
  could hide; they do not hide spheres either: drawn first where they overlap).
* :class:`TelemetryFaults`: what the companion's link sends: messages dropped, position
  noise and bias on LOCAL_POSITION_NED (the one the companion reads), attitude noise on ATTITUDE and
  ATTITUDE_QUATERNION. The GCS link and the logs keep the truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.rotations import R_to_quat, quat_to_R
from sim.camera.render import Calibration, project_camera_points
from sim.flights.faults import FaultSpec, fault_rng

#: streams of the offboard link a telemetry fault may drop or perturb
TELEMETRY_MESSAGES = (
    "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY", "HIGHRES_IMU",
    "GLOBAL_POSITION_INT", "TIMESYNC", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION",
    "SYSTEM_TIME", "POSITION_TARGET_LOCAL_NED", "HEARTBEAT",
)  # fmt: skip
#: the obstacles' red ("red" in sim.scenarios.scenario.COLORS_BGR)
DISTRACTOR_COLOR_BGR = (30, 30, 220)


class FaultEvents:
    """Where injected faults are recorded: ``emit(t_s, fault, detail)``; ``sink`` is set by
    whoever records them (None: counted only)."""

    def __init__(self, sink: Callable[[float, str, str], None] | None = None):
        self.sink = sink
        self.counts: dict[str, int] = {}

    def emit(self, t_s: float, fault: str, detail: str = "") -> None:
        """Record one injected fault at sim time ``t_s``."""
        self.counts[fault] = self.counts.get(fault, 0) + 1
        if self.sink is not None:
            self.sink(t_s, fault, detail)


class CameraFaults:
    """Frame drops (bursts), delivery jitter, exposure step and motion blur."""

    def __init__(self, spec: FaultSpec, seed: int, events: FaultEvents):
        self.spec = spec
        self.rng = fault_rng(seed, 1)
        self.events = events
        self._burst_left = 0
        self._exposure_logged = False

    @property
    def changes_image(self) -> bool:
        """Whether :meth:`apply` can change pixels (then no JPEG band may be reused)."""
        return self.spec.exposure_step != 1.0 or self.spec.motion_blur

    def fate(self, seq: int, t_s: float) -> float | None:
        """Frame ``seq`` captured at ``t_s``: None if it is dropped, else its extra delivery
        delay in s (0 .. frame_latency_jitter_s). One draw pair per frame, in order."""
        s = self.spec
        u_drop, u_delay = self.rng.random(2)
        if self._burst_left > 0:
            self._burst_left -= 1
            self.events.emit(t_s, "frame_drop", f"seq {seq} (burst)")
            return None
        if s.frame_drop_prob > 0 and u_drop < s.frame_drop_prob:
            self._burst_left = s.frame_drop_burst - 1
            self.events.emit(t_s, "frame_drop", f"seq {seq} (burst of {s.frame_drop_burst})")
            return None
        delay = float(u_delay) * s.frame_latency_jitter_s
        if delay > 0:
            self.events.emit(t_s, "frame_delay", f"seq {seq} {delay * 1e3:.2f} ms")
        return delay

    def apply(
        self,
        image: np.ndarray,
        t_s: float,
        rates_frd_rad_s: np.ndarray,
        R_BC: np.ndarray,
        cal: Calibration,
    ) -> np.ndarray:
        """The frame as the faulty camera delivers it: (H, W, 3) uint8 -> same."""
        s = self.spec
        out = image
        if s.motion_blur:
            w_C = R_BC.T @ np.asarray(rates_frd_rad_s, float)
            fx, fy = cal.camera_matrix[0, 0], cal.camera_matrix[1, 1]
            # a fixed direction's image motion at the centre: du/dt = -fx w_z, dv/dt = fy w_y
            du, dv = -fx * w_C[2] * s.exposure_s, fy * w_C[1] * s.exposure_s
            out = motion_blur(out, du, dv)
        if s.exposure_step != 1.0 and t_s + 1e-9 >= s.exposure_step_at_s:
            if not self._exposure_logged:
                self._exposure_logged = True
                self.events.emit(t_s, "exposure_step", f"gain {s.exposure_step:g}")
            out = cv2.convertScaleAbs(out, alpha=s.exposure_step)
        return out


def motion_blur(image: np.ndarray, du_px: float, dv_px: float) -> np.ndarray:
    """``image`` smeared along the pixel displacement (du, dv) over the exposure (a line
    kernel); unchanged below half a pixel."""
    length = math.hypot(du_px, dv_px)
    if length < 0.5:
        return image
    half = math.ceil(length / 2)
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    c = half
    n = max(2, math.ceil(length) + 1)
    for a in np.linspace(-0.5, 0.5, n):
        k[round(c + a * dv_px), round(c + a * du_px)] += 1.0
    k /= k.sum()
    return cv2.filter2D(image, -1, k, borderType=cv2.BORDER_REPLICATE)


class DistractorBoxes:
    """``n`` red boxes on the ground (down = 0 m, the home plane) near the route: seeded
    positions 60-700 m ahead along the start heading, up to 60 m either side; sides
    1.5-6 m, heights 1-4 m, random yaw. ``corners_ned_m``: (n, 8, 3). Drawn over the
    render (:meth:`hulls`, then :meth:`fill`); :meth:`row_spans` tells the renderer which
    rows they touch, so the other bands keep their JPEG reuse."""

    def __init__(self, n: int, start_ned_m, yaw_rad: float, seed: int):
        rng = fault_rng(seed, 3)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        boxes = []
        self.centres_ned_m = []
        for _ in range(n):
            along, side = rng.uniform(60.0, 700.0), rng.uniform(-60.0, 60.0)
            lx, ly, h = rng.uniform(1.5, 6.0), rng.uniform(1.5, 6.0), rng.uniform(1.0, 4.0)
            psi = rng.uniform(0.0, math.pi)
            cn = start_ned_m[0] + c * along - s * side
            ce = start_ned_m[1] + s * along + c * side
            self.centres_ned_m.append((cn, ce, 0.0))
            cp, sp = math.cos(psi), math.sin(psi)
            pts = []
            for dx, dy, dz in (
                (a, b, z) for z in (0.0, -h) for a in (-lx / 2, lx / 2) for b in (-ly / 2, ly / 2)
            ):
                pts.append((cn + cp * dx - sp * dy, ce + sp * dx + cp * dy, dz))
            boxes.append(pts)
        self.corners_ned_m = np.array(boxes, float).reshape(n, 8, 3)

    def hulls(self, R_CL: np.ndarray, p_cam_ned_m, cal: Calibration) -> list[np.ndarray]:
        """The outlines (convex hulls, (k, 1, 2) int32 px) of the boxes in view, in box order.
        A box with a corner less than 1 m in front of the camera is left out."""
        n = len(self.corners_ned_m)
        if n == 0:
            return []
        W, H = cal.width_px, cal.height_px
        rel = self.corners_ned_m.reshape(-1, 3) - np.asarray(p_cam_ned_m, float)
        p_C = rel @ np.asarray(R_CL, float).T  # all corners at once, (8n, 3)
        ahead = (p_C[:, 0] > 1.0).reshape(n, 8).all(axis=1)
        px = project_camera_points(p_C, cal).reshape(n, 8, 2)
        with np.errstate(invalid="ignore"):
            lo, hi = px.min(axis=1), px.max(axis=1)  # (n, 2) each
            show = (
                ahead
                & np.isfinite(px).all(axis=(1, 2))
                & (hi[:, 0] >= 0) & (lo[:, 0] < W) & (hi[:, 1] >= 0) & (lo[:, 1] < H)
            )  # fmt: skip
        return [cv2.convexHull(np.round(px[i]).astype(np.int32)) for i in np.flatnonzero(show)]

    @staticmethod
    def row_spans(hulls: list[np.ndarray], height_px: int) -> list[tuple[int, int]]:
        """Rows [y0, y1) each hull's drawing may touch (its anti-aliased edge included)."""
        spans = []
        for h in hulls:
            y = h[:, 0, 1]
            y0, y1 = max(0, int(y.min()) - 2), min(height_px, int(y.max()) + 3)
            if y0 < y1:
                spans.append((y0, y1))
        return spans

    @staticmethod
    def fill(image: np.ndarray, hulls: list[np.ndarray]) -> None:
        """Draw the box outlines ``hulls`` (:meth:`hulls`) red into ``image`` (in place)."""
        for h in hulls:
            cv2.fillConvexPoly(image, h, DISTRACTOR_COLOR_BGR, lineType=cv2.LINE_AA)

    def draw(self, image: np.ndarray, R_CL: np.ndarray, p_cam_ned_m, cal: Calibration) -> int:
        """Draw the boxes in view into ``image`` (in place) -> how many were drawn."""
        hulls = self.hulls(R_CL, p_cam_ned_m, cal)
        self.fill(image, hulls)
        return len(hulls)


def _small_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    """A random rotation matrix of small Gaussian angles (rad) about each axis."""
    rx, ry, rz = rng.normal(0.0, sigma_rad, 3)
    v = np.array([rx, ry, rz])
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


class TelemetryFaults:
    """Filter for the messages the shim sends on the companion's link: ``apply(msg, t_s)``
    -> the message to send (perturbed, or the same) or None (dropped)."""

    def __init__(self, spec: FaultSpec, seed: int, events: FaultEvents):
        self.spec = spec
        self.rng = fault_rng(seed, 2)
        self.events = events
        bias_dir = self.rng.uniform(0.0, 2.0 * math.pi)
        self.bias_ned_m = (
            np.array([math.cos(bias_dir), math.sin(bias_dir), 0.0]) * spec.position_bias_m
        )
        self.sigma_att_rad = math.radians(spec.attitude_noise_deg)
        if spec.position_bias_m > 0 or spec.position_noise_m > 0 or spec.attitude_noise_deg > 0:
            events.emit(
                0.0,
                "ownship_noise",
                f"position bias NED {np.round(self.bias_ned_m, 3).tolist()} m, position noise "
                f"{spec.position_noise_m:g} m, attitude noise {spec.attitude_noise_deg:g} deg "
                "(per sample, Gaussian)",
            )

    def apply(self, msg, t_s: float):
        """One outgoing message -> what the companion's link sends (None: dropped)."""
        name = msg.get_type()
        if name not in TELEMETRY_MESSAGES:
            return msg
        s = self.spec
        if s.telemetry_drop_prob > 0 and self.rng.random() < s.telemetry_drop_prob:
            self.events.emit(t_s, "telemetry_drop", name)
            return None
        if name == "LOCAL_POSITION_NED" and (s.position_noise_m > 0 or s.position_bias_m > 0):
            d = self.bias_ned_m + self.rng.normal(0.0, s.position_noise_m, 3)
            return mavlink2.MAVLink_local_position_ned_message(
                msg.time_boot_ms, msg.x + d[0], msg.y + d[1], msg.z + d[2], msg.vx, msg.vy, msg.vz
            )
        if name == "ATTITUDE_QUATERNION" and self.sigma_att_rad > 0:
            R = quat_to_R(np.array([msg.q1, msg.q2, msg.q3, msg.q4]))
            q = R_to_quat(R @ _small_rotation(self.rng, self.sigma_att_rad)).tolist()
            return mavlink2.MAVLink_attitude_quaternion_message(
                msg.time_boot_ms, *q, msg.rollspeed, msg.pitchspeed, msg.yawspeed,
                list(msg.repr_offset_q),
            )  # fmt: skip
        if name == "ATTITUDE" and self.sigma_att_rad > 0:
            dr, dp, dy = self.rng.normal(0.0, self.sigma_att_rad, 3)
            return mavlink2.MAVLink_attitude_message(
                msg.time_boot_ms, msg.roll + dr, msg.pitch + dp, msg.yaw + dy,
                msg.rollspeed, msg.pitchspeed, msg.yawspeed,
            )  # fmt: skip
        return msg
