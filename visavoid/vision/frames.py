"""Frame sources: where the companion's images come from, behind one small interface.

* :class:`SimStreamSource` receives the simulator's JPEG-over-UDP stream
  (``mavlink_bridge.framestream``); each frame carries its capture time on the vehicle clock.
* :class:`VideoCaptureSource` wraps ``cv2.VideoCapture`` for a real camera (device index),
  a video file or a URL. Timestamps: for files, the media position (CAP_PROP_POS_MSEC) plus
  ``time_offset_usec``; for devices and streams, the ``clock_usec`` callable at the moment the
  frame was grabbed (pass a vehicle-clock estimate, e.g. from TIMESYNC, to put real frames on
  the vehicle clock; the default is the local monotonic clock).

Both implement :class:`FrameSource`: ``read(timeout_s)`` returns the next :class:`Frame` or
None when nothing arrived within the timeout, so the companion is never blocked forever.
:class:`CaptureThread` reads a source without a socket (VideoCapture) on its own thread,
keeping the newest frame, so a live camera's frames are neither stale nor late-stamped and
the companion can ``select`` on it.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import simplejpeg

from mavlink_bridge.framestream import Encoding, Reassembler, StreamStats, encoded_image_size
from visavoid.vision.jpeg_half import HalfScaleJpegDecoder, decode_half

DEFAULT_FRAME_PORT = 5600
_RECV_BYTES = 65536


@dataclass(frozen=True)
class Frame:
    """One image. image_bgr: (H, W, 3) uint8, or None when the frame comes still encoded
    (``encoded``: a :class:`JpegImage`, from ``SimStreamSource(lazy=True)``). time_usec:
    capture time, us (vehicle clock for the sim stream; see the module docstring for
    VideoCapture). seq: frame counter (sender's for the stream, 0-based read count for
    VideoCapture). source: a short description."""

    image_bgr: np.ndarray | None
    time_usec: int
    seq: int
    source: str
    encoded: JpegImage | None = None


class FrameSource(Protocol):
    """Anything that yields timestamped frames."""

    def read(self, timeout_s: float) -> Frame | None:
        """Next frame, or None if none arrived within ``timeout_s`` (s, >= 0) or the source
        has ended. Never blocks longer than about ``timeout_s``."""
        ...

    def close(self) -> None:
        """Release the device/socket."""
        ...


class SimStreamSource:
    """Receives the simulator's frame stream on UDP ``bind`` = (host, port); port 0 lets the
    OS choose (see :attr:`address`). Bad datagrams are dropped and counted in :attr:`stats`
    (a :class:`~mavlink_bridge.framestream.StreamStats`; ``stats.drops()`` by reason); frames
    come out in sequence order, the newest complete frame winning over older incomplete
    ones. A frame whose image is not the size its header declares is dropped
    (``size_mismatch``) before it is decoded, and so is one with no readable image header
    (``decode_errors``).

    lazy: JPEG frames come still encoded (``Frame.encoded``, ``image_bgr`` None), checked
    by a half-scale decode (which finds a cut or corrupt JPEG as a full one would), so that
    a :class:`visavoid.vision.detector.MultiScaleDetector` decodes only what it needs. The
    half-scale decode reuses the restart intervals the stream repeats
    (:class:`visavoid.vision.jpeg_half.HalfScaleJpegDecoder`, the same pixels)."""

    def __init__(
        self,
        bind: tuple[str, int] = ("127.0.0.1", DEFAULT_FRAME_PORT),
        partial_timeout_s: float = 1.0,
        rcvbuf_bytes: int = 4 * 1024 * 1024,
        lazy: bool = False,
    ) -> None:
        self.lazy = bool(lazy)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        except OSError:
            pass
        try:
            self.sock.bind(bind)
        except OSError as e:
            self.sock.close()
            raise OSError(f"frame stream: cannot bind UDP {bind[0]}:{bind[1]}: {e}") from None
        self._reasm = Reassembler(partial_timeout_s=partial_timeout_s)
        #: frames decoded but passed over by :meth:`read_latest`
        self.skipped = 0
        #: lazy: the half-scale decoder of this stream's frames (it reuses the restart
        #: intervals the stream repeats; :mod:`visavoid.vision.jpeg_half`)
        self.half_decoder = HalfScaleJpegDecoder()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    @property
    def stats(self) -> StreamStats:
        """Drop/delivery counters (decode failures are in ``decode_errors``)."""
        return self._reasm.stats

    def read(self, timeout_s: float) -> Frame | None:
        """Next complete, decodable frame, or None after ``timeout_s`` seconds."""
        if not timeout_s >= 0 or not math.isfinite(timeout_s):
            raise ValueError(f"timeout_s must be a finite number >= 0, got {timeout_s}")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                if remaining <= 0:
                    self.sock.setblocking(False)
                else:
                    self.sock.settimeout(remaining)
                data = self.sock.recv(_RECV_BYTES)
            except (BlockingIOError, TimeoutError, InterruptedError):
                return None
            except OSError:  # e.g. ICMP errors surfacing on some platforms: keep going
                if time.monotonic() >= deadline:
                    return None
                continue
            ef = self._reasm.feed(data)
            if ef is None:
                continue
            size = encoded_image_size(ef.payload, ef.encoding)
            if size is None:
                self.stats.decode_errors += 1
                continue
            if size != (ef.width_px, ef.height_px):
                self.stats.size_mismatch += 1
                continue
            even = ef.width_px % 2 == 0 and ef.height_px % 2 == 0
            if self.lazy and ef.encoding == Encoding.JPEG and even:
                enc = JpegImage(ef.payload, ef.width_px, ef.height_px, self.half_decoder)
                if enc.half_bgr() is None:
                    self.stats.decode_errors += 1
                    continue
                return Frame(None, ef.time_usec, ef.seq, "sim-stream", enc)
            img = self._decode(ef.payload, ef.encoding)
            if img is None or img.shape[1] != ef.width_px or img.shape[0] != ef.height_px:
                self.stats.decode_errors += 1
                continue
            return Frame(img, ef.time_usec, ef.seq, "sim-stream")

    def read_latest(self, timeout_s: float) -> Frame | None:
        """The newest complete frame: everything already queued is read without waiting and
        older complete frames are skipped (counted in :attr:`skipped`); if nothing is
        queued, waits like :meth:`read`. For real-time use when processing falls behind."""
        newest = None
        while (f := self.read(0.0)) is not None:
            if newest is not None:
                self.skipped += 1
            newest = f
        return newest if newest is not None else self.read(timeout_s)

    @staticmethod
    def _decode(payload: bytes, encoding: int) -> np.ndarray | None:
        return decode_image(payload, encoding)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def __enter__(self) -> SimStreamSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def decode_image(payload: bytes, encoding: int) -> np.ndarray | None:
    """A frame payload -> (H, W, 3) uint8 BGR image, or None if it is not a valid image of
    that encoding.

    JPEG goes through simplejpeg (libjpeg-turbo, accurate integer IDCT and smooth chroma
    upsampling: the same pixels as ``cv2.imdecode``, in about half the time, because OpenCV's
    decoder adds its own copies and conversions). ``strict``: a JPEG libjpeg can only
    partly recover (truncated or corrupt data) is rejected, not returned half grey."""
    if encoding == Encoding.JPEG:
        try:
            return simplejpeg.decode_jpeg(payload, colorspace="BGR", strict=True)
        except ValueError:
            return None
    if encoding == Encoding.PNG:
        try:
            return cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            return None
    return None


class JpegImage:
    """A JPEG frame decoded on demand, at full or half resolution, each at most once
    (:class:`visavoid.vision.detector.MultiScaleDetector` decodes only what it needs).

    width_px, height_px: the frame's size (from the stream header). Decoding is strict,
    as in :func:`decode_image`: a JPEG libjpeg can only partly recover gives None. The
    half-scale decode entropy-decodes all of the data, so it already finds a cut or
    corrupt JPEG."""

    __slots__ = ("_decoder", "_full", "_half", "half_intervals", "height_px", "payload", "width_px")

    def __init__(
        self,
        payload: bytes,
        width_px: int,
        height_px: int,
        decoder: HalfScaleJpegDecoder | None = None,
    ) -> None:
        self.payload = payload
        self.width_px = int(width_px)
        self.height_px = int(height_px)
        self._decoder = decoder  # the stream's half-scale decoder (it caches across frames)
        self._half: np.ndarray | bool | None = False  # False: not decoded yet
        self._full: np.ndarray | bool | None = False
        #: after half_bgr(): the frame's restart intervals, top to bottom (equal bands of
        #: rows; equal bytes, equal pixels), or None if it was decoded whole
        self.half_intervals: list[bytes] | None = None

    def half_bgr(self) -> np.ndarray | None:
        """(H/2, W/2, 3) uint8 BGR by libjpeg's 1/2 DCT scaling, or None."""
        if self._half is False:
            dec = self._decoder
            if dec is None:
                self._half = decode_half(self.payload, self.width_px, self.height_px)
            else:
                self._half, self.half_intervals = dec.decode_intervals(
                    self.payload, self.width_px, self.height_px
                )
        return self._half  # type: ignore[return-value]

    def bgr(self) -> np.ndarray | None:
        """(H, W, 3) uint8 BGR (:func:`decode_image`), or None."""
        if self._full is False:
            img = decode_image(self.payload, Encoding.JPEG)
            ok = img is not None and img.shape == (self.height_px, self.width_px, 3)
            self._full = img if ok else None
        return self._full  # type: ignore[return-value]


