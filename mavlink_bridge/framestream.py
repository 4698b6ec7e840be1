"""Camera-frame stream wire format: one encoded image per UDP datagram, fragmented if it must be.

Shared by the sender (``sim.camera.in_loop``) and the receiver (``visavoid.vision.frames``); imports
neither. Every datagram is a fixed 44-byte little-endian header followed by a payload slice::

    offset size field
    0      4    magic          b"VAVF"
    4      1    version        1
    5      1    encoding       1 = JPEG, 2 = PNG (Encoding)
    6      2    header_len     44 (lets a later version append fields)
    8      4    seq            uint32 frame sequence number (all fragments of a frame share it)
    12     8    time_usec      uint64 capture time on the vehicle clock (time since boot), us
    20     2    width_px       image width
    22     2    height_px      image height
    24     2    frag_index     0 .. frag_count-1
    26     2    frag_count     >= 1
    28     4    total_len      bytes of the whole encoded image
    32     4    frag_offset    byte offset of this fragment's payload within the image
    36     4    payload_len    bytes of payload in this datagram
    40     4    crc32          zlib.crc32 of header bytes 0..39 followed by the payload

The CRC covers header and payload, so a flipped bit anywhere is caught as ``corrupt``; a short
datagram is ``truncated``. :class:`Reassembler` turns datagrams back into whole frames and drops,
and counts, everything that cannot be delivered in order (see its docstring for the policy),
including frames whose sequence number or capture time jumps implausibly far (``outliers``): one
such frame never moves the stream's window, a stream that keeps coming from a new place is
accepted after :data:`RESYNC_FRAMES` consistent frames. :func:`encoded_image_size` reads an
encoded image's own size, so a receiver can reject a frame whose header declares another.
"""

from __future__ import annotations

import struct
import time
import zlib
from dataclasses import dataclass, field
from enum import IntEnum

MAGIC = b"VAVF"
VERSION = 1
HEADER_FMT = "<4sBBHIQHHHHIIII"
HEADER_LEN = struct.calcsize(HEADER_FMT)  # 44
_CRC_OFFSET = HEADER_LEN - 4
#: Largest UDP payload over IPv4 (65535 - 8 UDP - 20 IP).
MAX_UDP_PAYLOAD = 65507
#: Default datagram budget: one datagram per frame on loopback for typical JPEGs.
DEFAULT_MAX_DATAGRAM = 65000
#: Frames a sequence number may lie ahead of (or behind) the newest delivered one: further
#: is an outlier (3 s of frames at 30 Hz; a real gap that long resyncs, see RESYNC_FRAMES).
MAX_SEQ_JUMP = 90
#: Longest plausible capture-time step per sequence step, us (a camera slower than 0.5 Hz is
#: not one to avoid obstacles with).
MAX_FRAME_PERIOD_US = 2_000_000
#: Longest plausible capture-time step between two delivered frames, us, whatever their
#: sequence numbers.
MAX_TIME_JUMP_US = 10_000_000
#: Consecutive frames, each plausible after the one before, that are accepted as the stream's
#: new place (a sender restart, a long gap) when they are all outliers to the current window.
RESYNC_FRAMES = 3

assert HEADER_LEN == 44


class Encoding(IntEnum):
    """Payload encoding of a frame."""

    JPEG = 1
    PNG = 2


class FrameStreamError(ValueError):
    """A datagram that is not a valid frame-stream fragment; ``kind`` names the counter."""

    def __init__(self, kind: str, msg: str):
        super().__init__(f"frame stream: {kind}: {msg}")
        self.kind = kind


@dataclass(frozen=True)
class FragmentHeader:
    """The decoded header of one datagram (see module docstring for field meanings)."""

    version: int
    encoding: int
    seq: int
    time_usec: int
    width_px: int
    height_px: int
    frag_index: int
    frag_count: int
    total_len: int
    frag_offset: int


@dataclass(frozen=True)
class EncodedFrame:
    """A whole reassembled frame: header fields of fragment 0 plus the encoded image bytes."""

    seq: int
    time_usec: int
    width_px: int
    height_px: int
    encoding: int
    payload: bytes


def _header_bytes(h: FragmentHeader, payload_len: int, crc: int) -> bytes:
    return struct.pack(
        HEADER_FMT,
        MAGIC,
        h.version,
        h.encoding,
        HEADER_LEN,
        h.seq,
        h.time_usec,
        h.width_px,
        h.height_px,
        h.frag_index,
        h.frag_count,
        h.total_len,
        h.frag_offset,
        payload_len,
        crc,
    )


