"""``visavoid bench capture``: how late a camera frame reaches the companion's loop.

A video file written here is played back as a live camera (``VideoCaptureSource``,
``playback=True``: each frame falls due at its media time and is stamped then, as a live
camera's frame is stamped at grab). A loop shaped like the companion's waits in
``select`` on a UDP socket fed with 50 Hz telemetry, and reads the camera in one of two
ways:

* ``direct``: the source is read in the loop (``read(0.01)``, as the companion did before
  :class:`visavoid.vision.frames.CaptureThread`): the loop blocks in OpenCV (or in playback's
  sleep), and a frame waits for the next wake-up;
* ``thread``: the source is read by a ``CaptureThread`` and its descriptor is selected on.

Printed per way, over the same file and telemetry: the delay from a frame's stamp (when
it fell due) to the loop holding it, median / p90 / max ms, and the longest the loop was
kept from the telemetry socket (wall ms spent inside the camera read).
"""

from __future__ import annotations

import argparse
import select
import socket
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from visavoid.vision.frames import CaptureThread, VideoCaptureSource

TELEMETRY_HZ = 50.0


def _write_clip(path: Path, n: int, fps: float, width: int, height: int) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    if not vw.isOpened():
        raise OSError(f"cannot write {path}")
    for i in range(n):
        vw.write(np.full((height, width, 3), (3 * i) % 256, np.uint8))
    vw.release()


def _loop(path: Path, threaded: bool, rx: socket.socket) -> tuple[np.ndarray, float]:
    """One playback of the clip -> (delays stamp -> in hand, s; longest camera read, s)."""
    src = VideoCaptureSource(str(path), playback=True)
    cam = CaptureThread(src) if threaded else src
    delays, longest = [], 0.0
    try:
        while not cam.ended:
            fds = [rx, cam] if threaded else [rx]
            select.select(fds, [], [], 0.05)
            try:
                while rx.recv(2048):
                    pass
            except BlockingIOError:
                pass
            t0 = time.monotonic()
            f = cam.read(0.0 if threaded else 0.01)
            longest = max(longest, time.monotonic() - t0)
            if f is not None:
                delays.append(time.monotonic_ns() // 1000 - f.time_usec)
    finally:
        cam.close()
    return np.asarray(delays, float) / 1e6, longest


def main(argv: list[str] | None = None) -> int:
    """Entry point; prints the figures, returns 0."""
    ap = argparse.ArgumentParser(prog="visavoid bench capture", description=__doc__)
    ap.add_argument("--frames", type=int, default=90, help="frames in the clip")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=2, help="playbacks per way, interleaved")
    a = ap.parse_args(argv)
    if a.frames < 2 or a.fps <= 0 or a.repeats < 1:
        ap.error("need --frames >= 2, --fps > 0, --repeats >= 1")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    stop = threading.Event()

    def telemetry() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            while not stop.is_set():
                tx.sendto(b"\0" * 40, rx.getsockname())
                time.sleep(1.0 / TELEMETRY_HZ)

    sender = threading.Thread(target=telemetry, daemon=True)
    sender.start()
    print(
        f"visavoid bench capture: {a.frames} frames 640x480 MJPG at {a.fps:g} fps played "
        f"back as a live camera, telemetry at {TELEMETRY_HZ:g} Hz, {a.repeats} playbacks "
        f"per way ({a.frames * a.repeats * 2 / a.fps:.0f} s)",
        flush=True,
    )
    try:
        with tempfile.TemporaryDirectory() as tmp:
            clip = Path(tmp) / "clip.avi"
            _write_clip(clip, a.frames, a.fps, 640, 480)
            res: dict[str, tuple[list, float]] = {"direct": ([], 0.0), "thread": ([], 0.0)}
            for _ in range(a.repeats):
                for way in res:
                    d, longest = _loop(clip, way == "thread", rx)
                    acc, worst = res[way]
                    acc.extend(d.tolist())
                    res[way] = (acc, max(worst, longest))
    finally:
        stop.set()
        sender.join(timeout=1.0)
        rx.close()
    for way, (d, longest) in res.items():
        x = 1e3 * np.asarray(d)
        print(
            f"  {way:6s} {len(x):4d} frames: stamp -> in the loop median {np.median(x):5.2f} "
            f"p90 {np.percentile(x, 90):5.2f} max {x.max():5.2f} ms; "
            f"loop held in the camera read up to {1e3 * longest:5.2f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