def _monotonic_usec() -> int:
    return time.monotonic_ns() // 1000


class VideoCaptureSource:
    """Frames from ``cv2.VideoCapture(source)``: an int device index, a file path or a URL.

    Files are timestamped by their media position (plus ``time_offset_usec``) and read as
    fast as asked, for offline work; with ``playback=True`` a file stands in for a live
    camera instead: each frame is released at its media position after the first one (in
    wall time) and stamped on the ``clock_usec()`` clock at that moment, even if read
    later. Live sources are stamped by ``clock_usec()`` at grab time (all plus
    ``time_offset_usec``). A live source that delivers nothing is retried until
    ``timeout_s`` passes; a file that has ended returns None (and :attr:`ended` becomes
    True).
    """

    def __init__(
        self,
        source: int | str,
        clock_usec: Callable[[], int] = _monotonic_usec,
        time_offset_usec: int = 0,
        playback: bool = False,
    ) -> None:
        self.source = source
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            self.cap.release()
            raise OSError(f"VideoCapture: cannot open {source!r}")
        self.is_file = isinstance(source, str) and "://" not in source
        self.playback = bool(playback) and self.is_file
        self.clock_usec = clock_usec
        self.time_offset_usec = int(time_offset_usec)
        self.ended = False
        self._n = 0
        # playback: the grabbed frame not yet due (image, media time us), and the wall
        # time (s, monotonic) and media time (us) of the first frame
        self._held: tuple[np.ndarray, int] | None = None
        self._t0: tuple[float, int] | None = None

    def read(self, timeout_s: float) -> Frame | None:
        """Next frame or None (end of file, or nothing from a live source within timeout_s;
        in playback, no frame due within timeout_s).

        Note: OpenCV's own read may block for a device's frame period; the timeout bounds
        the retries, not a single OpenCV call."""
        if self.ended:
            return None
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        if self.playback:
            return self._read_playback(deadline)
        while True:
            got = self._grab()
            if got is not None:
                img, t = got
                if self.is_file:
                    t = self._media_usec()
                return self._frame(img, t + self.time_offset_usec)
            if self.is_file:
                self.ended = True
                return None
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.002)

    def _grab(self) -> tuple[np.ndarray, int] | None:
        """(BGR image, clock_usec() at grab) of the next frame, or None."""
        if not self.cap.grab():
            return None
        t = self.clock_usec()
        ok, img = self.cap.retrieve()
        if not ok or img is None:
            return None
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return img, t

    def _media_usec(self) -> int:
        return round(self.cap.get(cv2.CAP_PROP_POS_MSEC) * 1000.0)

    def _frame(self, img: np.ndarray, t_usec: int) -> Frame:
        f = Frame(img, int(t_usec), self._n, str(self.source))
        self._n += 1
        return f

    def _read_playback(self, deadline: float) -> Frame | None:
        if self._held is None:
            got = self._grab()
            if got is None:
                self.ended = True
                return None
            self._held = (got[0], self._media_usec())
        img, media_us = self._held
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = (now, media_us)
        due = self._t0[0] + (media_us - self._t0[1]) / 1e6
        if due > deadline:
            return None
        if due > now:
            time.sleep(due - now)
        self._held = None
        # stamped when it was due (its capture time, had the file been a camera), not when
        # the caller came for it
        late_us = round((time.monotonic() - due) * 1e6)
        return self._frame(img, self.clock_usec() - late_us + self.time_offset_usec)

    def close(self) -> None:
        """Release the capture."""
        self.cap.release()

    def __enter__(self) -> VideoCaptureSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CaptureThread:
    """A :class:`FrameSource` read on its own thread, keeping only the newest frame.

    For sources without a socket to select on (``VideoCaptureSource``): OpenCV's read
    blocks for up to a frame period, and a device queues frames it delivered while
    nobody read (V4L2 keeps several buffers), so a frame read late is both stale and, as
    live frames are stamped at grab time, stamped late. Here a thread reads the source
    as fast as it delivers, stamping each frame at grab; the caller gets the newest one
    (older ones are counted in :attr:`dropped`) and can ``select`` on :meth:`fileno`,
    which is readable while a frame waits, so its loop never blocks on the camera.

    poll_s: the longest single ``read`` on the thread (how soon :meth:`close` returns).
    """

    def __init__(self, source: FrameSource, poll_s: float = 0.05) -> None:
        self.src = source
        self.poll_s = float(poll_s)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._stop = threading.Event()
        #: frames replaced by a newer one before they were read
        self.dropped = 0
        #: the source has ended (a file at its end) and every frame was read
        self.ended = False
        self._src_ended = False
        #: an exception the source raised on the thread (re-raised by :meth:`read`)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)
        self._thread.start()

    def fileno(self) -> int:
        """Descriptor that is readable while a frame (or the end) waits to be read."""
        return self._wake_r.fileno()

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame, waiting up to ``timeout_s`` for one; None if none came (or the
        source ended: then :attr:`ended` is True)."""
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        while True:
            with self._lock:
                f, self._latest = self._latest, None
                if self.error is not None:
                    raise self.error
                if f is None and self._src_ended:
                    self.ended = True
                self._drain_wake()
            if f is not None or self.ended:
                return f
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            select.select([self._wake_r], [], [], left)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                f = self.src.read(self.poll_s)
                if f is None:
                    if getattr(self.src, "ended", False):
                        with self._lock:
                            self._src_ended = True
                        self._wake()
                        return
                    continue
                with self._lock:
                    if self._latest is not None:
                        self.dropped += 1
                    self._latest = f
                self._wake()
        except Exception as e:  # e.g. a device unplugged: the reader sees it on read()
            with self._lock:
                self.error = e
            self._wake()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\x00")
        except (BlockingIOError, OSError):
            pass  # a wake-up is already pending, or we are closing

    def close(self) -> None:
        """Stop the thread (within about ``poll_s`` plus one OpenCV read) and close the
        source."""
        self._stop.set()
        self._thread.join(timeout=self.poll_s + 2.0)
        self.src.close()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> CaptureThread:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = [
    "DEFAULT_FRAME_PORT",
    "CaptureThread",
    "Frame",
    "FrameSource",
    "JpegImage",
    "SimStreamSource",
    "VideoCaptureSource",
    "decode_image",
]
