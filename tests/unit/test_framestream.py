"""Frame-stream wire format: header round trip, fragmentation, and every fault kind."""

from __future__ import annotations

import struct

import pytest

from mavlink_bridge.framestream import (
    DROP_REASONS,
    HEADER_LEN,
    MAGIC,
    RESYNC_FRAMES,
    VERSION,
    Encoding,
    FrameStreamError,
    Reassembler,
    encoded_image_size,
    pack_frame,
    unpack_datagram,
)


def _payload(n: int, seed: int = 0) -> bytes:
    return bytes((i * 131 + seed * 7 + (i >> 8)) & 0xFF for i in range(n))


def test_header_round_trip_all_fields():
    p = _payload(1000)
    (d,) = pack_frame(4_000_000_123, 2**40 + 17, 640, 480, Encoding.JPEG, p)
    assert d[:4] == MAGIC and d[4] == VERSION and len(d) == HEADER_LEN + len(p)
    h, body = unpack_datagram(d)
    assert (h.seq, h.time_usec, h.width_px, h.height_px) == (4_000_000_123, 2**40 + 17, 640, 480)
    assert (h.encoding, h.frag_index, h.frag_count, h.total_len, h.frag_offset) == (
        Encoding.JPEG,
        0,
        1,
        1000,
        0,
    )
    assert body == p


def test_fragmentation_and_reassembly_in_any_order():
    p = _payload(10_000)
    ds = pack_frame(9, 123, 320, 240, Encoding.PNG, p, max_datagram=1044)
    assert len(ds) == 10 and all(len(d) <= 1044 for d in ds)
    r = Reassembler()
    order = [3, 0, 9, 1, 8, 2, 7, 4, 6]
    for i in order:
        assert r.feed(ds[i]) is None
    f = r.feed(ds[5])
    assert f is not None and f.payload == p and (f.seq, f.time_usec, f.encoding) == (9, 123, 2)
    assert r.stats.fragments_ok == 10 and r.stats.frames_delivered == 1 and r.stats.dropped() == 0


def test_corrupt_truncated_bad_version_are_counted_and_stream_goes_on():
    r = Reassembler()
    good = [pack_frame(s, s * 1000, 64, 48, Encoding.JPEG, _payload(300, s))[0] for s in range(6)]
    flipped = bytearray(good[1])
    flipped[HEADER_LEN + 10] ^= 0x40  # payload bit
    hdr_flip = bytearray(good[2])
    hdr_flip[12] ^= 0x01  # time_usec bit: caught by the CRC over the header
    badver = bytearray(good[3])
    badver[4] = VERSION + 1
    bad_magic = b"XXXX" + good[4][4:]
    assert r.feed(good[0]) is not None
    assert r.feed(bytes(flipped)) is None
    assert r.feed(bytes(hdr_flip)) is None
    assert r.feed(good[1][:-5]) is None  # truncated payload
    assert r.feed(good[1][:20]) is None  # shorter than the header
    assert r.feed(bytes(badver)) is None
    assert r.feed(bad_magic) is None
    assert r.feed(b"") is None
    s = r.stats
    assert (s.corrupt, s.truncated, s.bad_version) == (3, 3, 1)
    # the stream goes on: later good frames are delivered
    out = [r.feed(g) for g in good[4:]]
    assert [f.seq for f in out if f is not None] == [4, 5]


def test_duplicate_and_out_of_order_dropped():
    r = Reassembler()
    ds = {s: pack_frame(s, s, 8, 8, Encoding.JPEG, _payload(50, s))[0] for s in range(1, 6)}
    assert r.feed(ds[1]).seq == 1
    assert r.feed(ds[1]) is None  # duplicate of the delivered frame
    assert r.feed(ds[3]).seq == 3
    assert r.feed(ds[2]) is None  # older than the newest delivered: out of order
    assert r.feed(ds[4]).seq == 4
    assert (r.stats.duplicate, r.stats.out_of_order) == (1, 1)


def test_duplicate_fragment_and_abandoned_partial():
    r = Reassembler()
    a = pack_frame(10, 1, 8, 8, Encoding.JPEG, _payload(3000), max_datagram=1044)
    b = pack_frame(11, 2, 8, 8, Encoding.JPEG, _payload(200), max_datagram=1044)
    assert r.feed(a[0]) is None
    assert r.feed(a[0]) is None  # same fragment again
    assert r.stats.duplicate == 1
    assert r.feed(b[0]).seq == 11  # newer frame completes first: frame 10 is abandoned
    assert r.stats.late_frames == 1
    assert r.feed(a[1]) is None and r.stats.out_of_order == 1


def test_partial_timeout_and_bounded_memory():
    now = [0.0]
    r = Reassembler(partial_timeout_s=0.5, max_partials=3, clock=lambda: now[0])
    frames = [pack_frame(s, s, 8, 8, Encoding.JPEG, _payload(3000, s), 1044) for s in range(20)]
    for s in range(5):
        r.feed(frames[s][0])  # only first fragments: all stay partial
    assert len(r._partials) == 3 and r.stats.late_frames == 2
    now[0] = 1.0
    r.feed(frames[5][0])
    assert r.stats.late_frames == 5 and list(r._partials) == [5]
    for d in frames[5][1:]:
        f = r.feed(d)
    assert f is not None and f.seq == 5


def test_inconsistent_fragment_is_corrupt():
    r = Reassembler()
    a = pack_frame(3, 100, 8, 8, Encoding.JPEG, _payload(3000), 1044)
    b = pack_frame(3, 999, 8, 8, Encoding.JPEG, _payload(3000), 1044)  # same seq, other time
    r.feed(a[0])
    assert r.feed(b[1]) is None and r.stats.corrupt == 1


