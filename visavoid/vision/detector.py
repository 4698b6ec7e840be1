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
   cannot be split, or any part of which fails its fit, is tried as a near sphere in
   front of farther ones, their centres inside its disc (:func:`visavoid.vision.fit.split_occluded`:
   the whole front disc from its outline's arc, and each crescent beside it that fits an
   outline of its own; if those leave a tenth of the blob unexplained, the circles of
   :func:`~visavoid.vision.fit.split_circles` are taken instead, if any); failing that it
   is dropped and counted in ``stats.rejected_shape`` (no measurement is better than a
   wrong one for the tracker). No splitter reports a circle under 5 px beside one twice
   its size: that is a red speck touching the sphere (:func:`~visavoid.vision.fit.is_bump`).
   A small blob (under ``small_area_px``) has a mask outline of a few steps, so with a
   camera its elongation is measured on its sub-pixel coverage in ray space instead
   (:func:`visavoid.vision.coverage.coverage_elongation`), against a limit that loosens
   as 1/sqrt(area) (:meth:`DetectorConfig.small_elongation_limit`); above it the blob is
   dropped (too small to split) and counted the same way. This rejects most of the
   ``distractors`` preset's red boxes on the ground, seen obliquely; the smallest, a few
   px across, are as round as a sphere that size and pass.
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

Stages, one module each: :mod:`visavoid.vision.segment` (step 1),
:mod:`visavoid.vision.components` (steps 2, 3 and the shape tests of 6),
:mod:`visavoid.vision.coverage` (steps 4, 5 and the noise estimate),
:mod:`visavoid.vision.fit` (the fits and splits of 6 and 7); the types live in
:mod:`visavoid.vision.detection`. This module composes them and re-exports the public names.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from typing import Protocol

import cv2
import numpy as np

from visavoid.vision.components import (
    blob_contours,
    blob_masks,
    blob_roi,
    closed_blob,
    is_alone,
    one_sphere_shape,
    outline_spread_px,
    solidity,
    touches_border,
)
from visavoid.vision.coverage import (
    Centroid,
    blob_coverage,
    coverage_elongation,
    interior_moments,
    mean_ray,
    weighted_centroid,
)
from visavoid.vision.detection import (
    CameraLike,
    Detection,
    DetectorConfig,
    DetectorStats,
    RayTables,
    ray_tables,
)
from visavoid.vision.fit import (
    SPLIT_COVER,
    Fit,
    fit_boundary,
    fit_points,
    off_border,
    split_blob,
    split_circles,
    split_occluded,
)
from visavoid.vision.segment import LooseMaskCache, RedMask, loose_candidates, red_mask
from visavoid.vision.segment import candidate_boxes as _candidate_boxes

#: half-scale px around a large candidate's box within which a small one is its rim
#: (MultiScaleDetector): the paper flight's specks sit 1-3 px off the sphere's box
RIM_PX = 3


