"""Frame-stream wire format: header round trip, fragmentation, and every fault kind."""

from __future__ import annotations

import struct

import pytest

from mavlink_bridge.framestream import (
    HEADER_LEN,
    MAGIC,
    VERSION,
    Encoding,
    FrameStreamError,
    Reassembler,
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


def test_sender_restart_resets():
    r = Reassembler()
    for s in (5000, 5001):
        assert r.feed(pack_frame(s, s, 8, 8, Encoding.JPEG, b"x")[0]) is not None
    f = r.feed(pack_frame(0, 0, 8, 8, Encoding.JPEG, b"y")[0])
    assert f is not None and f.seq == 0 and r.stats.restarts == 1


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
