"""Colour segmentation: the red mask of an image and the boxes worth searching for blobs.

Red is ``hue <= hue_lo or hue >= hue_hi`` (both ends of OpenCV's 0..180 hue circle) with
saturation >= sat_min and value >= val_min. It is computed in one ``inRange`` by converting
with R and B swapped (``COLOR_RGB2HSV`` on a BGR image), which maps hue H to 120 - H
(mod 180): the two ends of red become the one interval [120 - hue_lo, 300 - hue_hi].
Same pixels, half the work.

To save work the strict test runs only inside candidate boxes: blobs that pass looser
thresholds on a half-size copy (:func:`loose_candidates`), scaled up, padded and merged
(:func:`candidate_boxes`). Elsewhere the mask is zero. Pixel boxes are (x, y, w, h) for
rectangles found on an image and [x0, y0, x1, y1] (exclusive ends) for search boxes.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import cv2
import numpy as np

from visavoid.vision.detection import DetectorConfig
from visavoid.vision.jpeg_half import fill_cached_bands

#: loose-test masks of bands kept for reuse before the cache is started afresh
_LOOSE_CACHE_BANDS = 8192

HsvBounds = tuple[tuple[int, int, int], tuple[int, int, int]]


def strict_bounds(cfg: DetectorConfig) -> HsvBounds:
    """(lo, hi) of the red test on the R/B-swapped HSV image (OpenCV units)."""
    return (120 - cfg.hue_lo, cfg.sat_min, cfg.val_min), (300 - cfg.hue_hi, 255, 255)


def loose_bounds(cfg: DetectorConfig) -> HsvBounds:
    """(lo, hi) of the looser candidate test (8 hue units wider, a third of the saturation
    floor, half the value floor) on the R/B-swapped HSV half-size image."""
    lo = (120 - cfg.hue_lo - 8, cfg.sat_min // 3, cfg.val_min // 2)
    hi = (300 - cfg.hue_hi + 8, 255, 255)
    return lo, hi


class LooseMaskCache:
    """The loose test's mask of a band of rows by its key, for one image size."""

    def __init__(self) -> None:
        self.bands: dict[Hashable, np.ndarray] = {}
        self.shape: tuple[int, int] | None = None

    def mask(
        self,
        small_bgr: np.ndarray,
        band_keys: Sequence[Hashable],
        lo: tuple[int, int, int],
        hi: tuple[int, int, int],
    ) -> np.ndarray:
        """(H, W) uint8 0/255 loose mask of ``small_bgr`` (H, W, 3), band by band, with the
        masks of bands seen before reused (the test is per pixel: same pixels, same mask)."""
        H, W = small_bgr.shape[:2]
        bh = H // len(band_keys)
        cache = self.bands
        if self.shape != (H, W):
            cache.clear()
            self.shape = (H, W)
        cand = np.empty((H, W), np.uint8)
        for i, j in fill_cached_bands(cand, band_keys, cache, bh):
            run = cand[i * bh : j * bh]
            cv2.inRange(cv2.cvtColor(small_bgr[i * bh : j * bh], cv2.COLOR_RGB2HSV), lo, hi, run)
            if len(cache) + (j - i) > _LOOSE_CACHE_BANDS:
                cache.clear()
            for k in range(i, j):
                cache[band_keys[k]] = run[(k - i) * bh : (k - i + 1) * bh].copy()
        return cand


def loose_candidates(
    small_bgr: np.ndarray,
    cfg: DetectorConfig,
    band_keys: Sequence[Hashable] | None = None,
    cache: LooseMaskCache | None = None,
) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x, y, w, h), px of ``small_bgr`` (H, W, 3) uint8 BGR, of the blobs
    that pass the loose thresholds. ``band_keys`` (one per equal band of rows) with a
    ``cache``: bands seen before take their mask from it."""
    lo, hi = loose_bounds(cfg)
    H = small_bgr.shape[0]
    if band_keys is None or not band_keys or H % len(band_keys) or cache is None:
        cand = cv2.inRange(cv2.cvtColor(small_bgr, cv2.COLOR_RGB2HSV), lo, hi)
    else:
        cand = cache.mask(small_bgr, band_keys, lo, hi)
    cnts, _ = cv2.findContours(cand, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [cv2.boundingRect(cb) for cb in cnts]


def candidate_boxes(
    rects: list[tuple[int, int, int, int]], factor: int, pad: int, size: tuple[int, int]
) -> list[list[int]]:
    """Boxes [x0, y0, x1, y1] in the pixels of a (W, H) image ``size``: each rect scaled
    by ``factor``, padded by ``pad`` px, clipped, and overlapping boxes merged, so that
    every blob lies inside exactly one box."""
    W, H = size
    boxes = [
        [
            max(0, factor * x - pad),
            max(0, factor * y - pad),
            min(W, factor * (x + w) + pad),
            min(H, factor * (y + h) + pad),
        ]
        for x, y, w, h in rects
    ]
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    boxes[i] = [
                        min(a[0], b[0]),
                        min(a[1], b[1]),
                        max(a[2], b[2]),
                        max(a[3], b[3]),
                    ]
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return boxes


class RedMask:
    """One (H, W) uint8 mask buffer for a detector's life: each frame only the previous
    frame's boxes are cleared (not the whole image); outside the boxes it stays zero."""

    def __init__(self) -> None:
        self.buf: np.ndarray | None = None
        self.prev_boxes: list = []

    def fill(self, image_bgr: np.ndarray, boxes: list[list[int]], bounds: HsvBounds) -> np.ndarray:
        """The 0/255 red mask of ``image_bgr`` (H, W, 3) uint8 BGR inside ``boxes``
        [x0, y0, x1, y1] px (the buffer itself, valid until the next call)."""
        H, W = image_bgr.shape[:2]
        out = self.buf
        if out is None or out.shape != (H, W):
            out = self.buf = np.zeros((H, W), np.uint8)
        else:
            for x0, y0, x1, y1 in self.prev_boxes:
                out[y0:y1, x0:x1] = 0
        self.prev_boxes = boxes
        lo, hi = bounds
        for x0, y0, x1, y1 in boxes:
            roi = image_bgr[y0:y1, x0:x1]
            cv2.inRange(cv2.cvtColor(roi, cv2.COLOR_RGB2HSV), lo, hi, dst=out[y0:y1, x0:x1])
        return out


def red_mask(
    image_bgr: np.ndarray,
    cfg: DetectorConfig,
    buf: RedMask,
    boxes: list[list[int]] | None = None,
) -> tuple[np.ndarray, list[list[int]]]:
    """(mask, boxes): the (H, W) uint8 0/255 red mask of ``image_bgr`` (H, W, 3) uint8 BGR,
    computed in ``boxes`` [x0, y0, x1, y1] px, or by default in the candidate boxes found
    on an area-averaged half-size copy."""
    H, W = image_bgr.shape[:2]
    if boxes is None:
        small = cv2.resize(image_bgr, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        boxes = candidate_boxes(loose_candidates(small, cfg), 2, 4, (W, H))
    return buf.fill(image_bgr, boxes, strict_bounds(cfg)), boxes
