"""Half-scale JPEG decoding that decodes each repeated restart interval of a stream once.

The simulator's camera stream puts a restart marker after every 16-row band of a frame
(the layout both sides share: :mod:`mavlink_bridge.jpeg_layout`), and its plain sky and
ground bands come back byte for byte, frame after frame. Such an interval's data decodes
to the same pixels wherever it stands, because

* the DC predictors restart at each marker (the JPEG standard), and
* at libjpeg's 1/2 DCT scaling no output pixel depends on a neighbouring interval's data:
  with 4:4:4 there is nothing to upsample, and with 4:2:0 libjpeg-turbo decodes the chroma
  blocks with an 8x8 IDCT (it scales up in the DCT instead of upsampling), so each MCU's
  pixels come from its own coefficients. (At full scale the 4:2:0 chroma is upsampled
  across MCU rows, so the full-resolution decode is left whole.)

:class:`HalfScaleJpegDecoder` splits the scan at the markers, takes the half-scale pixels of
the intervals it has decoded before from a cache keyed by their bytes, and decodes each run
of the others in one libjpeg call, as an image of those rows with the frame's own tables and
the markers renumbered. Its output equals simplejpeg's half-scale decode of the whole frame,
pixel for pixel (``tests/unit/test_jpeg_half.py``), and it checks this itself on the first frames
that reuse intervals: a libjpeg that upsampled here would be caught, and the decoder would
decode whole frames from then on.

A JPEG it cannot treat so (no restart markers, intervals that are not whole MCU rows, not
baseline, not three components at 4:2:0 or 4:4:4, cut or corrupt) is decoded whole, with the
same strict checks as before. A real camera's stream, whose sensor noise never repeats,
gains nothing from the cache.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence

import numpy as np
import simplejpeg

from mavlink_bridge.jpeg_layout import (
    EOI,
    RST_KEEP_RE,
    RestartLayout,
    restart_layout,
    restart_marker,
)

#: decoded intervals kept before the cache is started afresh (the paper's 640x480 frames:
#: 7.5 KiB an interval)
MAX_CACHE_BYTES = 32 << 20
#: frames that reuse intervals and are also decoded whole, to check the two agree
VERIFY_FRAMES = 2


def decode_half(jpeg: bytes, width_px: int, height_px: int) -> np.ndarray | None:
    """(H/2, W/2, 3) uint8 BGR by libjpeg's 1/2 DCT scaling of a whole JPEG, or None if it
    does not decode strictly to that size (or W, H are odd)."""
    if width_px % 2 or height_px % 2:
        return None
    try:
        img = simplejpeg.decode_jpeg(
            jpeg, colorspace="BGR", strict=True, min_height=height_px // 2, min_width=width_px // 2
        )
    except ValueError:
        return None
    return img if img.shape == (height_px // 2, width_px // 2, 3) else None


def fill_cached_bands(
    out: np.ndarray, keys: Sequence[Hashable], cache: Mapping[Hashable, np.ndarray], band_rows: int
) -> list[tuple[int, int]]:
    """Copy into ``out`` every band whose key is in ``cache`` (band b: rows
    b*band_rows .. (b+1)*band_rows, its cached array of that many rows); return the runs
    [i, j) of the other bands, top to bottom. Every lookup is made before the caller adds
    anything, so a cache the caller clears while filling the runs spoils nothing."""
    runs: list[tuple[int, int]] = []
    n, i = len(keys), 0
    while i < n:
        px = cache.get(keys[i])
        if px is not None:
            out[i * band_rows : (i + 1) * band_rows] = px
            i += 1
            continue
        j = i + 1
        while j < n and keys[j] not in cache:
            j += 1
        runs.append((i, j))
        i = j
    return runs


class HalfScaleJpegDecoder:
    """Half-scale decoder for one stream of JPEG frames, reusing repeated restart intervals
    (module doc). Counters: ``intervals_decoded``, ``intervals_reused``, ``frames_whole``
    (decoded without the split); ``banding`` turns False for good if a self-check fails."""

    def __init__(self, max_cache_bytes: int = MAX_CACHE_BYTES, verify_frames: int = VERIFY_FRAMES):
        self.max_cache_bytes = int(max_cache_bytes)
        self.verify_left = int(verify_frames)
        self.banding = True
        self.intervals_decoded = 0
        self.intervals_reused = 0
        self.frames_whole = 0
        self._lay: RestartLayout | None = None  # the layout the cache belongs to
        self._cache: dict[bytes, np.ndarray] = {}
        self._cache_bytes = 0
        self._run_headers: dict[int, bytes] = {}  # header of a run of n intervals

    def decode(self, jpeg: bytes, width_px: int, height_px: int) -> np.ndarray | None:
        """(H/2, W/2, 3) uint8 BGR, the same pixels as :func:`decode_half`, or None if the
        frame does not decode strictly to that size."""
        return self.decode_intervals(jpeg, width_px, height_px)[0]

    def decode_intervals(
        self, jpeg: bytes, width_px: int, height_px: int
    ) -> tuple[np.ndarray | None, list[bytes] | None]:
        """(:meth:`decode`'s image, the frame's restart intervals top to bottom, or None
        when it was decoded whole). Each interval is an equal band of the image's rows, and
        equal interval bytes mean equal pixels there: a key for work done on the band."""
        if self.banding:
            img, parts = self._banded(jpeg, width_px, height_px)
            if img is not None:
                return img, parts
        self.frames_whole += 1
        return decode_half(jpeg, width_px, height_px), None

    def _banded(
        self, jpeg: bytes, width_px: int, height_px: int
    ) -> tuple[np.ndarray | None, list[bytes]]:
        lay = self._lay
        if lay is None or not jpeg.startswith(lay.header):
            lay = restart_layout(jpeg)
            if lay is None or (lay.width_px, lay.height_px) != (width_px, height_px):
                return None, []
            self._lay = lay
            self._cache.clear()
            self._cache_bytes = 0
            self._run_headers.clear()
        if not jpeg.endswith(EOI):
            return None, []
        split = RST_KEEP_RE.split(jpeg[len(lay.header) : -2])
        parts = split[0::2]
        n = lay.n_bands
        # exactly one marker between intervals, numbered 0..7 in turn (else: decoded whole,
        # which judges a cut or corrupt frame as it always did)
        if len(parts) != n or split[1::2] != lay.markers:
            return None, []
        half_rows = lay.band_px // 2
        out = np.empty((lay.height_px // 2, lay.width_px // 2, 3), np.uint8)
        cache = self._cache
        fresh = fill_cached_bands(out, parts, cache, half_rows)  # runs [i, j) to decode
        reused = n - sum(j - i for i, j in fresh)
        for i, j in fresh:
            run = self._decode_run(lay, parts, i, j)
            if run is None:
                return None, []
            out[i * half_rows : j * half_rows] = run
            band_bytes = run.nbytes // (j - i)
            for k in range(i, j):
                if self._cache_bytes + band_bytes > self.max_cache_bytes:
                    cache.clear()
                    self._cache_bytes = 0
                cache[parts[k]] = run[(k - i) * half_rows : (k - i + 1) * half_rows]
                self._cache_bytes += band_bytes
            self.intervals_decoded += j - i
        self.intervals_reused += reused
        if reused and self.verify_left > 0:
            self.verify_left -= 1
            whole = decode_half(jpeg, width_px, height_px)
            if whole is None or not np.array_equal(whole, out):
                self.banding = False  # this libjpeg does not decode intervals alone: stop
                cache.clear()
                return None, []
        return out, parts

    def _decode_run(
        self, lay: RestartLayout, parts: list[bytes], i: int, j: int
    ) -> np.ndarray | None:
        """Half-scale pixels of intervals i..j-1, decoded as one image of their rows."""
        m = j - i
        head = self._run_headers.get(m)
        if head is None:
            h, at = lay.header, lay.sof_at
            head = h[: at + 5] + (m * lay.band_px).to_bytes(2, "big") + h[at + 7 :]
            self._run_headers[m] = head
        body = []
        for k in range(i, j):
            if k > i:
                body.append(restart_marker(k - i - 1))
            body.append(parts[k])
        rows = m * lay.band_px
        try:
            img = simplejpeg.decode_jpeg(
                head + b"".join(body) + EOI,
                colorspace="BGR",
                strict=True,
                min_height=rows // 2,
                min_width=lay.width_px // 2,
            )
        except ValueError:
            return None
        return img if img.shape == (rows // 2, lay.width_px // 2, 3) else None


__all__ = ["HalfScaleJpegDecoder", "decode_half", "fill_cached_bands"]
