"""Red-sphere detector (OpenCV): pixels in, sphere-centre pixels with a noise estimate out.

Pipeline per image (BGR uint8):

1. Segmentation in HSV: red sits at both ends of OpenCV's hue circle (0..180), so the mask is
   ``hue <= hue_lo or hue >= hue_hi`` with saturation and value floors. Sky, ground and the
   non-red distractors fail the hue or saturation test. (Computed as one interval on the
   R/B-swapped HSV, first on a half-size copy; see :meth:`RedSphereDetector.mask`.)
2. Connected components: one external contour per 8-connected blob (``findContours``);
   blobs smaller than ``min_area_px`` or larger than ``max_area_frac`` of the image (e.g. the
   camera inside a sphere) are rejected.
3. Morphology, per blob: the blob's mask is closed (3x3) to fill pinholes and notches left by
   sensor noise, without bridging the gap to a neighbouring blob; dilations and an erosion
   give its interior, its edge band and a background ring. (No opening: it would erase the
   smallest spheres, 3 px across, that we must keep.)
4. Sub-pixel weights: each pixel near the blob gets a coverage weight c in [0, 1] by
   unmixing its colour p as ``p - B = a·S - c·B`` (B: background colour from the ring
   around the blob, in the pixel's direction from the blob centre, 16 sectors; S: sphere
   colour from its interior; a = c·shade): shading scales S but not its direction, so
   anti-aliased edge pixels count by their true coverage even on the dark limb, and a
   horizon behind the sphere is followed.
5. Centre of the sphere's *projection*, not of its silhouette. A sphere is a circular cap
   on the unit sphere of ray directions; off the optical axis its image is an ellipse whose
   centroid lies *outwards* of the projected centre. With a camera model we map every pixel
   to its unit ray and solid angle (once per camera), take the solid-angle- and coverage-
   weighted mean ray, which points exactly at the sphere centre, and project it back through
   the distortion. Without a camera model the coverage-weighted pixel centroid is reported
   (``method="pixel_centroid"``), biased outwards off axis.
6. Shape test: a single unclipped sphere is a round cap in ray space: its outline, mapped
   to rays, is a circle about the centre direction (in pixels without a camera, allowing an
   off-axis ellipse). Elongated or non-convex blobs are treated as touching spheres: the
   blob is split at its distance-transform peaks, and each part's centre is fitted to the part
   of its boundary that is not shared with the other part (``merged=True``); a blob that
   cannot be split, or any part of which fails its fit, is dropped and counted in
   ``stats.rejected_shape`` (no measurement is better than a wrong one for the tracker).
7. Spheres cut by the image border (``edge_cut=True``): the centroid would be pulled inwards,
   so the centre is fitted (cap fit in ray space, circle fit without a camera) to the blob's
   boundary pixels that are not on the image border. A fit is only reported if it rests on
   at least ``min_fit_points`` points spanning ``min_arc_deg`` of the outline, with sigma
   <= ``max_fit_sigma_px`` and rms residual <= ``max_fit_rms_px``; otherwise the blob is
   dropped (``stats.rejected_edge``): a sliver at the border pins the centre down poorly.
   A border-cut blob that is not convex is split like touching spheres. A degenerate free
   boundary (all its points on one straight line, or rays in one plane through the camera
   centre) fixes no outline: the fit returns nothing and the blob is dropped and counted the
   same way; the detector never raises numpy's ``LinAlgError``.

Noise estimate ``sigma_px`` (1-sigma per axis, px): propagated from the image noise (spread
of each colour channel in the background ring) through the weights of the edge pixels, plus
a floor for discretisation and shading (``sigma_floor_px`` + ``sigma_floor_frac`` x
diameter), and for fitted centres the boundary-fit covariance. Measured on rendered frames
it is conservative (errors stay within 3 sigma; ``visavoid bench detect --frames``).

JPEG frames (the sim stream) go to :class:`MultiScaleDetector`: libjpeg decodes them at
half scale first (about 60% of a full decode), the candidate test of step 1 runs on that,
and if every candidate is at least 16 px across the whole pipeline runs on the half-scale
image with the half-resolution camera, its detections mapped back to full-resolution
pixels (``scale=2``). A smaller candidate (a distant sphere) sends the frame through the
full decode and the full-resolution pipeline. On the paper scenario's frames the
half-scale path errs by 0.04 px median, 0.16 px p95 (full resolution: 0.03 / 0.09) and
takes about 60% of the time of the full one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from visavoid.vision.jpeg_half import fill_cached_bands


class CameraLike(Protocol):
    """What the detector needs from ``visavoid.core.camera.CameraModel``."""

    width_px: int
    height_px: int

    def undistort(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> normalised (N, 2) = (y_c/x_c, z_c/x_c)."""
        ...

    def project(self, X_C: np.ndarray) -> np.ndarray:
        """Points (N, 3) in F_C -> raw distorted pixels (N, 2)."""
        ...

    def project_point(self, x_c: float, y_c: float, z_c: float) -> tuple[float, float]:
        """One point in F_C -> raw distorted pixel (u, v)."""
        ...


