"""The simulated camera in the loop: what the serve loop calls once per frame.

API (small on purpose)::

    cam = SimCamera(scenario, rng)                 # rng: seeded numpy Generator (sensor noise)
    frame = cam.render(truth)                      # truth: sim.vehicle.base.VehicleTruth
    frame.image_bgr, frame.time_usec, frame.truth  # truth: one SphereTruth per obstacle, then
                                                   # per distractor (kind tells them apart)
    sender = FrameSender(("127.0.0.1", 5600))
    sender.send(seq, frame.time_usec, frame.image_bgr, scenario.camera.jpeg_quality)
    sender.close()

Moving obstacles (``Obstacle.velocity_ned_m_s``) are drawn where they are at each frame's
capture time; the camera truth follows. The camera sits at the vehicle's centre of mass
(no lever arm), mounted with ``R_BC = euler(mount_rpy_deg)`` (F_C -> body FRD), so
``R_CL = (R_LB @ R_BC).T``. The capture time is the truth's ``time_s`` on the vehicle
clock, in whole microseconds. The schedule (``scenario.camera.rate_hz``) belongs to the
caller.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Container, Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from mavlink_bridge.framestream import DEFAULT_MAX_DATAGRAM, Encoding, pack_frame
from mavlink_bridge.jpeg_layout import BAND_PX
from mavlink_bridge.rotations import euler_to_quat, quat_to_R
from mavlink_bridge.units import US_PER_S
from sim.camera.jpeg_bands import BandJpegEncoder
from sim.camera.render import Calibration, Renderer, Sphere, SphereTruth
from sim.flights.fault_inject import CameraFaults, DistractorBoxes, FaultEvents
from sim.scenarios.scenario import CameraSpec, Scenario
from sim.vehicle.base import VehicleTruth

DEFAULT_FRAME_ADDR = ("127.0.0.1", 5600)


def mount_R_BC(cam: CameraSpec) -> np.ndarray:
    """(3, 3) R_BC (camera frame -> body FRD) from the scenario's mount roll/pitch/yaw, deg."""
    r, p, y = (math.radians(a) for a in cam.mount_rpy_deg)
    return quat_to_R(euler_to_quat(r, p, y))


@dataclass(frozen=True)
class RenderedFrame:
    """One camera frame. image_bgr: (H, W, 3) uint8. time_usec: capture time on the vehicle
    clock, us. truth: per sphere (obstacles in scenario order, then distractors) what the
    renderer drew, with the true distorted pixel projection of its centre."""

    image_bgr: np.ndarray
    time_usec: int
    truth: tuple[SphereTruth, ...]
    #: per 16-row band, a key naming its pixels when plain background (Renderer.band_keys)
    band_keys: tuple[Hashable | None, ...] | None = None
    #: bands left unpainted because the encoder holds their encoding (render(reused=...)):
    #: their pixels in image_bgr are undefined
    unpainted_bands: tuple[int, ...] = ()

    def obstacle_truth(self) -> tuple[SphereTruth, ...]:
        """Only the obstacles (kind == "obstacle")."""
        return tuple(t for t in self.truth if t.kind == "obstacle")


class SimCamera:
    """Renders the scenario's obstacles and distractors as the vehicle's camera sees them."""

    def __init__(
        self, scenario: Scenario, rng: np.random.Generator, events: FaultEvents | None = None
    ) -> None:
        cam = scenario.camera
        faults = scenario.faults
        self.calibration = Calibration.from_file(cam.calibration)
        # the true mount: the scenario's (the one the companion's mission believes) turned
        # by the [faults] mount error, F_C -> F_C' first (R_BC_true = R_BC @ R_err)
        er, ep, ey = (math.radians(a) for a in faults.mount_error_deg)
        self.R_BC = mount_R_BC(cam) @ quat_to_R(euler_to_quat(er, ep, ey))
        self.events = events or FaultEvents()
        if any(faults.mount_error_deg):
            rpy = list(faults.mount_error_deg)
            self.events.emit(0.0, "mount_error", f"roll/pitch/yaw {rpy} deg")
        self.camera_faults = (
            CameraFaults(faults, scenario.seed, self.events) if faults.camera_faults else None
        )
        self.boxes = None
        if faults.distractors:
            st = scenario.start
            self.boxes = DistractorBoxes(
                faults.distractors, st.position_ned_m, float(st.attitude_rad[2]), scenario.seed
            )
            for i, c in enumerate(self.boxes.centres_ned_m):
                self.events.emit(0.0, "distractor", f"box {i} at NED {np.round(c, 1).tolist()} m")
        self.spec = cam
        self.renderer = Renderer(
            self.calibration, noise_px=cam.noise_px, blur_px=cam.blur_px, rng=rng
        )
        # obstacles may move (constant velocity, position at t = 0 of the vehicle clock);
        # distractors are static
        self.spheres = tuple(
            Sphere(
                o.name,
                np.asarray(o.position_ned_m, float),
                o.radius_m,
                o.color_bgr,
                "obstacle",
                np.asarray(o.velocity_ned_m_s, float) if o.moving else None,
            )
            for o in scenario.obstacles
        ) + tuple(
            Sphere(
                o.name, np.asarray(o.position_ned_m, float), o.radius_m, o.color_bgr, "distractor"
            )
            for o in scenario.distractors
        )
        self._moving = any(s.moving for s in self.spheres)

    def spheres_at(self, t_s: float) -> tuple[Sphere, ...]:
        """The spheres where they are at vehicle-clock time t_s (s): moving obstacles at
        position + t_s * velocity, the static ones as they are."""
        if not self._moving:
            return self.spheres
        return tuple(s.at(t_s) for s in self.spheres)

    def R_CL(self, truth: VehicleTruth) -> np.ndarray:
        """(3, 3) rotation F_L -> F_C at this truth."""
        return (truth.R_LB @ self.R_BC).T

    def render(
        self, truth: VehicleTruth, reused: Container[Hashable] | None = None
    ) -> RenderedFrame:
        """Render the frame captured at ``truth.time_s`` from ``truth``'s pose. reused: the
        band keys the frame's encoder holds (:attr:`BandJpegEncoder.cached_bands`); those
        bands are not painted (``RenderedFrame.unpainted_bands``)."""
        r = self.renderer
        cf = self.camera_faults
        if cf is not None and cf.changes_image:  # pixels change after the render: no reuse
            reused = None
        R_CL = self.R_CL(truth)
        # each sphere where it is at this frame's capture time (the truth's time_s)
        at = self.spheres_at(truth.time_s)
        # the distractor boxes are drawn over the render: their rows are not plain
        # background, so those bands are painted and keyless; the others are reused as usual
        hulls = []
        if self.boxes is not None:
            hulls = self.boxes.hulls(R_CL, truth.position_ned_m, self.calibration)
        spans = DistractorBoxes.row_spans(hulls, self.calibration.height_px)
        img, spheres = r.render(R_CL, truth.position_ned_m, at, reused, BAND_PX, spans)
        DistractorBoxes.fill(img, hulls)
        if cf is not None and cf.changes_image:
            img = cf.apply(img, truth.time_s, truth.rates_frd_rad_s, self.R_BC, self.calibration)
            return RenderedFrame(img, round(truth.time_s * US_PER_S), tuple(spheres))
        return RenderedFrame(
            img,
            round(truth.time_s * US_PER_S),
            tuple(spheres),
            r.band_keys(BAND_PX),
            r.unpainted_bands,
        )