def pack_frame(
    seq: int,
    time_usec: int,
    width_px: int,
    height_px: int,
    encoding: int,
    payload: bytes,
    max_datagram: int = DEFAULT_MAX_DATAGRAM,
) -> list[bytes]:
    """Split one encoded image into datagrams (each <= ``max_datagram`` bytes incl. header).

    seq: uint32; time_usec: uint64 capture time on the vehicle clock (us); width/height in px
    (1..65535); encoding: an :class:`Encoding`. Raises ValueError naming the bad argument.
    """
    if not 0 <= seq < 2**32:
        raise ValueError(f"seq must be a uint32, got {seq}")
    if not 0 <= time_usec < 2**64:
        raise ValueError(f"time_usec must be a uint64, got {time_usec}")
    if not (0 < width_px < 65536 and 0 < height_px < 65536):
        raise ValueError(f"image size must be 1..65535 px, got {width_px}x{height_px}")
    if encoding not in tuple(Encoding):
        raise ValueError(f"unknown encoding {encoding}")
    if not HEADER_LEN < max_datagram <= MAX_UDP_PAYLOAD:
        raise ValueError(f"max_datagram must be in ({HEADER_LEN}, {MAX_UDP_PAYLOAD}]")
    if not payload:
        raise ValueError("payload is empty")
    chunk = max_datagram - HEADER_LEN
    n = (len(payload) + chunk - 1) // chunk
    if n > 65535:
        raise ValueError(f"payload of {len(payload)} bytes needs {n} fragments (> 65535)")
    out = []
    for i in range(n):
        part = payload[i * chunk : (i + 1) * chunk]
        h = FragmentHeader(
            VERSION,
            int(encoding),
            seq,
            time_usec,
            width_px,
            height_px,
            i,
            n,
            len(payload),
            i * chunk,
        )
        head = _header_bytes(h, len(part), 0)[:_CRC_OFFSET]
        crc = zlib.crc32(part, zlib.crc32(head))
        out.append(head + struct.pack("<I", crc) + part)
    return out


def unpack_datagram(data: bytes) -> tuple[FragmentHeader, bytes]:
    """Parse and check one datagram -> (header, payload slice).

    Raises FrameStreamError with kind ``truncated`` (shorter than the header or than its
    declared payload_len), ``corrupt`` (bad magic, CRC mismatch, inconsistent fields) or
    ``bad_version``.
    """
    if len(data) < HEADER_LEN:
        raise FrameStreamError("truncated", f"{len(data)} bytes < {HEADER_LEN}-byte header")
    (magic, ver, enc, hlen, seq, t, w, hgt, idx, cnt, total, off, plen, crc) = struct.unpack_from(
        HEADER_FMT, data
    )
    if magic != MAGIC:
        raise FrameStreamError("corrupt", f"bad magic {magic!r}")
    if ver != VERSION:
        raise FrameStreamError("bad_version", f"version {ver}, this receiver speaks {VERSION}")
    if hlen != HEADER_LEN:
        raise FrameStreamError("corrupt", f"header_len {hlen} != {HEADER_LEN}")
    got = len(data) - HEADER_LEN
    if got < plen:
        raise FrameStreamError("truncated", f"payload {got} of {plen} bytes")
    if got > plen:
        raise FrameStreamError("corrupt", f"{got - plen} bytes after the declared payload")
    payload = bytes(data[HEADER_LEN:])
    if zlib.crc32(payload, zlib.crc32(bytes(data[:_CRC_OFFSET]))) != crc:
        raise FrameStreamError("corrupt", "CRC mismatch")
    if cnt == 0 or idx >= cnt or plen == 0 or off + plen > total:
        raise FrameStreamError("corrupt", f"fragment {idx}/{cnt} at {off}+{plen} of {total}")
    if idx == cnt - 1 and off + plen != total:
        raise FrameStreamError("corrupt", f"last fragment ends at {off + plen}, total {total}")
    if enc not in tuple(Encoding):
        raise FrameStreamError("corrupt", f"unknown encoding {enc}")
    return FragmentHeader(ver, enc, seq, t, w, hgt, idx, cnt, total, off), payload