@dataclass(frozen=True)
class Detection:
    """One detected sphere in one image (pixel coordinates: centre of pixel (row i, col j) is
    (u, v) = (j, i)).

    u_px, v_px: estimated raw (distorted) pixel position of the projection of the sphere's
    centre. sigma_px: 1-sigma noise of u_px and v_px each, px. area_px: the blob's
    coverage-weighted (sub-pixel) area, px² (a split part: its pixel count). bbox:
    (x, y, w, h) of the blob, px. centroid_u_px, centroid_v_px: the plain coverage-weighted
    silhouette centroid (for comparison; biased outwards off axis).
    diameter_px: equivalent diameter 2·sqrt(area/pi). angular_radius_rad: the sphere's
    angular radius from its solid angle (NaN without a camera model or if fitted).
    edge_cut: cut by the image border. merged: came from a blob of touching spheres.
    method: "ray_centroid", "cap_fit", "pixel_centroid" or "circle_fit".
    """

    u_px: float
    v_px: float
    sigma_px: float
    area_px: float
    bbox: tuple[int, int, int, int]
    centroid_u_px: float
    centroid_v_px: float
    diameter_px: float
    angular_radius_rad: float
    edge_cut: bool
    merged: bool
    method: str
    #: 1: measured at full resolution; 2: on the half-resolution decode
    #: (:class:`MultiScaleDetector`), then mapped to full-resolution pixels
    scale: int = 1

    def from_half_resolution(self) -> Detection:
        """This detection, made on a half-resolution image (half pixel u' covers full
        pixels 2u'..2u'+1), in full-resolution pixels: u = 2u' + 0.5, lengths x2."""
        x, y, w, h = self.bbox
        return dataclasses.replace(
            self,
            u_px=2.0 * self.u_px + 0.5,
            v_px=2.0 * self.v_px + 0.5,
            sigma_px=2.0 * self.sigma_px,
            area_px=4.0 * self.area_px,
            bbox=(2 * x, 2 * y, 2 * w, 2 * h),
            centroid_u_px=2.0 * self.centroid_u_px + 0.5,
            centroid_v_px=2.0 * self.centroid_v_px + 0.5,
            diameter_px=2.0 * self.diameter_px,
            scale=2 * self.scale,
        )

    def to_json(self) -> dict:
        """A JSON-ready dict (floats rounded to 1e-4 px)."""

        def r(x: float):
            return None if not math.isfinite(x) else round(float(x), 4)

        return {
            "u_px": r(self.u_px),
            "v_px": r(self.v_px),
            "sigma_px": r(self.sigma_px),
            "area_px": r(self.area_px),
            "bbox": [int(b) for b in self.bbox],
            "centroid_u_px": r(self.centroid_u_px),
            "centroid_v_px": r(self.centroid_v_px),
            "diameter_px": r(self.diameter_px),
            "angular_radius_rad": r(self.angular_radius_rad),
            "edge_cut": self.edge_cut,
            "merged": self.merged,
            "method": self.method,
            "scale": self.scale,
        }


@dataclass(frozen=True)
class DetectorConfig:
    """Thresholds. Hue in OpenCV units (0..180); saturation/value 0..255."""

    hue_lo: int = 10
    hue_hi: int = 165
    sat_min: int = 90
    val_min: int = 50
    min_area_px: int = 4
    max_area_frac: float = 0.5
    #: ray-space (or pixel-moment) elongation above which a blob is not one sphere
    max_elongation: float = 1.25
    max_elongation_small: float = 1.8
    #: without a camera model: pixel elongation allowed (an off-axis sphere is an ellipse)
    max_elongation_pix: float = 1.35
    small_area_px: int = 80
    min_solidity: float = 0.88
    min_fit_points: int = 8
    #: smallest arc (deg) of free boundary around a fitted centre (edge-cut and split parts)
    min_arc_deg: float = 120.0
    #: largest 1-sigma (px) of a fitted centre worth reporting
    max_fit_sigma_px: float = 3.0
    #: largest rms distance (px) of a free boundary from its fitted outline
    max_fit_rms_px: float = 0.8
    #: ring colour spread (DN, any channel) up to which the background is taken as uniform
    uniform_ring_std: float = 12.0
    #: floor of sigma_px, px: discretisation, shading and background-model error
    sigma_floor_px: float = 0.12
    sigma_floor_frac: float = 0.001  # times diameter_px


@dataclass
class DetectorStats:
    """Counts over the detector's life."""

    images: int = 0
    detections: int = 0
    rejected_small: int = 0
    rejected_large: int = 0
    rejected_shape: int = 0
    rejected_edge: int = 0
    merged_split: int = 0


_K3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
_K3X = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_C3 = np.arange(3)
#: half-scale px around a large candidate's box within which a small one is its rim
#: (MultiScaleDetector): the paper flight's specks sit 1-3 px off the sphere's box
RIM_PX = 3
#: loose-test masks of bands kept for reuse before the cache is started afresh
_LOOSE_CACHE_BANDS = 8192
_BLOB_PAD = 3  # px around a blob's box: its background ring lies within
_SECTOR_R = 160  # px: half-size of the precomputed sector-index tables


