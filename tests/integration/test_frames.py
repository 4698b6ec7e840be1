"""Frame sources: the sim stream over real loopback UDP, and OpenCV VideoCapture on a file."""

from __future__ import annotations

import math
import select
import socket
import time

import cv2
import numpy as np
import pytest

from mavlink_bridge.framestream import HEADER_LEN
from sim.camera.in_loop import FrameSender
from visavoid.vision.frames import (
    CaptureThread,
    Frame,
    FrameSource,
    SimStreamSource,
    VideoCaptureSource,
)


def _image(seed: int, w: int = 160, h: int = 120) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (228, 190, 150)
    img[h // 2 :] = (70, 110, 100)
    c = (int(rng.integers(20, w - 20)), int(rng.integers(20, h - 20)))
    cv2.circle(img, c, 12, (30, 30, 220), -1, cv2.LINE_AA)
    return img


@pytest.fixture()
def link():
    src = SimStreamSource(("127.0.0.1", 0))
    tx = FrameSender(src.address)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield src, tx, raw
    raw.close()
    tx.close()
    src.close()


def test_round_trip_header_intact_image_within_jpeg_error(link):
    src, tx, _ = link
    img = _image(1)
    tx.send(7, 123_456_789_012, img, 95)
    f = src.read(2.0)
    assert isinstance(f, Frame)
    assert (f.seq, f.time_usec, f.image_bgr.shape) == (7, 123_456_789_012, img.shape)
    err = np.abs(f.image_bgr.astype(int) - img.astype(int))
    assert err.mean() < 2.0 and np.percentile(err, 99) < 25
    assert src.stats.frames_delivered == 1 and src.stats.dropped() == 0


def test_full_resolution_chroma_keeps_a_tiny_sphere_sharp():
    """4:2:0 JPEG halves colour resolution; with chroma_444 a sphere 3 px across keeps its
    colour edge where it is (centre error ~0.01 px instead of ~0.1 px here)."""
    from visavoid.vision.detector import RedSphereDetector

    img = np.empty((120, 160, 3), np.uint8)
    img[:] = (228, 190, 150)
    cv2.circle(img, (80 * 16 + 5, 60 * 16 + 9), 24, (30, 30, 220), -1, cv2.LINE_AA, 4)
    err = {}
    for full in (False, True):
        tx = FrameSender(("127.0.0.1", 9), chroma_444=full)  # encode only, nothing sent
        try:
            dec = cv2.imdecode(np.frombuffer(tx.encode(img, 90), np.uint8), cv2.IMREAD_COLOR)
        finally:
            tx.close()
        (d,) = RedSphereDetector().detect(dec)
        err[full] = math.hypot(d.u_px - (80 + 5 / 16), d.v_px - (60 + 9 / 16))
    assert err[True] < 0.05 and err[True] < 0.5 * err[False]


def test_large_frame_is_fragmented_and_reassembled():
    src = SimStreamSource(("127.0.0.1", 0))
    tx = FrameSender(src.address, max_datagram=4000)
    try:
        img = np.random.default_rng(3).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        n = len(tx.datagrams(1, 5, img, 90))
        assert n > 5
        tx.send(1, 5, img, 90)
        f = src.read(2.0)
        assert f is not None and f.time_usec == 5 and src.stats.fragments_ok == n
    finally:
        tx.close()
        src.close()


def test_faults_dropped_and_counted_while_stream_goes_on(link):
    src, tx, raw = link
    dg = {s: tx.datagrams(s, 1000 * s, _image(s), 90)[0] for s in range(1, 9)}
    flipped = bytearray(dg[2])
    flipped[HEADER_LEN + 100] ^= 0xFF
    badver = bytearray(dg[3])
    badver[4] = 99
    sends = [
        dg[1],
        bytes(flipped),  # corrupt
        dg[2][: len(dg[2]) // 2],  # truncated
        bytes(badver),  # other version
        dg[4],
        dg[4],  # duplicate
        dg[3],  # out of order (4 already delivered)
        dg[6],
        dg[5],  # out of order
        dg[7],
    ]
    for d in sends:
        raw.sendto(d, src.address)
    got = []
    while (f := src.read(0.5)) is not None:
        got.append(f.seq)
    assert got == [1, 4, 6, 7]
    s = src.stats
    assert (s.corrupt, s.truncated, s.bad_version, s.duplicate, s.out_of_order) == (1, 1, 1, 1, 2)
    # undecodable payload with a valid header: counted as a decode error, stream continues
    from mavlink_bridge.framestream import Encoding, pack_frame

    (junk,) = pack_frame(8, 8000, 160, 120, Encoding.JPEG, b"not a jpeg at all")
    raw.sendto(junk, src.address)
    raw.sendto(tx.datagrams(9, 9000, _image(9), 90)[0], src.address)
    f = src.read(1.0)
    assert f is not None and f.seq == 9 and s.decode_errors == 1


def test_decode_gives_opencvs_pixels_and_rejects_a_cut_jpeg(link):
    """The stream decoder (simplejpeg) must see what ``cv2.imdecode`` sees, pixel for pixel,
    so the detector's accuracy figures carry over; a payload cut short inside a valid header
    is a decode error, not a half-grey frame."""
    from mavlink_bridge.framestream import Encoding, pack_frame
    from visavoid.vision.frames import decode_image

    src, tx, raw = link
    rng = np.random.default_rng(11)
    img = np.clip(_image(5).astype(int) + rng.normal(0, 4, (120, 160, 3)), 0, 255)
    jpg = tx.encode(img.astype(np.uint8), 90)
    ref = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    got = decode_image(jpg, Encoding.JPEG)
    assert got is not None and got.shape == ref.shape
    assert int(np.abs(got.astype(int) - ref).max()) == 0
    assert decode_image(jpg[: len(jpg) * 2 // 3], Encoding.JPEG) is None
    assert decode_image(b"", Encoding.JPEG) is None
    (cut,) = pack_frame(1, 1000, 160, 120, Encoding.JPEG, jpg[: len(jpg) * 2 // 3])
    raw.sendto(cut, src.address)
    raw.sendto(tx.datagrams(2, 2000, _image(2), 90)[0], src.address)
    f = src.read(1.0)
    assert f is not None and f.seq == 2 and src.stats.decode_errors == 1


def test_lazy_stream_hands_over_the_jpeg_and_still_drops_a_cut_one():
    """SimStreamSource(lazy=True), as the companion uses it: a frame comes still encoded
    (decoded in full only on demand, to OpenCV's pixels; at half scale to the DCT-scaled
    image), and a JPEG cut short is still dropped and counted before it reaches anyone."""
    from mavlink_bridge.framestream import Encoding, pack_frame
    from visavoid.vision.frames import JpegImage

    with SimStreamSource(("127.0.0.1", 0), lazy=True) as src, FrameSender(src.address) as tx:
        img = _image(3)
        jpg = tx.encode(img, 90)
        (cut,) = pack_frame(1, 1000, 160, 120, Encoding.JPEG, jpg[: len(jpg) * 2 // 3])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(cut, src.address)
        tx.send(2, 2000, img, 90)
        f = src.read(1.0)
        assert f is not None and f.seq == 2 and src.stats.decode_errors == 1
    assert f.image_bgr is None and isinstance(f.encoded, JpegImage)
    half, full = f.encoded.half_bgr(), f.encoded.bgr()
    assert half is not None and half.shape == (60, 80, 3)
    ref = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert full is not None and int(np.abs(full.astype(int) - ref).max()) == 0
    assert f.encoded.bgr() is full  # decoded once
    # the half-scale image is the full one averaged over 2x2 blocks, to JPEG error
    avg = cv2.resize(ref, (80, 60), interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(half.astype(int) - avg).mean() < 3.0
    assert JpegImage(jpg[:100], 160, 120).half_bgr() is None
    assert JpegImage(jpg, 161, 120).half_bgr() is None  # odd size: no half-scale image


def test_lazy_stream_decodes_a_repeated_restart_interval_once():
    """The lazy stream's half-scale decode goes through the stream's own
    HalfScaleJpegDecoder: a frame sent again (the same restart intervals) is taken from
    its cache, to the same pixels as decoding the JPEG whole."""
    from visavoid.vision.jpeg_half import decode_half

    with SimStreamSource(("127.0.0.1", 0), lazy=True) as src, FrameSender(src.address) as tx:
        img = _image(4, 160, 128)  # 8 bands of 16 rows: restart markers
        jpg = tx.encode(img, 90)
        for seq in (1, 2):
            tx.send(seq, seq * 1000, img, 90)
            f = src.read(1.0)
            assert f is not None and f.seq == seq
            assert np.array_equal(f.encoded.half_bgr(), decode_half(jpg, 160, 128))
        dec = src.half_decoder
        assert (dec.intervals_decoded, dec.intervals_reused, dec.frames_whole) == (8, 8, 0)


def test_read_latest_skips_a_backlog(link):
    src, tx, _ = link
    for seq in range(4):
        tx.send(seq, seq * 1000, _image(seq), 80)
    time.sleep(0.05)  # let the loopback deliver everything
    f = src.read_latest(1.0)
    assert f is not None and f.seq == 3 and src.skipped == 3
    assert src.read(0.05) is None
    tx.send(4, 4000, _image(4), 80)
    f = src.read_latest(1.0)  # nothing queued before: waits for the next one
    assert f is not None and f.seq == 4


def test_read_times_out_instead_of_blocking(link):
    src, _, _ = link
    t0 = time.monotonic()
    assert src.read(0.15) is None
    assert 0.1 < time.monotonic() - t0 < 1.0
    assert src.read(0.0) is None
    with pytest.raises(ValueError):
        src.read(float("nan"))


def test_bind_conflict_names_the_port():
    a = SimStreamSource(("127.0.0.1", 0))
    try:
        with pytest.raises(OSError, match=str(a.address[1])):
            SimStreamSource(a.address)
    finally:
        a.close()


def test_videocapture_reads_a_written_video(tmp_path):
    path = str(tmp_path / "clip.avi")
    fps = 20.0
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    assert vw.isOpened()
    imgs = [_image(s) for s in range(6)]
    for im in imgs:
        vw.write(im)
    vw.release()
    src: FrameSource
    with VideoCaptureSource(path, time_offset_usec=1_000_000) as src:
        frames = []
        while (f := src.read(0.5)) is not None:
            frames.append(f)
        assert src.ended
    assert len(frames) == 6
    assert [f.seq for f in frames] == list(range(6))
    for f, im in zip(frames, imgs, strict=True):
        assert f.image_bgr.shape == im.shape
        assert np.abs(f.image_bgr.astype(int) - im.astype(int)).mean() < 4
    dt = np.diff([f.time_usec for f in frames])
    assert np.allclose(dt, 1e6 / fps, atol=1000)
    assert abs(frames[0].time_usec - 1_000_000) <= 1000  # media time 0 + offset


def test_videocapture_plays_a_file_back_as_a_live_camera(tmp_path):
    """playback=True: frames are released at their media spacing in wall time and stamped
    by the given clock when they fell due (the vehicle clock, in the companion).

    The bounds hold however long the host stalls the test: a stall can only make a
    release later than its due time, never earlier, and a frame released late still
    carries its due time. (Comparing consecutive release times does not: a frame held up
    by a stall is followed at once by the next, which is already due.)"""
    path = str(tmp_path / "clip.avi")
    fps = 20.0
    n = 10
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    for s in range(n):
        vw.write(_image(s))
    vw.release()
    offset_us = 7_000_000_000  # a vehicle clock far from our monotonic one

    def clock() -> int:
        return time.monotonic_ns() // 1000 + offset_us

    with VideoCaptureSource(path, clock_usec=clock, playback=True) as src:
        start_us = time.monotonic_ns() // 1000  # before the first frame's release
        first = src.read(1.0)
        assert first is not None
        assert src.read(0.0) is None, "the second frame was released before it was due"
        frames, returned_us = [first], [time.monotonic_ns() // 1000]
        while (f := src.read(1.0)) is not None:
            frames.append(f)
            returned_us.append(time.monotonic_ns() // 1000)
        assert src.ended
    assert [f.seq for f in frames] == list(range(n))
    period_us = 1e6 / fps
    media_tol_us = 1000  # media positions come in whole milliseconds
    for i, (f, back_us) in enumerate(zip(frames, returned_us, strict=True)):
        due_earliest_us = start_us + i * period_us
        assert back_us >= due_earliest_us - media_tol_us, (
            f"frame {i} released {(due_earliest_us - back_us) / 1e3:.1f} ms before it was due"
        )
        stamp_us = f.time_usec - offset_us
        assert due_earliest_us - media_tol_us <= stamp_us <= back_us, (
            f"frame {i} time_usec is {(stamp_us - due_earliest_us) / 1e3:.1f} ms after "
            f"the earliest it could fall due, {(back_us - stamp_us) / 1e3:.1f} ms before it "
            "was returned: not stamped on the given clock when due"
        )
    # stamped when due, not when read: the stamps keep the media spacing (the median, as
    # a stall between the two clock reads of one release moves that one stamp)
    spacing_us = float(np.median(np.diff([f.time_usec for f in frames])))
    assert abs(spacing_us - period_us) < media_tol_us, (
        f"stamps {spacing_us / 1e3:.1f} ms apart, the media {period_us / 1e3:.1f} ms"
    )


def test_camera_latency_is_taken_off_video_stamps(tmp_path):
    """The mission's camera_latency_s: the companion's VideoCapture sources (live or
    playback) stamp each frame that much earlier; the sim stream is left as it is."""
    from visavoid.vision.sources import open_source

    path = str(tmp_path / "clip.avi")
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (160, 120))
    for s in range(2):
        vw.write(_image(s))
    vw.release()

    def clock() -> int:
        return 5_000_000  # a stopped vehicle clock: the stamp is clock - latency

    with open_source(path, clock, latency_s=0.08) as src:
        f = src.read(1.0)
    # (playback also takes off the microseconds between the frame falling due and its read)
    assert f is not None and abs(f.time_usec - (5_000_000 - 80_000)) < 1000, f.time_usec
    with open_source("sim:127.0.0.1:0", clock, latency_s=0.08) as sim:
        assert isinstance(sim, SimStreamSource)


def test_capture_thread_hands_over_the_newest_frame_and_counts_the_rest(tmp_path):
    """A reader slower than its camera gets the newest frame (not a stale queued one), the
    older ones are counted as dropped, select wakes on the descriptor when a frame
    waits, and the end of a file is reported once everything was read."""
    path = str(tmp_path / "clip.avi")
    n = 12
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (160, 120))
    for s in range(n):
        vw.write(_image(s))
    vw.release()
    with CaptureThread(VideoCaptureSource(path)) as cap:
        ready, _, _ = select.select([cap], [], [], 2.0)
        assert ready, "no wake-up while the capture thread had frames"
        got = []
        deadline = time.monotonic() + 5.0
        while not cap.ended and time.monotonic() < deadline:
            f = cap.read(0.5)
            if f is not None:
                got.append(f)
                time.sleep(0.02)  # a slow consumer: the file is read much faster
        assert cap.ended, "the end of the file was not reported"
        assert cap.read(0.0) is None
    seqs = [f.seq for f in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), seqs
    assert seqs[-1] == n - 1, f"the newest frame was not handed over: {seqs}"
    assert len(got) + cap.dropped == n, (len(got), cap.dropped)
    assert cap.dropped > 0, "a consumer 10x slower than the file dropped nothing"
    assert not cap._thread.is_alive()


def test_capture_thread_read_times_out_and_close_stops_it(tmp_path):
    """Nothing due (a file played back as a camera, its second frame a second away): read
    returns None after its timeout, and close ends the thread promptly."""
    path = str(tmp_path / "slow.avi")
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 1.0, (160, 120))
    for s in range(3):
        vw.write(_image(s))
    vw.release()
    cap = CaptureThread(VideoCaptureSource(path, playback=True), poll_s=0.02)
    try:
        assert cap.read(2.0) is not None
        t0 = time.monotonic()
        assert cap.read(0.1) is None
        assert 0.09 <= time.monotonic() - t0 < 0.6
    finally:
        t0 = time.monotonic()
        cap.close()
    assert not cap._thread.is_alive()
    assert time.monotonic() - t0 < 1.5


def test_bench_capture_runs_both_ways(capsys):
    from visavoid.bench import capture as bench_capture

    assert bench_capture.main(["--frames", "8", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines()[1:]}
    assert set(lines) == {"direct", "thread"}, out
    # playback hands every frame over to a loop that keeps up with it, either way
    assert all(ln.split()[1] == "8" for ln in lines.values()), out


def test_videocapture_bad_source_raises(tmp_path):
    with pytest.raises(OSError, match="cannot open"):
        VideoCaptureSource(str(tmp_path / "missing.avi"))


@pytest.mark.parametrize("lazy", [False, True])
def test_declared_size_that_is_not_the_jpegs_is_rejected_and_counted(lazy):
    """A frame declared 320x240 that holds a 640x480 JPEG (or the reverse) is dropped with a
    count (``size_mismatch``), not processed with no word; the stream goes on."""
    from mavlink_bridge.framestream import Encoding, pack_frame

    with SimStreamSource(("127.0.0.1", 0), lazy=lazy) as src, FrameSender(src.address) as tx:
        big = tx.encode(_image(1, 640, 480), 90)
        small = tx.encode(_image(2, 320, 240), 90)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for seq, (w, h, jpg) in enumerate([(320, 240, big), (640, 480, small)], start=1):
                for d in pack_frame(seq, seq * 33_333, w, h, Encoding.JPEG, jpg):
                    raw.sendto(d, src.address)
        tx.send(3, 3 * 33_333, _image(3, 320, 240), 90)
        f = src.read(2.0)
        assert f is not None and f.seq == 3
        assert src.stats.size_mismatch == 2 and src.stats.drops()["size_mismatch"] == 2