class FrameSender:
    """Sends frames as JPEG over UDP in the ``mavlink_bridge.framestream`` format.

    addr: (host, port) of the companion's frame receiver. Sending never blocks the vehicle
    side: a datagram the OS cannot take right now is dropped and counted in ``send_errors``.
    chroma_444: encode colour at full resolution (JPEG 4:4:4) instead of the usual 4:2:0.
    4:2:0 halves the colour resolution, which can wash the red out of spheres only a few
    pixels across (measured: 6 of 560 spheres 3-14 px across missed at noise 4 DN, none
    with 4:4:4) at the price of ~45% more bytes and ~0.5 ms more per encode and decode.
    """

    def __init__(
        self,
        addr: tuple[str, int] = DEFAULT_FRAME_ADDR,
        max_datagram: int = DEFAULT_MAX_DATAGRAM,
        chroma_444: bool = False,
    ) -> None:
        self.addr = addr
        self.max_datagram = max_datagram
        self.chroma_444 = chroma_444
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        except OSError:
            pass
        self.frames_sent = 0
        self.send_errors = 0
        self._encoder: BandJpegEncoder | None = None

    def encode(
        self,
        image_bgr: np.ndarray,
        jpeg_quality: int,
        band_keys: Sequence[Hashable | None] | None = None,
    ) -> bytes:
        """JPEG-encode a (H, W, 3) uint8 BGR image at quality 1..100, with a restart marker
        every 16 rows when the size allows; band_keys (RenderedFrame.band_keys) lets plain
        background bands be reused (:mod:`sim.camera.jpeg_bands`)."""
        h, w = image_bgr.shape[:2]
        return self.encoder(w, h, jpeg_quality).encode(image_bgr, band_keys)

    def encoder(self, width_px: int, height_px: int, jpeg_quality: int) -> BandJpegEncoder:
        """The banded encoder for frames of this size and quality (kept while they last)."""
        enc = self._encoder
        key = (width_px, height_px, jpeg_quality)
        if enc is None or (enc.width_px, enc.height_px, enc.quality) != key:
            enc = BandJpegEncoder(width_px, height_px, jpeg_quality, self.chroma_444)
            self._encoder = enc
        return enc

    def datagrams(
        self,
        seq: int,
        time_usec: int,
        image_bgr: np.ndarray,
        jpeg_quality: int,
        band_keys: Sequence[Hashable | None] | None = None,
    ) -> list[bytes]:
        """The datagrams ``send`` would send (for tests and fault injection)."""
        h, w = image_bgr.shape[:2]
        payload = self.encode(image_bgr, jpeg_quality, band_keys)
        return pack_frame(seq, time_usec, w, h, Encoding.JPEG, payload, self.max_datagram)

    def send(
        self,
        seq: int,
        time_usec: int,
        image_bgr: np.ndarray,
        jpeg_quality: int,
        band_keys: Sequence[Hashable | None] | None = None,
    ) -> int:
        """Encode and send one frame; seq: uint32 frame counter, time_usec: capture time on
        the vehicle clock. Returns the bytes sent (0 if the OS refused a datagram)."""
        return self.send_datagrams(
            self.datagrams(seq, time_usec, image_bgr, jpeg_quality, band_keys)
        )

    def send_datagrams(self, datagrams: list[bytes]) -> int:
        """Send one frame's datagrams (:meth:`datagrams`) -> bytes sent. A datagram the OS
        refuses is counted in ``send_errors`` and the rest of the frame dropped (0)."""
        sent = 0
        for d in datagrams:
            try:
                sent += self.sock.sendto(d, self.addr)
            except OSError:
                self.send_errors += 1
                return 0
        self.frames_sent += 1
        return sent

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def __enter__(self) -> FrameSender:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["DEFAULT_FRAME_ADDR", "FrameSender", "RenderedFrame", "SimCamera", "mount_R_BC"]