def test_sender_restart_is_followed_after_a_few_consistent_frames():
    r = Reassembler()
    for s in (5000, 5001):
        assert r.feed(pack_frame(s, s * 33_333, 8, 8, Encoding.JPEG, b"x")[0]) is not None
    got = [r.feed(pack_frame(s, s * 33_333, 8, 8, Encoding.JPEG, b"y")[0]) for s in range(5)]
    # the first RESYNC_FRAMES - 1 frames of the new place are outliers, then it is followed
    assert [f is not None for f in got] == [False] * (RESYNC_FRAMES - 1) + [True] * (
        5 - RESYNC_FRAMES + 1
    )
    assert r.stats.restarts == 1 and r.stats.outliers == RESYNC_FRAMES - 1
    assert got[-1].seq == 4


def _stream(seqs, period_us=33_333, t0_us=10**6):
    return [pack_frame(s, t0_us + s * period_us, 8, 8, Encoding.JPEG, b"z")[0] for s in seqs]


@pytest.mark.parametrize(
    "seq_off,time_off_us",
    [
        (900, 900 * 33_333),  # the spoof: 900 frames ahead, time consistent
        (1, 3_600 * 10**6),  # next seq, an hour ahead
        (1, -5 * 33_333),  # next seq, captured earlier
        (40, 100 * 10**6),  # a plausible seq, an implausible time
        (-5000, 0),  # far behind
        (2**31, 0),
    ],
)
def test_isolated_outlier_is_dropped_counted_and_never_moves_the_window(seq_off, time_off_us):
    r = Reassembler()
    real = _stream(range(100, 130))
    for d in real[:10]:
        assert r.feed(d) is not None
    seq = (109 + seq_off) % 2**32
    t = max(0, 10**6 + 109 * 33_333 + time_off_us)
    assert r.feed(pack_frame(seq, t, 8, 8, Encoding.JPEG, b"spoof")[0]) is None
    # every real frame after it is delivered, in order
    out = [r.feed(d) for d in real[10:]]
    assert [f.seq for f in out if f is not None] == list(range(110, 130))
    assert r.stats.outliers == 1 and r.stats.restarts == 0


def test_a_run_of_outliers_that_is_not_consistent_never_resyncs():
    import numpy as np

    rng = np.random.default_rng(7)
    r = Reassembler()
    real = _stream(range(0, 200))
    n_spoof = 0
    for d in real:
        assert r.feed(d) is not None
        for _ in range(3):  # three random frames between each pair of real ones
            seq = int(rng.integers(0, 2**32))
            t = int(rng.integers(0, 2**63))
            assert r.feed(pack_frame(seq, t, 8, 8, Encoding.JPEG, b"s")[0]) is None
            n_spoof += 1
    assert r.stats.frames_delivered == 200 and r.stats.restarts == 0
    assert r.stats.outliers + r.stats.out_of_order == n_spoof


def test_stream_moved_by_a_bad_frame_comes_back():
    # a bad frame that is plausible (seq + 50, time + 50 periods) moves the window; the
    # real stream, now behind it, is taken back after RESYNC_FRAMES frames
    r = Reassembler()
    real = _stream(range(0, 40))
    for d in real[:10]:
        r.feed(d)
    spoof = pack_frame(59, 10**6 + 59 * 33_333, 8, 8, Encoding.JPEG, b"s")[0]
    assert r.feed(spoof) is not None
    out = [r.feed(d) for d in real[10:]]
    assert [f is None for f in out[: RESYNC_FRAMES - 1]] == [True] * (RESYNC_FRAMES - 1)
    assert all(f is not None for f in out[RESYNC_FRAMES - 1 :])
    assert r.stats.restarts == 1


def test_drops_by_reason_names_every_counter():
    r = Reassembler()
    r.feed(b"junk")
    d = r.stats.drops()
    assert set(d) == set(DROP_REASONS) and d["truncated"] == 1 and sum(d.values()) == 1


def test_encoded_image_size_reads_jpeg_and_png_headers():
    import cv2
    import numpy as np

    img = np.zeros((48, 64, 3), np.uint8)
    for ext, enc in ((".jpg", Encoding.JPEG), (".png", Encoding.PNG)):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        b = buf.tobytes()
        assert encoded_image_size(b, enc) == (64, 48)
        assert encoded_image_size(b[:10], enc) is None
        assert encoded_image_size(b"\x00" * 100, enc) is None
    ok, buf = cv2.imencode(".jpg", img)
    assert encoded_image_size(buf.tobytes(), Encoding.PNG) is None


def test_fields_inconsistent_with_crc_recomputed_are_corrupt():
    # a well-formed CRC over nonsense fields (frag_index >= frag_count) is still rejected
    import zlib

    p = b"abc"
    head = struct.pack("<4sBBHIQHHHHIII", MAGIC, VERSION, 1, HEADER_LEN, 1, 1, 8, 8, 2, 1, 3, 0, 3)
    d = head + struct.pack("<I", zlib.crc32(p, zlib.crc32(head))) + p
    with pytest.raises(FrameStreamError) as e:
        unpack_datagram(d)
    assert e.value.kind == "corrupt"


@pytest.mark.parametrize(
    "kw",
    [
        dict(seq=-1),
        dict(seq=2**32),
        dict(time_usec=-5),
        dict(width_px=0),
        dict(height_px=70000),
        dict(encoding=9),
        dict(payload=b""),
        dict(max_datagram=HEADER_LEN),
        dict(max_datagram=70000),
    ],
)
def test_pack_rejects_bad_arguments(kw):
    args = dict(seq=1, time_usec=1, width_px=8, height_px=8, encoding=Encoding.JPEG, payload=b"abc")
    args.update(kw)
    with pytest.raises(ValueError):
        pack_frame(**args)
