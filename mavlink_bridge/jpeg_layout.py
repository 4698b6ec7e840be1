"""The camera stream's JPEG layout: the contract between the simulator's banded encoder
(``sim.camera.jpeg_bands``) and the companion's half-scale decoder
(``visavoid.vision.jpeg_half``).

A frame of the simulator's stream is a baseline JPEG with a restart marker after every
:data:`BAND_PX` rows (DRI = the MCUs of one band):

    header (SOI ... SOS)  band 0 | RST0 | band 1 | RST1 | ... | RST7 | band 8 | RST0 | ... | EOI

Any baseline JPEG decodes as usual; these helpers let each side find the bands: the
encoder sets the interval with :func:`restart_interval_mcus` and splits its own output
with :func:`split_scan`; the decoder reads a frame's layout with :func:`restart_layout`
and accepts any interval that is a whole number of MCU rows.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: rows per band, the restart interval of the simulator's stream: one MCU row at 4:2:0
#: chroma (two at 4:4:4)
BAND_PX = 16

SOI, EOI = b"\xff\xd8", b"\xff\xd9"
SOF0, DHT, DAC, SOS, DRI = 0xC0, 0xC4, 0xCC, 0xDA, 0xDD
RST0 = 0xD0
#: bytes of the SOS marker and its segment for three components
SOS_SEGMENT_BYTES = 2 + 12
#: a restart marker: in entropy-coded data 0xFF is always followed by 0x00 or a marker
RST_RE = re.compile(rb"\xff[\xd0-\xd7]")
#: the same, capturing the marker (``split`` keeps the markers between the parts)
RST_KEEP_RE = re.compile(rb"(\xff[\xd0-\xd7])")


def restart_marker(k: int) -> bytes:
    """The k-th restart marker of a scan (RST0 .. RST7 in turn), 2 bytes."""
    return bytes((0xFF, RST0 + k % 8))


def mcu_px(chroma_444: bool) -> int:
    """Side of one MCU in px: 8 at 4:4:4, 16 at 4:2:0."""
    return 8 if chroma_444 else 16


def restart_interval_mcus(width_px: int, chroma_444: bool, band_px: int = BAND_PX) -> int:
    """MCUs in one band of ``band_px`` rows of a frame ``width_px`` wide (the DRI value)."""
    m = mcu_px(chroma_444)
    return (width_px // m) * (band_px // m)


def split_scan(jpeg: bytes) -> tuple[bytes, bytes]:
    """A baseline JPEG -> (everything up to and including the SOS segment, the entropy-coded
    scan data up to but not including EOI). Raises ValueError if it is not such a JPEG."""
    if jpeg[:2] != SOI or jpeg[-2:] != EOI:
        raise ValueError("not a complete JPEG (SOI ... EOI)")
    i = 2
    while i + 4 <= len(jpeg):
        if jpeg[i] != 0xFF:
            raise ValueError(f"JPEG marker expected at byte {i}")
        seg_len = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        if jpeg[i + 1] == SOS:
            end = i + 2 + seg_len
            return jpeg[:end], jpeg[end:-2]
        i += 2 + seg_len
    raise ValueError("JPEG without a scan (no SOS)")


@dataclass(frozen=True)
class RestartLayout:
    """What a header says about a frame's restart intervals (all in px)."""

    header: bytes  # SOI .. the end of the SOS segment
    sof_at: int  # offset of the SOF0 marker in header
    width_px: int
    height_px: int
    band_px: int  # rows of one restart interval
    n_bands: int
    markers: list[bytes]  # the restart markers between the intervals, in order


def restart_layout(jpeg: bytes) -> RestartLayout | None:
    """The frame's restart-interval layout, or None when it is not a baseline 3-component
    4:2:0 / 4:4:4 JPEG whose restart intervals are whole MCU rows tiling the frame."""
    if not jpeg.startswith(SOI):
        return None
    i, n = 2, len(jpeg)
    sof_at, sampling, size, interval = -1, (), (0, 0), 0
    while i + 4 <= n:
        if jpeg[i] != 0xFF:
            return None
        marker = jpeg[i + 1]
        seg = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        if marker == SOF0:
            if seg != 17 or jpeg[i + 4] != 8 or jpeg[i + 9] != 3:
                return None
            sof_at = i
            height = int.from_bytes(jpeg[i + 5 : i + 7], "big")
            size = (int.from_bytes(jpeg[i + 7 : i + 9], "big"), height)
            sampling = tuple(jpeg[i + 11 + 3 * c] for c in range(3))
        elif 0xC1 <= marker <= 0xCF and marker not in (DHT, DAC):
            return None  # progressive, lossless, arithmetic-coded: not for us
        elif marker == DRI:
            interval = int.from_bytes(jpeg[i + 4 : i + 6], "big")
        elif marker == SOS:
            if jpeg[i + 4] != 3 or sof_at < 0 or interval <= 0:
                return None
            if sampling == (0x22, 0x11, 0x11):
                mcu = mcu_px(chroma_444=False)
            elif sampling == (0x11, 0x11, 0x11):
                mcu = mcu_px(chroma_444=True)
            else:
                return None
            W, H = size
            if W <= 0 or H <= 0 or W % mcu or interval % (W // mcu):
                return None
            band = mcu * (interval // (W // mcu))
            if H % band or H // band < 2:
                return None
            n_bands = H // band
            markers = [restart_marker(k) for k in range(n_bands - 1)]
            return RestartLayout(jpeg[: i + 2 + seg], sof_at, W, H, band, n_bands, markers)
        i += 2 + seg
    return None


__all__ = [
    "BAND_PX",
    "EOI",
    "RST_KEEP_RE",
    "RST_RE",
    "SOI",
    "SOS_SEGMENT_BYTES",
    "RestartLayout",
    "mcu_px",
    "restart_interval_mcus",
    "restart_layout",
    "restart_marker",
    "split_scan",
]
