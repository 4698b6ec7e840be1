"""Camera sources as the companion's loop uses them: ``--camera SPEC`` opened
(:func:`open_source`) and wrapped as a selectable, non-blocking poll of
:class:`Frame` s on the vehicle clock (:class:`StreamAdapter`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mavlink_bridge.units import US_PER_S

if TYPE_CHECKING:  # frames (OpenCV, simplejpeg) is imported lazily at run time
    from visavoid.vision.frames import JpegImage


@dataclass
class Frame:
    """A camera frame as the companion uses it: seq, capture time on the vehicle clock
    (s), the image (BGR (H, W, 3) uint8, or a :class:`visavoid.vision.frames.JpegImage` still
    to decode, from the sim stream), and the wall time (perf_counter s) it was received."""

    seq: int
    time_s: float
    image: np.ndarray | JpegImage
    received_perf_s: float


class StreamAdapter:
    """Wraps a :mod:`visavoid.vision.frames` source as ``fileno()`` + non-blocking ``poll()``.

    The sim stream is polled with ``read(0)`` when select says its socket is readable.
    A source without a socket (VideoCapture) is read on its own thread
    (:class:`visavoid.vision.frames.CaptureThread`), whose wake-up descriptor is selected on
    instead: the loop wakes as a frame arrives and never blocks in OpenCV. (The thread
    keeps only the newest frame, so a file must be played back in real time, as
    :func:`open_source` opens it, or most of its frames would be skipped.)
    ``to_vehicle_s``: capture time_usec -> vehicle-clock seconds. ``stamps_by_companion``:
    the frames are stamped on the companion's clock mapped to the vehicle's (a live camera
    or a file; True), not by the vehicle (the sim stream; False): the companion then
    waits for the clock sync before it uses them.
    """

    def __init__(self, source, to_vehicle_s=None, stamps_by_companion: bool = False):
        self.stamps_by_companion = stamps_by_companion
        from visavoid.vision.frames import CaptureThread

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
    """--camera SPEC -> a visavoid.vision.frames source. ``sim:HOST:PORT`` is the simulator's
    stream; an integer is a device index; anything else a file or URL for VideoCapture
    (a file is played back in real time, as a stand-in camera). clock_usec: for
    VideoCapture sources, the vehicle-clock estimate in us; latency_s: their exposure to
    delivery time, taken off their stamps (the sim stream carries capture times)."""
    from visavoid.vision import frames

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


__all__ = ["Frame", "StreamAdapter", "open_source"]