class RedSphereDetector:
    """Detects red spheres. ``camera``: optional CameraModel (same image size as the frames)
    for the projection-centre estimate; without it centroids are reported."""

    def __init__(
        self,
        camera: CameraLike | None = None,
        config: DetectorConfig | None = None,
        defer_scale: int = 0,
    ):
        self.camera = camera
        self.cfg = config or DetectorConfig()
        self.stats = DetectorStats()
        #: > 0: this detector measures a 1/defer_scale image for :class:`MultiScaleDetector`,
        #: and a blob that may be overlapping spheres (other than two touching side by
        #: side) is not measured here but sets :attr:`deferred`, for the frame to be
        #: measured at full resolution (class doc there)
        self.defer_scale = int(defer_scale)
        #: the last :meth:`detect` left a blob to the full-resolution pass (defer_scale > 0)
        self.deferred = False
        #: per-pixel rays and solid angles of the camera (None without one)
        self._geo: RayTables | None = None if camera is None else ray_tables(camera)
        self._mask = RedMask()  # one mask buffer for the detector's life
        # loose_candidates' mask of a band by its key (band_keys), for one image size
        self._loose = LooseMaskCache()
        self._loose_cache = self._loose.bands  # the masks by key (read by tests)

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
        return loose_candidates(small_bgr, self.cfg, band_keys, self._loose)

    @staticmethod
    def candidate_boxes(
        rects: list[tuple[int, int, int, int]], factor: int, pad: int, size: tuple[int, int]
    ) -> list[list[int]]:
        """Boxes [x0, y0, x1, y1] in the pixels of a (W, H) image ``size``: each rect scaled
        by ``factor``, padded by ``pad`` px, clipped, and overlapping boxes merged, so that
        every blob lies inside exactly one box."""
        return _candidate_boxes(rects, factor, pad, size)

    def _mask_boxes(self, image_bgr: np.ndarray, boxes: list[list[int]] | None = None):
        """(mask, candidate boxes [(x0, y0, x1, y1)]): see :meth:`mask` and
        :func:`visavoid.vision.segment.red_mask`."""
        return red_mask(image_bgr, self.cfg, self._mask, boxes)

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
        self.deferred = False
        m, boxes = self._mask_boxes(img, boxes)
        contours = blob_contours(m, boxes)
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
            out.extend(self._blob(img, m, cnt, (x, y, w, h), is_alone(k, rects)))
            if self.deferred:  # the whole frame goes to the full-resolution pass
                break
        self.stats.detections += len(out)
        return out

    # ------------------------------------------------------------------------------------

    def _blob(self, img, m, cnt, bbox, alone=False) -> list[Detection]:
        """Detections from one blob (outer contour ``cnt``, bounding box ``bbox``). ``alone``:
        no other blob lies within ``BLOB_PAD`` px of its box, so the mask there is its own."""
        cfg = self.cfg
        H, W = img.shape[:2]
        x, y, w, h = bbox
        roi = x0, y0, x1, y1 = blob_roi(bbox, (W, H))
        blob = closed_blob(m, cnt, roi, alone)
        area = cv2.countNonZero(blob)
        if area < cfg.min_area_px:
            self.stats.rejected_small += 1
            return []
        masks = blob_masks(blob, None if alone else m[y0:y1, x0:x1])
        cov = blob_coverage(img[y0:y1, x0:x1], masks, (x + w / 2 - x0, y + h / 2 - y0), cfg)
        small = area < cfg.small_area_px
        edge_cut = touches_border(bbox, (W, H))
        # the roundness pre-test needs the blob's moments; then the interior's follow
        m00, m10, m01, mo_b = interior_moments(
            masks, cov, not edge_cut and (not small or self._geo is None)
        )
        cen = weighted_centroid((m00, m10, m01), cov, (x0, y0), cfg)
        if cen is None:
            self.stats.rejected_small += 1
            return []
        common = dict(area_px=cen.wsum, bbox=bbox, diameter_px=cen.diameter_px)
        if edge_cut:
            if not small and solidity(cnt, area) < cfg.min_solidity:
                return self._overlapping(blob, (x0, y0), (W, H), cen.sigma_px)
            return self._edge_cut(cnt, (W, H), cen, common)
        c_hat = omega = None
        if self._geo is not None:
            c_hat, omega = mean_ray(self._geo.omray, roi, masks, cov)
        rays = None if self._geo is None else self._geo.rays
        if mo_b is not None and not one_sphere_shape(mo_b, cnt, area, c_hat, rays, small, cfg):
            return self._overlapping(blob, (x0, y0), (W, H), cen.sigma_px)
        if not small and cfg.occlusion_split:
            # round and solid enough, but a crescent beside a disc (a sphere partly behind
            # a nearer one) bulges its outline: its centroid would be neither sphere's
            fpx = self._geo.fpx if self._geo is not None else 1.0
            spread = outline_spread_px(cnt, c_hat, rays, fpx)
            limit = self._spread_limit(cen.diameter_px)
            if spread > limit:
                return self._overlapping(blob, (x0, y0), (W, H), cen.sigma_px)
            doubt = cfg.defer_doubt if self.defer_scale else cfg.circle_split_doubt
            if cfg.circle_split and spread > doubt * limit:
                # round enough, but not as round as one sphere: two nearly concentric?
                if self.defer_scale:
                    return self._defer()
                parts = split_circles((blob > 0).astype(np.uint8), (x0, y0), (W, H), cfg, self._geo)
                if parts:
                    return self._parts(parts, (W, H), cen.sigma_px)
        if mo_b is None and c_hat is not None and rays is not None:
            # a small blob (a few px across): its mask outline is all steps, its coverage is not
            elong = coverage_elongation(rays, roi, masks, cov, c_hat)
            if elong > cfg.small_elongation_limit(area):  # too small to split: dropped
                if self.defer_scale:
                    return self._defer()
                self.stats.rejected_shape += 1
                return []
        return [self._centre(cen, c_hat, omega, common)]

    def _edge_cut(self, cnt, size, cen: Centroid, common: dict) -> list[Detection]:
        """The detection of a convex blob cut by the image border: its centre fitted to the
        outer contour without the image border, or [] (counted) if the fit fails."""
        cp = cnt.reshape(-1, 2)
        free = off_border(cp[:, 0], cp[:, 1], size)
        d = fit_boundary(cp[free].astype(float), self.cfg, self._geo)
        if d is None:
            self.stats.rejected_edge += 1
            return []
        u, v, s_fit, method, _, _ = d
        return [
            Detection(
                u,
                v,
                math.hypot(cen.sigma_px, s_fit),
                centroid_u_px=cen.cu,
                centroid_v_px=cen.cv,
                angular_radius_rad=math.nan,
                edge_cut=True,
                merged=False,
                method=method,
                **common,
            )
        ]

    def _centre(
        self, cen: Centroid, c_hat: np.ndarray | None, omega: float | None, common: dict
    ) -> Detection:
        """The detection of one unclipped sphere: the mean ray ``c_hat`` (solid angle
        ``omega``) projected back, or the pixel centroid without a camera."""
        if c_hat is None:
            return Detection(
                cen.cu,
                cen.cv,
                cen.sigma_px,
                centroid_u_px=cen.cu,
                centroid_v_px=cen.cv,
                angular_radius_rad=math.nan,
                edge_cut=False,
                merged=False,
                method="pixel_centroid",
                **common,
            )
        uv = self.camera.project_point(*c_hat.tolist())  # type: ignore[union-attr]
        alpha = math.acos(max(-1.0, 1.0 - omega / (2.0 * math.pi)))  # type: ignore[operator]
        return Detection(
            float(uv[0]),
            float(uv[1]),
            cen.sigma_px,
            centroid_u_px=cen.cu,
            centroid_v_px=cen.cv,
            angular_radius_rad=alpha,
            edge_cut=False,
            merged=False,
            method="ray_centroid",
            **common,
        )

    def _spread_limit(self, diameter_px: float) -> float:
        """The outline-spread limit (px of this detector's image) for a blob of that
        diameter: the config's, or with ``defer_scale`` the full-resolution one in these
        pixels (a crescent's bulge of 2.5 px is 1.25 px here)."""
        if not self.defer_scale:
            return self.cfg.outline_spread_limit(diameter_px)
        k = self.defer_scale
        return self.cfg.outline_spread_limit(k * diameter_px) / k

    def _overlapping(self, blob, org, size, sigma) -> list[Detection]:
        """A blob that is not one sphere's disc: split (:meth:`_merged`); with
        ``defer_scale``, only spheres touching side by side are split here
        (:func:`~visavoid.vision.fit.split_blob`, as before the deferral), any other blob is
        deferred to the full-resolution pass."""
        blob01 = (blob > 0).astype(np.uint8)
        if self.defer_scale:
            parts = split_blob(blob01, org, size, self.cfg, self._geo)
            if parts:
                return self._parts(parts, size, sigma)
            return self._defer()
        return self._merged(blob01, org, size, sigma)

    def _defer(self) -> list[Detection]:
        """Leave this frame to the full-resolution pass (``defer_scale``): no detections."""
        self.deferred = True
        return []

    def _merged(self, blob01, org, size, sigma) -> list[Detection]:
        """Detections for a blob of touching spheres, or [] (counted) if it cannot be split."""
        parts = split_blob(blob01, org, size, self.cfg, self._geo)
        if not parts and self.cfg.occlusion_split:  # a near sphere in front of farther ones?
            parts = split_occluded(blob01, org, size, self.cfg, self._geo)
            # (a SplitPart's [4] is its area_px)
            if parts and sum(p[4] for p in parts) < SPLIT_COVER * int(blob01.sum()):
                # a piece beside the front disc was passed over (its outline spoilt, say by
                # a red speck touching it): circles on the outline may explain the blob
                parts = self._circles(blob01, org, size) or parts
        if not parts:  # overlapping spheres, any arrangement?
            parts = self._circles(blob01, org, size)
        if not parts:
            self.stats.rejected_shape += 1
            return []
        return self._parts(parts, size, sigma)

    def _circles(self, blob01, org, size) -> list:
        """:func:`~visavoid.vision.fit.split_circles` of a blob (hh, ww) 0/1 whose ROI starts
        at org, or [] with ``circle_split`` off."""
        if not self.cfg.circle_split:
            return []
        return split_circles(blob01, org, size, self.cfg, self._geo)

    def _parts(self, parts: list, size: tuple[int, int], sigma: float) -> list[Detection]:
        """The detections (``merged=True``) of a split blob's parts (fit.SplitPart); sigma:
        the blob's image-noise sigma px, combined with each part's fit sigma."""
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

    def _fit_points(self, pts: np.ndarray) -> Fit | None:
        """Cap or circle fit to boundary pixels (N, 2): :func:`visavoid.vision.fit.fit_points`."""
        return fit_points(pts, self.cfg, self._geo)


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
    decoded in full and measured as :class:`RedSphereDetector` does. So is a frame in which
    the half-scale pass finds a blob that may be overlapping spheres (not one sphere's
    shape and not two touching side by side, which :func:`~visavoid.vision.fit.split_blob`
    splits there; or an outline spread over the full-resolution limit in half-scale px, or
    over ``defer_doubt`` of it, where two nearly concentric spheres lie): at half
    scale a near sphere's disc is under the occlusion split's minimum radius and a
    crescent's bulge under the spread limit, so such blobs were dropped or measured at the
    union's centroid (random layout 15 of seed 16: two spheres 12 and 13 px in radius,
    9 px apart, measured 5.8 and 3.6 px off their centres or not at all; at full
    resolution both within 0.5 px). Plain BGR images (VideoCapture)
    always take the full-resolution path.

    Counters: ``frames_half`` / ``frames_full`` (which path each encoded frame took;
    frames with no candidate count as half), ``frames_deferred`` (of frames_full, those
    the half-scale pass deferred), ``frames_plain``.
    """

    def __init__(
        self,
        camera=None,
        config: DetectorConfig | None = None,
        min_half_side_px: int = 8,
    ):
        self.full = RedSphereDetector(camera, config)
        defer = 2 if self.full.cfg.defer_overlaps else 0
        #: None for an odd-sized camera: every frame takes the full-resolution path
        self.half: RedSphereDetector | None = RedSphereDetector(None, config, defer_scale=defer)
        if camera is not None:
            if camera.width_px % 2 or camera.height_px % 2:
                self.half = None
            else:
                self.half = RedSphereDetector(camera.half_resolution(), config, defer)
        self.min_half_side_px = int(min_half_side_px)
        self.frames_half = 0
        self.frames_full = 0
        self.frames_plain = 0
        #: frames that took the full-resolution path because the half-scale pass deferred
        #: a blob of overlapping spheres (counted in frames_full too)
        self.frames_deferred = 0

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
            boxes = RedSphereDetector.candidate_boxes(rects, 1, 2, (W // 2, H // 2))
            found = self.half.detect(half, boxes)
            if not self.half.deferred:
                self.frames_half += 1
                return [d.from_half_resolution() for d in found]
            self.frames_deferred += 1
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
