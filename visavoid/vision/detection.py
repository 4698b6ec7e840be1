"""The detector's data types: the camera it needs, its thresholds, its counters and its output.

:class:`Detection` is one measured sphere centre in raw (distorted) pixels, with its 1-sigma
noise per axis; :class:`DetectorConfig` holds the thresholds of every stage (hue in OpenCV
units 0..180, saturation and value 0..255, areas px², angles deg); :class:`DetectorStats`
counts what :class:`visavoid.vision.detector.RedSphereDetector` kept and rejected.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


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
    #: small blobs with a camera (below ``small_area_px``): largest elongation of their
    #: coverage in ray space, ``max(floor, 1 + k / sqrt(area_px))`` (its scatter for a
    #: sphere falls as 1/sqrt(area)); see :meth:`small_elongation_limit`
    small_elongation_k: float = 1.3
    small_elongation_floor: float = 1.2
    min_solidity: float = 0.88
    min_fit_points: int = 8
    #: smallest arc (deg) of free boundary around a fitted centre (edge-cut and split parts)
    min_arc_deg: float = 120.0
    #: largest 1-sigma (px) of a fitted centre worth reporting
    max_fit_sigma_px: float = 3.0
    #: largest rms distance (px) of a free boundary from its fitted outline
    max_fit_rms_px: float = 0.8
    #: a blob that is not one sphere and does not split at its distance-transform peaks is
    #: tried as a near sphere in front of farther ones (:func:`visavoid.vision.fit.split_occluded`)
    occlusion_split: bool = True
    #: with occlusion_split: a blob (not small) whose outer contour strays from a circle
    #: about its centre by more than max(px, frac x diameter) is not one sphere
    #: (:func:`visavoid.vision.components.outline_spread_px`)
    outline_spread_px: float = 2.5
    outline_spread_frac: float = 0.04
    #: :class:`visavoid.vision.detector.MultiScaleDetector`: a frame whose half-scale pass
    #: finds a blob that may be overlapping spheres is measured at full resolution instead
    defer_overlaps: bool = True
    #: a blob the other splits do not explain is tried as overlapping spheres in any
    #: arrangement, circles found one at a time on its outline
    #: (:func:`visavoid.vision.fit.split_circles`)
    circle_split: bool = True
    #: with circle_split: a blob that passes as round but whose outline spread is above this
    #: fraction of the limit is tried with split_circles too, and measured as one sphere if
    #: it finds fewer than two (rendered lone spheres, 6-45 px in radius: at most 0.48)
    circle_split_doubt: float = 0.6
    #: the same at half scale, where a blob in that band is deferred to full resolution
    #: (defer_overlaps): the coarser pixels spread a lone sphere's outline more (at most
    #: 0.70 of the limit on rendered spheres 8-45 px in radius; at 0.6 one lone sphere in
    #: seven sent its frame to full resolution); pairs 60-95 % hidden: 0.75 and up
    defer_doubt: float = 0.8

    def outline_spread_limit(self, diameter_px: float) -> float:
        """Largest outline spread (px) of one sphere ``diameter_px`` across."""
        return max(self.outline_spread_px, self.outline_spread_frac * diameter_px)

    #: ring colour spread (DN, any channel) up to which the background is taken as uniform
    uniform_ring_std: float = 12.0
    #: floor of sigma_px, px: discretisation, shading and background-model error
    sigma_floor_px: float = 0.12
    sigma_floor_frac: float = 0.001  # times diameter_px

    def small_elongation_limit(self, area_px: int) -> float:
        """Largest coverage elongation (ray space) of a small blob of ``area_px`` pixels
        still taken as one sphere. Measured on rendered spheres 3-14 px across (noise 2 and
        4 DN, lossless and JPEG q90): at most 1.32 at 8 px, 1.25 at 20-35 px, 1.18 at
        35-55 px, under this limit (but one 5 px sphere in 1,211 at noise 4 with JPEG goes
        over it: one frame's miss of a far sphere); red boxes on the ground
        (``distractors``) measure 1.3-1.5 median. k = 1.5 keeps that sphere but lets more
        boxes through, and their tracks steered a regression layout 17 m off its
        waypoint."""
        return max(self.small_elongation_floor, 1.0 + self.small_elongation_k / math.sqrt(area_px))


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


@dataclass(frozen=True)
class RayTables:
    """Per-pixel ray geometry of a camera, computed once: ``rays`` (H, W, 3) unit rays in
    F_C, ``omega`` (H, W) solid angle per pixel (sr), ``omray`` (H, W, 4) float32
    [Ω·ray, Ω] (summed over a mask with one ``cv2.mean`` call), ``fpx`` px per radian near
    the axis (1 / sqrt(median Ω))."""

    camera: CameraLike
    rays: np.ndarray
    omega: np.ndarray
    omray: np.ndarray
    fpx: float


def ray_tables(cam: CameraLike) -> RayTables:
    """The :class:`RayTables` of ``cam`` (undistorts every pixel centre)."""
    W, H = int(cam.width_px), int(cam.height_px)
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xy = cam.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(H, W, 2)
    rays = np.concatenate([np.ones((H, W, 1)), xy], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    du = np.gradient(rays, axis=1)
    dv = np.gradient(rays, axis=0)
    omega = np.linalg.norm(np.cross(du, dv), axis=-1)
    omray = np.concatenate([rays * omega[..., None], omega[..., None]], axis=-1).astype(np.float32)
    fpx = 1.0 / math.sqrt(float(np.median(omega)))
    return RayTables(cam, rays, omega, omray, fpx)
