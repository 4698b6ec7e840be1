"""Banded JPEG encoding: a frame encoded one 16-row band at a time, with plain bands reused.

Most of a simulated camera frame is plain sky or ground, and with the renderer's noise
windows on a 16-px grid (:data:`sim.camera.render.NOISE_ALIGN_PX`) the same background bands come
back frame after frame. JPEG's restart markers make a band's entropy-coded data independent
of the rest of the frame: with a restart interval of exactly one band, a frame is

    header (SOI ... SOS, with DRI = the MCUs of one band)
    band 0 | RST0 | band 1 | RST1 | ... | RST7 | band 8 | RST0 | ... | band n-1 | EOI

and band i's data is the scan data of the band encoded as an image of its own (the DC
predictors restart at zero in both). :class:`BandJpegEncoder` encodes only the bands the
renderer did not name as plain background seen before (:meth:`sim.camera.render.Renderer.band_keys`)
and splices the rest from a cache. The layout is the stream's contract with the
companion's decoder, written once in :mod:`mavlink_bridge.jpeg_layout`. The result is,
byte for byte, what libjpeg writes for the
whole frame with that restart interval (a test pins this); decoders give the same pixels as
for the frame without restart markers.

Frames whose size is not a whole number of bands and MCUs are encoded whole, without
restart markers.
"""

from __future__ import annotations

from collections.abc import Container, Hashable, Sequence

import cv2
import numpy as np

from mavlink_bridge.jpeg_layout import (
    BAND_PX,
    EOI,
    RST_RE,
    SOS_SEGMENT_BYTES,
    mcu_px,
    restart_interval_mcus,
    restart_marker,
    split_scan,
)

#: cached band encodings kept per encoder before the cache is started afresh
MAX_CACHED_BANDS = 8192


class BandJpegEncoder:
    """JPEG encoder for (height_px, width_px, 3) uint8 BGR frames at one quality and chroma
    subsampling, with a restart marker after every :data:`BAND_PX` rows and plain bands
    reused by key (module doc). ``banded`` is False when the size does not allow it; then
    :meth:`encode` encodes whole frames. Counters: ``bands_encoded``, ``bands_reused``."""

    def __init__(
        self, width_px: int, height_px: int, quality: int, chroma_444: bool = False
    ) -> None:
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {quality}")
        self.width_px, self.height_px = int(width_px), int(height_px)
        self.quality, self.chroma_444 = int(quality), bool(chroma_444)
        self._params = [cv2.IMWRITE_JPEG_QUALITY, self.quality]
        if self.chroma_444:
            self._params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
        mcu = mcu_px(self.chroma_444)
        self.n_bands = self.height_px // BAND_PX
        self.banded = (
            self.width_px % mcu == 0 and self.height_px % BAND_PX == 0 and self.n_bands > 1
        )
        self._cache: dict[Hashable, bytes] = {}
        self._run_header_len: dict[int, int] = {}  # header bytes of a run of n bands
        self.bands_encoded = 0
        self.bands_reused = 0
        if self.banded:
            interval = restart_interval_mcus(self.width_px, self.chroma_444)
            self._params_rst = [*self._params, cv2.IMWRITE_JPEG_RST_INTERVAL, interval]
            blank = np.zeros((self.height_px, self.width_px, 3), np.uint8)
            self._header = split_scan(self._imencode(blank, self._params_rst))[0]
            self._markers = [restart_marker(i) for i in range(self.n_bands - 1)]
            self._markers.append(EOI)

    @property
    def cached_bands(self) -> Container[Hashable]:
        """The band keys whose encoding is cached (a live view): a band whose key is in it
        is spliced from the cache, its pixels never read."""
        return self._cache.keys()

    def _imencode(self, img: np.ndarray, params: list[int]) -> bytes:
        ok, buf = cv2.imencode(".jpg", img, params)
        if not ok:
            raise ValueError("JPEG encoding failed")
        return buf.tobytes()

    def _encode_run(self, image_bgr: np.ndarray, b0: int, b1: int) -> list[bytes]:
        """Scan data of bands b0..b1-1, encoded in one call as an image of those rows with a
        restart marker per band, split at the markers."""
        rows = image_bgr[b0 * BAND_PX : b1 * BAND_PX]
        n = b1 - b0
        # one band needs no marker; in a longer run the interval is one band, as in the frame
        jpeg = self._imencode(rows, self._params if n == 1 else self._params_rst)
        hlen = self._run_header_len.get(n)  # the header depends on the run's size only
        if (
            hlen is None
            or jpeg[hlen - SOS_SEGMENT_BYTES : hlen - SOS_SEGMENT_BYTES + 2] != b"\xff\xda"
        ):
            hlen = len(split_scan(jpeg)[0])  # first run of this height, or a surprise
            self._run_header_len[n] = hlen
        scan = jpeg[hlen:-2]
        if n == 1:
            return [scan]
        parts = RST_RE.split(scan)
        if len(parts) != n:
            raise ValueError(f"{len(parts)} restart intervals in a run of {n} bands")
        return parts

    def encode_whole(self, image_bgr: np.ndarray) -> bytes:
        """The frame as libjpeg encodes it in one go, with the same restart markers as
        :meth:`encode` when ``banded`` (the reference the banded output equals)."""
        return self._imencode(image_bgr, self._params_rst if self.banded else self._params)

    def encode(
        self, image_bgr: np.ndarray, band_keys: Sequence[Hashable | None] | None = None
    ) -> bytes:
        """JPEG bytes of image_bgr ((height_px, width_px, 3) uint8 BGR).

        band_keys: per band (top to bottom) a key naming the band's exact pixels, or None
        for a band to encode afresh (as :meth:`sim.camera.render.Renderer.band_keys` gives them);
        bands with a key seen before are spliced from the cache. Equal keys must mean equal
        pixels: a key is trusted, not checked."""
        if image_bgr.shape != (self.height_px, self.width_px, 3) or image_bgr.dtype != np.uint8:
            raise ValueError(
                f"frame is {image_bgr.shape} {image_bgr.dtype}, the encoder takes "
                f"({self.height_px}, {self.width_px}, 3) uint8"
            )
        if not self.banded:
            return self.encode_whole(image_bgr)
        if band_keys is not None and len(band_keys) != self.n_bands:
            raise ValueError(f"{len(band_keys)} band keys for {self.n_bands} bands")
        keys = band_keys if band_keys is not None else (None,) * self.n_bands
        cache = self._cache
        # every cached band is looked up before any is added (a full cache is cleared then):
        # a band the renderer left unpainted because its key was cached is never encoded
        datas: list[bytes | None] = [None if k is None else cache.get(k) for k in keys]
        self.bands_reused += sum(d is not None for d in datas)
        # runs of bands to encode afresh, each in one libjpeg call
        i = 0
        while i < self.n_bands:
            if datas[i] is not None:
                i += 1
                continue
            j = i + 1
            while j < self.n_bands and datas[j] is None:
                j += 1
            for b, data in enumerate(self._encode_run(image_bgr, i, j), start=i):
                datas[b] = data
                if keys[b] is not None:
                    if len(cache) >= MAX_CACHED_BANDS:
                        cache.clear()
                    cache[keys[b]] = data
            self.bands_encoded += j - i
            i = j
        out = [self._header]
        for data, marker in zip(datas, self._markers, strict=True):
            out.append(data)
            out.append(marker)
        return b"".join(out)


__all__ = ["BAND_PX", "BandJpegEncoder", "split_scan"]