@dataclass
class StreamStats:
    """Counters of a receiving stream. Every datagram lands in exactly one of
    ``fragments_ok`` or a drop counter; ``frames_delivered`` counts whole frames handed out.

    corrupt: bad magic/CRC/fields. truncated: shorter than declared. bad_version: other version.
    duplicate: a fragment already held, or of a frame already delivered.
    out_of_order: a fragment of a frame older than the newest delivered one (arrived too late
    to be delivered in order). late_frames: partial frames abandoned because a newer frame was
    completed first or because they stayed incomplete longer than ``partial_timeout_s``.
    outliers: a fragment of a frame whose sequence number lies more than MAX_SEQ_JUMP from
    the newest delivered one, or whose capture time does not follow it plausibly (not later,
    more than MAX_FRAME_PERIOD_US per sequence step or MAX_TIME_JUMP_US in all): dropped
    without moving the window.
    decode_errors: whole frames whose payload would not decode (counted by the receiver).
    size_mismatch: whole frames whose image is not the declared width x height (counted by
    the receiver, see :func:`encoded_image_size`).
    restarts: RESYNC_FRAMES consecutive consistent outliers (or late frames) were accepted as
    the stream's new place (a sender restart, a long gap): state reset. Not a drop.
    """

    fragments_ok: int = 0
    frames_delivered: int = 0
    corrupt: int = 0
    truncated: int = 0
    bad_version: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    late_frames: int = 0
    decode_errors: int = 0
    outliers: int = 0
    size_mismatch: int = 0
    restarts: int = 0

    def dropped(self) -> int:
        """Datagrams dropped (not counting abandoned partial frames or decode errors)."""
        return (
            self.corrupt
            + self.truncated
            + self.bad_version
            + self.duplicate
            + self.out_of_order
            + self.outliers
        )

    def drops(self) -> dict[str, int]:
        """Every drop counter by reason: datagrams (corrupt, truncated, bad_version,
        duplicate, out_of_order, outliers) and whole frames (late_frames, decode_errors,
        size_mismatch)."""
        return {k: int(getattr(self, k)) for k in DROP_REASONS}


#: The drop counters of :class:`StreamStats`, in the order logs print them.
DROP_REASONS = (
    "corrupt",
    "truncated",
    "bad_version",
    "duplicate",
    "out_of_order",
    "outliers",
    "late_frames",
    "decode_errors",
    "size_mismatch",
)


@dataclass
class _Partial:
    first: FragmentHeader
    parts: dict[int, tuple[int, bytes]] = field(default_factory=dict)
    started_s: float = 0.0


class Reassembler:
    """Datagrams in, whole frames out, strictly in increasing sequence order.

    Policy: a frame is delivered as soon as all its fragments are in. Once frame N has been
    delivered, anything belonging to a frame <= N is dropped (``duplicate`` if it is N or a
    fragment seen before, ``out_of_order`` otherwise), and partial frames older than N are
    abandoned (``late_frames``). A partial frame older than ``partial_timeout_s`` of wall time is
    abandoned too, so memory stays bounded; at most ``max_partials`` frames are held at once.
    A fragment whose header disagrees with the first fragment of its frame is ``corrupt``.
    ``clock`` is only used for the partial-frame timeout.

    Outliers: a frame is plausible after the newest delivered one (seq N, capture time T) if
    N < seq <= N + MAX_SEQ_JUMP and T < time <= T + min((seq - N)·MAX_FRAME_PERIOD_US,
    MAX_TIME_JUMP_US). A frame ahead of N that is not plausible is an ``outlier``; so is one
    more than MAX_SEQ_JUMP behind. Neither moves the window, so one spoofed or garbled frame
    costs the real stream nothing. But a stream that keeps coming from a new place (a
    restarted sender, a gap longer than MAX_SEQ_JUMP, or a window a bad frame did move) is
    followed: RESYNC_FRAMES consecutive rejected frames (outliers or late ones), each
    plausible after the one before, reset the state and the last of them is taken in
    (``restarts``).
    """

    def __init__(
        self, partial_timeout_s: float = 1.0, max_partials: int = 8, clock=time.monotonic
    ) -> None:
        self.stats = StreamStats()
        self.partial_timeout_s = partial_timeout_s
        self.max_partials = max_partials
        self._clock = clock
        self._partials: dict[int, _Partial] = {}
        self._last_delivered: int | None = None
        self._last_time_usec = 0
        # the run of rejected frames that may be the stream's new place: (seq, time_usec)
        # of its newest frame and its length
        self._cand: tuple[int, int] | None = None
        self._cand_n = 0

    @property
    def last_delivered_seq(self) -> int | None:
        """Sequence number of the newest delivered frame (None before the first)."""
        return self._last_delivered

    def feed(self, data: bytes) -> EncodedFrame | None:
        """Take one datagram; return a frame if this datagram completed one, else None.
        Never raises for bad input: it is counted in :attr:`stats` and dropped."""
        try:
            h, payload = unpack_datagram(data)
        except FrameStreamError as e:
            setattr(self.stats, e.kind, getattr(self.stats, e.kind) + 1)
            return None
        now = self._clock()
        self._expire(now)
        last = self._last_delivered
        if last is not None and h.seq != last:
            ok = plausible_after(last, self._last_time_usec, h.seq, h.time_usec)
            if not ok and self._resync(h):
                last = None
            elif not ok:
                if h.seq > last or last - h.seq > MAX_SEQ_JUMP:
                    self.stats.outliers += 1
                else:
                    self.stats.out_of_order += 1
                return None
        if last is not None and h.seq == last:
            self.stats.duplicate += 1
            return None
        p = self._partials.get(h.seq)
        if p is None:
            if len(self._partials) >= self.max_partials:
                oldest = min(self._partials)
                del self._partials[oldest]
                self.stats.late_frames += 1
            p = self._partials[h.seq] = _Partial(h, started_s=now)
        else:
            f = p.first
            same = (f.time_usec, f.width_px, f.height_px, f.encoding, f.frag_count, f.total_len)
            if same != (
                h.time_usec,
                h.width_px,
                h.height_px,
                h.encoding,
                h.frag_count,
                h.total_len,
            ):
                self.stats.corrupt += 1
                return None
            if h.frag_index in p.parts:
                self.stats.duplicate += 1
                return None
        p.parts[h.frag_index] = (h.frag_offset, payload)
        self.stats.fragments_ok += 1
        if len(p.parts) < p.first.frag_count:
            return None
        del self._partials[h.seq]
        pieces = [p.parts[i] for i in range(p.first.frag_count)]
        blob = b"".join(b for _, b in pieces)
        offsets = [0]
        for _, b in pieces[:-1]:
            offsets.append(offsets[-1] + len(b))
        if len(blob) != p.first.total_len or offsets != [o for o, _ in pieces]:
            self.stats.corrupt += 1
            return None
        for s in [s for s in self._partials if s < h.seq]:
            del self._partials[s]
            self.stats.late_frames += 1
        self._last_delivered = h.seq
        self._last_time_usec = h.time_usec
        self._cand, self._cand_n = None, 0
        self.stats.frames_delivered += 1
        f = p.first
        return EncodedFrame(f.seq, f.time_usec, f.width_px, f.height_px, f.encoding, blob)

    def _resync(self, h: FragmentHeader) -> bool:
        """Track a rejected frame as part of a possible new place of the stream; True (and
        the state reset) once RESYNC_FRAMES consistent ones came in a row."""
        c = self._cand
        if c is not None and h.seq == c[0]:
            return False  # another fragment of the same frame
        if c is not None and plausible_after(c[0], c[1], h.seq, h.time_usec):
            self._cand_n += 1
        else:
            self._cand_n = 1
        self._cand = (h.seq, h.time_usec)
        if self._cand_n < RESYNC_FRAMES:
            return False
        self.stats.restarts += 1
        self.stats.late_frames += len(self._partials)
        self._partials.clear()
        self._last_delivered = None
        self._cand, self._cand_n = None, 0
        return True

    def _expire(self, now: float) -> None:
        for s in [
            s for s, p in self._partials.items() if now - p.started_s > self.partial_timeout_s
        ]:
            del self._partials[s]
            self.stats.late_frames += 1