def _sectors(du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Index 0..15 of the 22.5 deg sector of each offset (du, dv) px from a blob centre."""
    return (np.arctan2(dv, du) * (8 / math.pi) + 8.0).astype(np.intp) & 15


_SECTOR_TABLES: dict[tuple[int, int], np.ndarray] = {}


def _sector_image(cu: float, cv: float, hh: int, ww: int) -> np.ndarray | None:
    """(hh, ww) uint8 view: :func:`_sectors` of every ROI pixel about the centre (cu, cv),
    whole or half pixels; None if the ROI reaches beyond the table (then compute directly).
    Same values as the direct formula (the offsets are the same exact floats)."""
    iu, iv = math.floor(cu), math.floor(cv)
    fu, fv = cu - iu, cv - iv
    R = _SECTOR_R
    if iu > R or iv > R or ww - iu > R or hh - iv > R:
        return None
    key = (int(fu * 2), int(fv * 2))
    t = _SECTOR_TABLES.get(key)
    if t is None:
        off = np.arange(-R, R + 1, dtype=np.float64)
        t = _sectors((off - fu)[None, :], (off - fv)[:, None]).astype(np.uint8)
        t = _SECTOR_TABLES[key] = t
    return t[R - iv : R - iv + hh, R - iu : R - iu + ww]


class RedSphereDetector:
    """Detects red spheres. ``camera``: optional CameraModel (same image size as the frames)
    for the projection-centre estimate; without it centroids are reported."""

    def __init__(self, camera: CameraLike | None = None, config: DetectorConfig | None = None):
        self.camera = camera
        self.cfg = config or DetectorConfig()
        self.stats = DetectorStats()
        self._rays: np.ndarray | None = None  # (H, W, 3) unit rays, F_C
        self._omega: np.ndarray | None = None  # (H, W) solid angle per pixel, sr
        self._fpx = 1.0
        self._mask_buf: np.ndarray | None = None  # (H, W) uint8, see _mask_boxes
        self._mask_boxes_prev: list = []
        # loose_candidates' mask of a band by its key (band_keys), for one image size
        self._loose_cache: dict[Hashable, np.ndarray] = {}
        self._loose_shape: tuple[int, int] | None = None
        if camera is not None:
            self._prepare(camera)

    def _prepare(self, cam: CameraLike) -> None:
        W, H = int(cam.width_px), int(cam.height_px)
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        xy = cam.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(H, W, 2)
        rays = np.concatenate([np.ones((H, W, 1)), xy], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        du = np.gradient(rays, axis=1)
        dv = np.gradient(rays, axis=0)
        omega = np.linalg.norm(np.cross(du, dv), axis=-1)
        self._omega = omega
        self._rays = rays
        # (H, W, 4) float32 [Ω·ray, Ω]: summed over a mask with one cv2.mean call
        self._omray = np.concatenate([rays * omega[..., None], omega[..., None]], axis=-1).astype(
            np.float32
        )
        self._fpx = 1.0 / math.sqrt(float(np.median(omega)))

    # ------------------------------------------------------------------------------------

    def mask(self, image_bgr: np.ndarray) -> np.ndarray:
        """(H, W) uint8 0/255 red mask (morphology is applied per blob, in :meth:`detect`)."""
        return self._mask_boxes(image_bgr)[0].copy()

    def loose_candidates(
        self, small_bgr: np.ndarray, band_keys: Sequence[Hashable] | None = None
    ) -> list[tuple[int, int, int, int]]:
        """Where red may be: bounding boxes (x, y, w, h), px, of the blobs that pass loose
        thresholds on ``small_bgr`` (a half-size copy of the image: a sphere 3 px across
        still leaves a half-red 2x2 block there). Every blob of the full test lies inside
        one of them, doubled.

        band_keys: the image cut into len(band_keys) equal bands of rows, a key per band
        naming its exact pixels (``JpegImage.half_intervals``: equal restart-interval bytes
        decode to equal pixels). A band seen before takes its test result from a cache
        (the test is per pixel, so it is the same mask); the rest are tested as usual."""
        c = self.cfg
        lo = (120 - c.hue_lo - 8, c.sat_min // 3, c.val_min // 2)
        hi = (300 - c.hue_hi + 8, 255, 255)
        H = small_bgr.shape[0]
        if band_keys is None or not band_keys or H % len(band_keys):
            cand = cv2.inRange(cv2.cvtColor(small_bgr, cv2.COLOR_RGB2HSV), lo, hi)
        else:
            cand = self._loose_mask_banded(small_bgr, band_keys, lo, hi)
        cnts, _ = cv2.findContours(cand, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        return [cv2.boundingRect(cb) for cb in cnts]

    def _loose_mask_banded(self, small_bgr, band_keys, lo, hi) -> np.ndarray:
        """The loose test's mask, band by band, with the masks of bands seen before reused."""
        H, W = small_bgr.shape[:2]
        bh = H // len(band_keys)
        cache = self._loose_cache
        if self._loose_shape != (H, W):
            cache.clear()
            self._loose_shape = (H, W)
        cand = np.empty((H, W), np.uint8)
        for i, j in fill_cached_bands(cand, band_keys, cache, bh):
            run = cand[i * bh : j * bh]
            cv2.inRange(cv2.cvtColor(small_bgr[i * bh : j * bh], cv2.COLOR_RGB2HSV), lo, hi, run)
            if len(cache) + (j - i) > _LOOSE_CACHE_BANDS:
                cache.clear()
            for k in range(i, j):
                cache[band_keys[k]] = run[(k - i) * bh : (k - i + 1) * bh].copy()
        return cand

    @staticmethod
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

    def _mask_boxes(self, image_bgr: np.ndarray, boxes: list[list[int]] | None = None):
        """(mask, candidate boxes [(x0, y0, x1, y1)]): see :meth:`mask`.

        Red is ``hue <= hue_lo or hue >= hue_hi`` (both ends of OpenCV's 0..180 hue circle)
        with saturation >= sat_min and value >= val_min. Computed in one ``inRange`` by
        converting with R and B swapped (``COLOR_RGB2HSV`` on a BGR image), which maps hue
        H to 120 - H (mod 180): the two ends of red become the one interval
        [120 - hue_lo, 300 - hue_hi]. Same pixels, half the work.

        To save work the test runs first on a half-size (area-averaged) copy with looser
        thresholds (:meth:`loose_candidates`), and at full size only in boxes around what
        that finds (or in the given ``boxes``); elsewhere the mask is zero."""
        c = self.cfg
        H, W = image_bgr.shape[:2]
        if boxes is None:
            small = cv2.resize(image_bgr, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
            boxes = self.candidate_boxes(self.loose_candidates(small), 2, 4, (W, H))
        # one mask buffer for the detector's life: only the last frame's boxes are cleared
        # (not the whole 300 KB each frame); outside the boxes it stays zero
        out = self._mask_buf
        if out is None or out.shape != (H, W):
            out = self._mask_buf = np.zeros((H, W), np.uint8)
        else:
            for x0, y0, x1, y1 in self._mask_boxes_prev:
                out[y0:y1, x0:x1] = 0
        self._mask_boxes_prev = boxes
        lo, hi = (120 - c.hue_lo, c.sat_min, c.val_min), (300 - c.hue_hi, 255, 255)
        for x0, y0, x1, y1 in boxes:
            roi = image_bgr[y0:y1, x0:x1]
            cv2.inRange(cv2.cvtColor(roi, cv2.COLOR_RGB2HSV), lo, hi, dst=out[y0:y1, x0:x1])
        return out, boxes

    def detect(
        self, image_bgr: np.ndarray, boxes: list[list[int]] | None = None
    ) -> list[Detection]:
        """Detect red spheres in one (H, W, 3) uint8 BGR image -> detections (any order).

        boxes: where to look, [x0, y0, x1, y1] px (:meth:`candidate_boxes`), if already
        known (:class:`MultiScaleDetector` finds them on a half-scale decode); by default
        they are found on an area-averaged half-size copy."""
        img = np.asarray(image_bgr)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(
                f"detect: need an (H, W, 3) uint8 BGR image, got {img.shape} {img.dtype}"
            )
        H, W = img.shape[:2]
        if self.camera is not None and (W, H) != (self.camera.width_px, self.camera.height_px):
            raise ValueError(
                f"detect: image is {W}x{H} but the camera model is "
                f"{self.camera.width_px}x{self.camera.height_px}"
            )
        self.stats.images += 1
        m, boxes = self._mask_boxes(img, boxes)
        # one external contour per 8-connected blob (much cheaper than labelling with
        # stats), searched only inside the mask's candidate boxes
        contours = []
        for x0, y0, x1, y1 in boxes:
            cs, _ = cv2.findContours(
                m[y0:y1, x0:x1], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x0, y0)
            )
            contours.extend(cs)
        out: list[Detection] = []
        rects = [cv2.boundingRect(cnt) for cnt in contours]
        for k, cnt in enumerate(contours):
            x, y, w, h = rects[k]
            if w * h > self.cfg.max_area_frac * W * H and (
                cv2.contourArea(cnt) > self.cfg.max_area_frac * W * H
            ):
                self.stats.rejected_large += 1
                continue
            if w * h < self.cfg.min_area_px:
                self.stats.rejected_small += 1
                continue
            # alone: no other blob's box reaches this blob's padded box (_BLOB_PAD), so the
            # mask there is this blob's alone and its per-blob copy needs no masking
            x0, y0, x1, y1 = x - _BLOB_PAD, y - _BLOB_PAD, x + w + _BLOB_PAD, y + h + _BLOB_PAD
            alone = not any(
                j != k and rx < x1 and x0 < rx + rw and ry < y1 and y0 < ry + rh
                for j, (rx, ry, rw, rh) in enumerate(rects)
            )
            out.extend(self._blob(img, m, cnt, (x, y, w, h), alone))
        self.stats.detections += len(out)
        return out

    # ------------------------------------------------------------------------------------

    def _blob(self, img, m, cnt, bbox, alone=False) -> list[Detection]:
        """Detections from one blob (outer contour ``cnt``, bounding box ``bbox``). ``alone``:
        no other blob lies within ``_BLOB_PAD`` px of its box, so the mask there is its own."""
        H, W = img.shape[:2]
        x, y, w, h = bbox
        pad = _BLOB_PAD
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(W, x + w + pad), min(H, y + h + pad)
        hh, ww = y1 - y0, x1 - x0
        # the blob's own pixels, closed (3x3) to fill pinholes and notches that sensor noise
        # leaves; closing per blob never bridges the gap to a neighbouring blob
        if alone:
            blob = cv2.morphologyEx(m[y0:y1, x0:x1], cv2.MORPH_CLOSE, _K3)
            other = None
        else:
            blob = np.zeros((hh, ww), np.uint8)
            cv2.drawContours(blob, [cnt], -1, 255, -1, offset=(-x0, -y0))
            blob = cv2.bitwise_and(blob, m[y0:y1, x0:x1])
            blob = cv2.morphologyEx(blob, cv2.MORPH_CLOSE, _K3)
        area = cv2.countNonZero(blob)
        if area < self.cfg.min_area_px:
            self.stats.rejected_small += 1
            return []
        roi = img[y0:y1, x0:x1]
        d1 = cv2.dilate(blob, _K3)
        inner = cv2.erode(blob, _K3X)
        ring = cv2.subtract(cv2.dilate(d1, _K3, iterations=2), d1)
        band = cv2.subtract(d1, inner)
        if not alone:
            other = cv2.subtract(m[y0:y1, x0:x1], blob)  # other blobs near this one
            ring = cv2.subtract(ring, other)
            band = cv2.subtract(band, other)
        n_inner = cv2.countNonZero(inner)
        n_ring = cv2.countNonZero(ring)
        # Per-pixel coverage c from p - B = a·S - c·B (a = c·shade): shading scales the
        # sphere colour S but not its direction, so c is unaffected by it. B: local mean of
        # the ring around the blob in the pixel's direction from the blob centre;
        # S: interior mean (the reddest blob pixel for tiny blobs). Interior pixels count 1,
        # so c is only needed in the band between interior and one pixel outside the blob.
        if n_ring:
            mean, std = cv2.meanStdDev(roi, mask=ring)
            bg_all, sig_ch = mean.ravel(), std.ravel()
        else:
            bg_all, sig_ch = np.asarray(cv2.mean(roi)[:3]), np.zeros(3)
        if n_inner >= 3:
            sc = np.asarray(cv2.mean(roi, inner)[:3])
        else:
            pv, pu = np.nonzero(blob)
            pts = roi[pv, pu].astype(float)
            sc = pts[int(np.argmax(pts[:, 2] - 0.5 * (pts[:, 0] + pts[:, 1])))]
        nz = cv2.findNonZero(band)
        if nz is None:
            bu = bv = np.zeros(0, np.intp)
        else:
            nz = nz.reshape(-1, 2).astype(np.intp)
            bu, bv = nz[:, 0], nz[:, 1]
        p = roi[bv, bu].astype(np.float64)
        ss = float(sc @ sc)
        if n_ring and float(sig_ch.max()) > self.cfg.uniform_ring_std:
            # a varied ring (say the horizon behind the sphere): local background as the mean
            # ring colour in 16 angular sectors around the blob centre (cost ~ perimeter)
            rz = cv2.findNonZero(ring).reshape(-1, 2)
            ru, rv = rz[:, 0], rz[:, 1]
            rc = roi[rv, ru]  # (integer colours: the sector sums below are exact)
            cu0, cv0 = x + w / 2 - x0, y + h / 2 - y0
            S = _sector_image(cu0, cv0, hh, ww)
            if S is not None:  # uint8 sector indices
                sec_r, sec_b = S[rv, ru], S[bv, bu]
            else:
                sec_r, sec_b = _sectors(ru - cu0, rv - cv0), _sectors(bu - cu0, bv - cv0)
            sums = np.bincount((sec_r[:, None] * 4 + _C3).ravel(), rc.ravel(), 64).reshape(16, 4)
            cnt_s = np.bincount(sec_r, minlength=16)[:, None]
            sec_mean = np.where(cnt_s > 0, sums[:, :3] / np.maximum(cnt_s, 1), bg_all)
            # per sector k the unmixing is affine in p: c = p·V_k + g_k with
            # V_k = (sb·S - ss·B_k) / det_k, g_k = (ss·bb - sb²) / det_k (sb = B_k·S, bb = B_k·B_k)
            sb_k = sec_mean @ sc
            bb_k = (sec_mean * sec_mean).sum(axis=1)
            det_k = np.maximum(ss * bb_k - sb_k * sb_k, 1e-6)
            V = (sb_k[:, None] * sc - ss * sec_mean) / det_k[:, None]
            g_k = (ss * bb_k - sb_k * sb_k) / det_k
            wb = np.clip((p @ V.T)[np.arange(len(sec_b)), sec_b] + g_k[sec_b], 0.0, 1.0)
        else:  # one background colour: the same unmixing with scalars
            sb = float(bg_all @ sc)
            bb = float(bg_all @ bg_all)
            det = max(ss * bb - sb * sb, 1e-6)
            wb = np.clip((sb * (p @ sc - sb) - ss * (p @ bg_all - bb)) / det, 0.0, 1.0)
        # noise of c: d c / d p = (sb·S - ss·B) / det at the ring-mean background
        # (three-vectors: plain floats are cheaper than numpy here)
        b0, b1, b2 = bg_all.tolist()
        s0, s1, s2 = sc.tolist()
        sbb = b0 * s0 + b1 * s1 + b2 * s2
        den = max(ss * (b0 * b0 + b1 * b1 + b2 * b2) - sbb * sbb, 1e-6)
        sig_w = math.sqrt(
            sum(
                ((sbb * si - ss * bi) / den * ni) ** 2
                for si, bi, ni in zip((s0, s1, s2), (b0, b1, b2), sig_ch.tolist(), strict=True)
            )
        )
        # coverage-weighted pixel centroid: interior from moments, band explicitly
        small = area < self.cfg.small_area_px
        edge_cut = x == 0 or y == 0 or x + w == W or y + h == H
        # the roundness pre-test needs the blob's moments; then the interior's follow from
        # them minus the blob's edge pixels (all in the band), exactly, in integers
        mo_b = None
        if not edge_cut and (not small or self._rays is None):
            mo_b = cv2.moments(blob, binaryImage=True)
            e = blob[bv, bu] > 0
            m00 = mo_b["m00"] - float(np.count_nonzero(e))
            m10 = mo_b["m10"] - float(bu[e].sum())
            m01 = mo_b["m01"] - float(bv[e].sum())
        else:
            mo = cv2.moments(inner, binaryImage=True)
            m00, m10, m01 = mo["m00"], mo["m10"], mo["m01"]
        wsum = m00 + float(wb.sum())
        if wsum <= 0:
            self.stats.rejected_small += 1
            return []
        cu = (m10 + float(wb @ bu)) / wsum + x0
        cv_ = (m01 + float(wb @ bv)) / wsum + y0
        du, dv = bu + x0 - cu, bv + y0 - cv_
        var_n = float(((du * du + dv * dv) * (wb > 0)).sum()) * 0.5 * sig_w**2 / wsum**2
        diam = 2.0 * math.sqrt(wsum / math.pi)
        floor = self.cfg.sigma_floor_px + self.cfg.sigma_floor_frac * diam
        sigma = math.sqrt(var_n + floor**2)
        common = dict(area_px=wsum, bbox=bbox, diameter_px=diam)

        if edge_cut:
            if not small and self._solidity(cnt, area) < self.cfg.min_solidity:
                return self._merged((blob > 0).astype(np.uint8), (x0, y0), (W, H), sigma)
            # the free boundary: the blob's outer contour without the image border
            cp = cnt.reshape(-1, 2)
            free = (cp[:, 0] > 0) & (cp[:, 1] > 0) & (cp[:, 0] < W - 1) & (cp[:, 1] < H - 1)
            d = self._fit_boundary(None, (x0, y0), (W, H), None, cp[free].astype(float))
            if d is None:
                self.stats.rejected_edge += 1
                return []
            u, v, s_fit, method, _, _ = d
            return [
                Detection(
                    u,
                    v,
                    math.hypot(sigma, s_fit),
                    centroid_u_px=cu,
                    centroid_v_px=cv_,
                    angular_radius_rad=math.nan,
                    edge_cut=True,
                    merged=False,
                    method=method,
                    **common,
                )
            ]

        c_hat = None
        if self._rays is not None:
            s4 = np.asarray(cv2.mean(self._omray[y0:y1, x0:x1], inner)) * n_inner
            s4 = s4 + wb @ self._omray[bv + y0, bu + x0].astype(np.float64)
            c_hat = s4[:3] / math.sqrt(float(s4[:3] @ s4[:3]))
            omega = float(s4[3])
        if mo_b is not None and not self._round(mo_b, cnt, area):
            elong, solid = self._shape(cnt, c_hat, area)
            lim = self.cfg.max_elongation if c_hat is not None else self.cfg.max_elongation_pix
            if small:
                lim = max(lim, self.cfg.max_elongation_small)
            if elong > lim or (not small and solid < self.cfg.min_solidity):
                return self._merged((blob > 0).astype(np.uint8), (x0, y0), (W, H), sigma)
        if c_hat is None:
            return [
                Detection(
                    cu,
                    cv_,
                    sigma,
                    centroid_u_px=cu,
                    centroid_v_px=cv_,
                    angular_radius_rad=math.nan,
                    edge_cut=False,
                    merged=False,
                    method="pixel_centroid",
                    **common,
                )
            ]
        uv = self.camera.project_point(*c_hat.tolist())  # type: ignore[union-attr]
        alpha = math.acos(max(-1.0, 1.0 - omega / (2.0 * math.pi)))
        return [
            Detection(
                float(uv[0]),
                float(uv[1]),
                sigma,
                centroid_u_px=cu,
                centroid_v_px=cv_,
                angular_radius_rad=alpha,
                edge_cut=False,
                merged=False,
                method="ray_centroid",
                **common,
            )
        ]

    def _merged(self, blob01, org, size, sigma) -> list[Detection]:
        """Detections for a blob of touching spheres, or [] (counted) if it cannot be split."""
        parts = self._split(blob01, org, size)
        if not parts:
            self.stats.rejected_shape += 1
            return []
        self.stats.merged_split += 1
        W, H = size
        return [
            Detection(
                u,
                v,
                math.hypot(sigma, s_fit),
                area_px=a,
                bbox=bb,
                diameter_px=dm,
                centroid_u_px=cu_p,
                centroid_v_px=cv_p,
                angular_radius_rad=math.nan,
                edge_cut=bb[0] == 0 or bb[1] == 0 or bb[0] + bb[2] == W or bb[1] + bb[3] == H,
                merged=True,
                method=method,
            )
            for (u, v, s_fit, method, a, bb, dm, cu_p, cv_p) in parts
        ]

    def _round(self, mo: dict, cnt: np.ndarray, area_px: int) -> bool:
        """Cheap pre-test: nearly round in pixels and solid -> certainly one sphere (the
        exact test in ray space is only needed for blobs that fail this). ``mo``: the blob
        mask's ``cv2.moments``."""
        a, b, c = mo["mu20"], mo["mu02"], mo["mu11"]
        d = math.sqrt(max((a - b) ** 2 + 4 * c * c, 0.0))
        if a + b - d <= 0 or (a + b + d) / (a + b - d) > 1.08**2:
            return False
        hull = cv2.convexHull(cnt)
        hull_px = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
        return area_px / hull_px >= max(self.cfg.min_solidity, 0.93)

    def _shape(
        self, cnt: np.ndarray, c_hat: np.ndarray | None, area_px: int
    ) -> tuple[float, float]:
        """(elongation, solidity) of a blob from its outer contour. With a camera the contour
        is mapped to rays and measured in the tangent plane at the centre direction, where a
        sphere's outline is a circle whatever its off-axis angle; without one, in pixels."""
        pts = cnt.reshape(-1, 2)
        if c_hat is not None:
            r = self._rays[pts[:, 1], pts[:, 0]]  # type: ignore[index]
            cx_, cy_, cz_ = (float(v) for v in c_hat)
            n = math.hypot(cx_, cy_)  # c_hat is near the optical axis (x), so n > 0
            a = np.array([-cy_ / n, cx_ / n, 0.0])  # horizontal, perpendicular to c_hat
            b = np.array([-cz_ * a[1], cz_ * a[0], cx_ * a[1] - cy_ * a[0]])  # c_hat x a
            q = r @ np.stack([a, b], axis=1)
        else:
            q = pts.astype(float)
        q = q - q.mean(axis=0)
        # eigenvalues of the 2x2 scatter matrix [[a, c], [c, b]] in closed form
        a_, b_, c_ = (
            float(v) for v in ((q[:, 0] @ q[:, 0]), (q[:, 1] @ q[:, 1]), (q[:, 0] @ q[:, 1]))
        )
        d = math.sqrt(max((a_ - b_) ** 2 + 4.0 * c_ * c_, 0.0))
        n_q = len(q)
        ev0, ev1 = 0.5 * (a_ + b_ - d) / n_q, 0.5 * (a_ + b_ + d) / n_q
        elong = math.sqrt(ev1 / max(ev0, 1e-18))
        return elong, self._solidity(cnt, area_px)

    @staticmethod
    def _solidity(cnt: np.ndarray, area_px: int) -> float:
        """Blob pixel count over its convex hull's, in pixel counts: a digitised convex shape
        covers about its hull polygon's area plus half its perimeter plus one pixel (the
        polygon runs through pixel centres)."""
        hull = cv2.convexHull(cnt)
        return area_px / (cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0)

    def _boundary_points(self, part: np.ndarray, exclude: np.ndarray, org, size) -> np.ndarray:
        """Pixel coords (N, 2) of part's boundary pixels that touch the background, not the
        image border and not ``exclude`` (another part of the same blob)."""
        W, H = size
        x0, y0 = org
        padded = cv2.copyMakeBorder(part, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        er = cv2.erode(padded, _K3X)[1:-1, 1:-1]
        bnd = (part > 0) & (er == 0)
        if exclude is not None:
            near = cv2.dilate(exclude.astype(np.uint8), _K3, iterations=2) > 0
            bnd &= ~near
        ys, xs = np.nonzero(bnd)
        xs = xs + x0
        ys = ys + y0
        keep = (xs > 0) & (ys > 0) & (xs < W - 1) & (ys < H - 1)
        return np.stack([xs[keep], ys[keep]], axis=1).astype(float)

    def _fit_boundary(self, part, org, size, exclude, pts=None):
        """Fit the sphere's outline to the free boundary -> (u, v, sigma_fit_px, method,
        rms_px, radius_px) or None; rms_px: geometric residual of the boundary points.

        None also when the free boundary spans less than ``min_arc_deg`` of the fitted
        outline as seen from its centre, when the fit's sigma exceeds ``max_fit_sigma_px`` or
        its rms residual ``max_fit_rms_px``: a short or ragged arc pins the centre down too
        poorly to be worth reporting."""
        if pts is None:
            pts = self._boundary_points(part, exclude, org, size)
        fit = self._fit_points(pts)
        if fit is None:
            return None
        if fit[2] > self.cfg.max_fit_sigma_px or fit[4] > self.cfg.max_fit_rms_px:
            return None
        ang = np.sort(np.arctan2(pts[:, 1] - fit[1], pts[:, 0] - fit[0]))
        gap = max(float(np.diff(ang).max()), float(ang[0]) + 2 * math.pi - float(ang[-1]))
        if math.degrees(2 * math.pi - gap) < self.cfg.min_arc_deg:
            return None
        return fit

    def _fit_points(self, pts: np.ndarray):
        """Cap fit (with a camera) or circle fit to boundary pixels (N, 2); see _fit_boundary."""
        if len(pts) < self.cfg.min_fit_points:
            return None
        if max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1]))) < 3:
            return None
        if self._rays is not None:
            ip = pts.astype(np.intp)
            P = self._rays[ip[:, 1], ip[:, 0]]
            PtP = P.T @ P
            # Rays in one plane through the camera centre (boundary pixels on one straight
            # image line, without distortion) fix no cap: PtP is singular, exactly (inv
            # raises) or to rounding (a huge condition number; a real arc of >= 120 deg of
            # even a 3 px sphere stays below ~1e7). No fit then: the blob is dropped.
            try:
                PtP_inv = np.linalg.inv(PtP)
            except np.linalg.LinAlgError:
                return None
            if not float(np.sqrt((PtP * PtP).sum() * (PtP_inv * PtP_inv).sum())) < 1e12:
                return None
            n = PtP_inv @ P.sum(axis=0)  # least squares of P n = 1 (normal equations)
            nn = float(np.linalg.norm(n))
            if not (np.isfinite(nn) and nn > 1.0):
                return None
            # p·n - 1 = cos(alpha + d)/cos(alpha) - 1 ≈ -tan(alpha)·d for a boundary point
            # displaced by the angle d: residuals are in units of tan(alpha)·angle.
            tan_a = math.sqrt(nn * nn - 1.0)
            res = P @ n - 1.0
            dof = max(len(P) - 3, 1)
            s2 = max(float(res @ res) / dof, (tan_a * 0.3 / self._fpx) ** 2)
            cov = s2 * PtP_inv
            c_hat = n / nn
            # centre-direction covariance: components of cov perpendicular to c_hat / |n|
            # (trace of Pp·cov·Pp with Pp = I - c c^T, a projector: trace(cov) - c^T cov c)
            tr_perp = (float(np.trace(cov)) - float(c_hat @ cov @ c_hat)) / nn**2
            sig = self._fpx * math.sqrt(max(tr_perp / 2.0, 0.0))
            if c_hat[0] <= 1e-3:
                return None
            uv = self.camera.project_point(*c_hat.tolist())  # type: ignore[union-attr]
            rms_px = self._fpx * math.sqrt(float(res @ res) / len(P)) / tan_a
            r_px = self._fpx * math.atan(tan_a)
            return float(uv[0]), float(uv[1]), sig, "cap_fit", rms_px, r_px
        # Kasa circle fit in pixels: u^2 + v^2 + D u + E v + F = 0; a radial error dr of a
        # point gives a residual of about 2·r·dr.
        # Degenerate input: boundary points on one straight line (say the free boundary of a
        # blob spanning the whole image width is a single row) fix no circle: A has rank < 3
        # and A^T A is singular. Such a blob is dropped (None -> stats.rejected_edge, or
        # rejected_shape for a split part) instead of raising numpy's LinAlgError.
        A = np.column_stack([pts, np.ones(len(pts))])
        b = -(pts**2).sum(axis=1)
        sol, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
        if rank < 3:
            return None
        uc, vc = -sol[0] / 2, -sol[1] / 2
        r2 = uc * uc + vc * vc - sol[2]
        if not r2 > 0:
            return None
        res = A @ sol - b
        s2 = max(float(res @ res) / max(len(pts) - 3, 1), (2.0 * math.sqrt(r2) * 0.3) ** 2)
        try:
            cov = s2 * np.linalg.inv(A.T @ A)
        except np.linalg.LinAlgError:  # rank 3 by lstsq's tolerance but singular here
            return None
        sig = math.sqrt(max((cov[0, 0] + cov[1, 1]) / 8.0, 0.0))  # var(uc) = var(D)/4
        r = math.sqrt(r2)
        rms_px = math.sqrt(float(np.mean((np.hypot(pts[:, 0] - uc, pts[:, 1] - vc) - r) ** 2)))
        return float(uc), float(vc), sig, "circle_fit", rms_px, r

    def _split(self, blob, org, size):
        """Split a blob of touching spheres at its distance-transform peaks; fit each part to
        its own free boundary. Returns a list of per-part tuples, or [] if not splittable."""
        dt = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
        dmax = float(dt.max())
        if dmax < 2.0:
            return []
        mx = cv2.dilate(dt, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        pk = ((dt >= mx - 1e-4) & (dt >= 2.0)).astype(np.uint8)
        n, lab = cv2.connectedComponents(pk, connectivity=8)
        peaks = []
        for i in range(1, n):
            ys, xs = np.nonzero(lab == i)
            j = int(np.argmax(dt[ys, xs]))
            peaks.append((float(xs[j]), float(ys[j]), float(dt[ys[j], xs[j]])))
        # merge peaks lying inside another peak's inscribed circle
        peaks.sort(key=lambda p: -p[2])
        kept: list[tuple[float, float, float]] = []
        for p in peaks:
            if all(math.hypot(p[0] - q[0], p[1] - q[1]) > max(q[2], 2.0) for q in kept):
                kept.append(p)
        if len(kept) < 2:
            return []
        ys, xs = np.nonzero(blob)
        score = np.stack([np.hypot(xs - p[0], ys - p[1]) - p[2] for p in kept], axis=1)
        owner = np.argmin(score, axis=1)
        out = []
        x0, y0 = org
        for i in range(len(kept)):
            part = np.zeros_like(blob)
            part[ys[owner == i], xs[owner == i]] = 1
            rest = (blob > 0) & (part == 0)
            d = self._fit_boundary(part, org, size, rest)
            if d is None:  # a part we cannot explain as a sphere: drop the whole blob
                return []
            py, px = np.nonzero(part)
            # accept a part only if it looks like (part of) one disk: boundary on the fitted
            # outline, and the part inside it (an ellipse or a bar cut in pieces fails this)
            u, v, _, _, rms_px, r_px = d
            inside = np.hypot(px + x0 - u, py + y0 - v) <= 1.15 * r_px + 1.5
            if rms_px > self.cfg.max_fit_rms_px or inside.mean() < 0.97:
                return []
            d = d[:4]
            a = float(part.sum())
            bb = (int(px.min() + x0), int(py.min() + y0), int(np.ptp(px) + 1), int(np.ptp(py) + 1))
            out.append(
                (
                    *d,
                    a,
                    bb,
                    2.0 * math.sqrt(a / math.pi),
                    float(px.mean() + x0),
                    float(py.mean() + y0),
                )
            )
        return out


class EncodedImage(Protocol):
    """A frame that decodes at full or half resolution on demand
    (:class:`visavoid.vision.frames.JpegImage`)."""

    width_px: int
    height_px: int

    def half_bgr(self) -> np.ndarray | None:
        """(H/2, W/2, 3) uint8 BGR, or None if it does not decode."""
        ...

    def bgr(self) -> np.ndarray | None:
        """(H, W, 3) uint8 BGR, or None if it does not decode."""
        ...


class MultiScaleDetector:
    """:class:`RedSphereDetector` for JPEG frames: spheres that are large in the image are
    measured on the half-resolution decode.

    libjpeg decodes at 1/2 scale in the DCT domain (an area-like average; 4:2:0 chroma at
    its own resolution) in about 60% of the time of a full decode. The candidate test
    (:meth:`RedSphereDetector.loose_candidates`) runs on that image in any case. If every
    candidate is at least ``min_half_side_px`` wide and high on it (16 full pixels by
    default), the frame is measured there, by a detector with the half-resolution camera
    (:meth:`visavoid.core.camera.CameraModel.half_resolution`), and the detections are mapped
    to full-resolution pixels (``Detection.scale == 2``, ``sigma_px`` doubled with them).
    A smaller candidate within ``RIM_PX`` of a large one's box counts as its rim (a speck
    of JPEG chroma or noise at the sphere's edge, which the full path finds too small to
    measure). Otherwise (a small or distant sphere, a sliver at the border) the frame is
    decoded in full and measured as :class:`RedSphereDetector` does. Plain BGR images (VideoCapture)
    always take the full-resolution path.

    Counters: ``frames_half`` / ``frames_full`` (which path each encoded frame took;
    frames with no candidate count as half), ``frames_plain``.
    """

    def __init__(
        self,
        camera=None,
        config: DetectorConfig | None = None,
        min_half_side_px: int = 8,
    ):
        self.full = RedSphereDetector(camera, config)
        #: None for an odd-sized camera: every frame takes the full-resolution path
        self.half: RedSphereDetector | None = RedSphereDetector(None, config)
        if camera is not None:
            if camera.width_px % 2 or camera.height_px % 2:
                self.half = None
            else:
                self.half = RedSphereDetector(camera.half_resolution(), config)
        self.min_half_side_px = int(min_half_side_px)
        self.frames_half = 0
        self.frames_full = 0
        self.frames_plain = 0

    def detect(self, image: np.ndarray | EncodedImage) -> list[Detection]:
        """Detections in full-resolution pixels for a BGR image or an encoded frame;
        ValueError if the frame does not decode."""
        if isinstance(image, np.ndarray):
            self.frames_plain += 1
            return self.full.detect(image)
        W, H = int(image.width_px), int(image.height_px)
        if self.half is None or W % 2 or H % 2:
            self.frames_full += 1
            return self.full.detect(self._full_image(image))
        half = image.half_bgr()
        if half is None or half.shape != (H // 2, W // 2, 3):
            raise ValueError(f"frame does not decode to {W // 2}x{H // 2} at half scale")
        # the frame's restart intervals, if its decoder split it there: equal bands, keyed
        rects = self.full.loose_candidates(half, getattr(image, "half_intervals", None))
        if not rects:
            self.frames_half += 1
            return []
        if self._half_scale_will_do(rects):
            self.frames_half += 1
            boxes = RedSphereDetector.candidate_boxes(rects, 1, 2, (W // 2, H // 2))
            return [d.from_half_resolution() for d in self.half.detect(half, boxes)]
        self.frames_full += 1
        boxes = RedSphereDetector.candidate_boxes(rects, 2, 4, (W, H))
        return self.full.detect(self._full_image(image), boxes)

    def _half_scale_will_do(self, rects: list[tuple[int, int, int, int]]) -> bool:
        """True when every candidate (x, y, w, h), half-scale px, is large enough to measure
        there, or lies on the rim of one that is (within RIM_PX of its box): a speck of
        chroma or noise at a large sphere's edge, which the full-resolution path would
        reject as too small, is no reason to decode the frame in full."""
        m, g = self.min_half_side_px, RIM_PX
        large = [r for r in rects if min(r[2], r[3]) >= m]
        return all(
            min(w, h) >= m
            or any(
                x >= lx - g and y >= ly - g and x + w <= lx + lw + g and y + h <= ly + lh + g
                for lx, ly, lw, lh in large
            )
            for x, y, w, h in rects
        )

    @staticmethod
    def _full_image(image: EncodedImage) -> np.ndarray:
        img = image.bgr()
        if img is None:
            raise ValueError(f"frame does not decode to {image.width_px}x{image.height_px}")
        return img


__all__ = [
    "CameraLike",
    "Detection",
    "DetectorConfig",
    "DetectorStats",
    "EncodedImage",
    "MultiScaleDetector",
    "RedSphereDetector",
]