def plausible_after(seq0: int, time0_usec: int, seq: int, time_usec: int) -> bool:
    """Whether frame (seq, time_usec) can follow frame (seq0, time0_usec) of the same stream:
    ahead by 1..MAX_SEQ_JUMP frames, and captured later, by at most MAX_FRAME_PERIOD_US per
    sequence step and MAX_TIME_JUMP_US in all (times in us)."""
    ds = seq - seq0
    dt = time_usec - time0_usec
    return 0 < ds <= MAX_SEQ_JUMP and 0 < dt <= min(ds * MAX_FRAME_PERIOD_US, MAX_TIME_JUMP_US)


_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def encoded_image_size(payload: bytes, encoding: int) -> tuple[int, int] | None:
    """(width_px, height_px) an encoded image declares itself (JPEG: its start-of-frame
    segment; PNG: IHDR), or None if it has none where it must. Reads only headers."""
    if encoding == Encoding.PNG:
        if len(payload) < 24 or payload[:8] != _PNG_SIGNATURE or payload[12:16] != b"IHDR":
            return None
        w, h = struct.unpack_from(">II", payload, 16)
        return w, h
    if encoding != Encoding.JPEG or payload[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(payload)
    while i + 4 <= n:
        if payload[i] != 0xFF:
            return None
        marker = payload[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # no length field
            i += 2
            continue
        (seg_len,) = struct.unpack_from(">H", payload, i + 2)
        if marker in _JPEG_SOF:
            if seg_len < 7 or i + 9 > n:
                return None
            h, w = struct.unpack_from(">HH", payload, i + 5)
            return w, h
        if marker in (0xD9, 0xDA) or seg_len < 2:  # end, or scan data before any frame
            return None
        i += 2 + seg_len
    return None


__all__ = [
    "DEFAULT_MAX_DATAGRAM",
    "DROP_REASONS",
    "HEADER_LEN",
    "MAGIC",
    "MAX_SEQ_JUMP",
    "RESYNC_FRAMES",
    "VERSION",
    "EncodedFrame",
    "Encoding",
    "FragmentHeader",
    "FrameStreamError",
    "Reassembler",
    "StreamStats",
    "encoded_image_size",
    "pack_frame",
    "plausible_after",
    "unpack_datagram",
]
