"""Connected components of the red mask and the geometry of one blob.

One external contour per 8-connected blob (``findContours``, much cheaper than labelling
with stats), searched only inside the candidate boxes. Per blob, in its box padded by
``BLOB_PAD`` px (its ROI): its mask closed (3x3) to fill pinholes and notches left by sensor
noise (closing per blob never bridges the gap to a neighbouring blob; no opening, which
would erase the smallest spheres, 3 px across), its interior, its edge band and a
background ring. Shape tests: roundness pre-test in pixels, elongation (in ray space with
a camera) and solidity. Pixel coordinates: (u, v) = (column, row); contours are (N, 1, 2)
int32 (u, v).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from visavoid.vision.detection import DetectorConfig

K3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
K3X = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
BLOB_PAD = 3  # px around a blob's box: its background ring lies within


def blob_contours(m: np.ndarray, boxes: list[list[int]]) -> list[np.ndarray]:
    """Outer contours (image px) of the blobs of mask ``m`` (H, W) inside ``boxes``
    [x0, y0, x1, y1]; every blob lies inside exactly one box."""
    contours = []
    for x0, y0, x1, y1 in boxes:
        cs, _ = cv2.findContours(
            m[y0:y1, x0:x1], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x0, y0)
        )
        contours.extend(cs)
    return contours


def is_alone(k: int, rects: list[tuple[int, int, int, int]]) -> bool:
    """True when no other blob's box (x, y, w, h) reaches blob k's box padded by
    ``BLOB_PAD``: the mask there is blob k's alone, so its copy needs no masking."""
    x, y, w, h = rects[k]
    x0, y0, x1, y1 = x - BLOB_PAD, y - BLOB_PAD, x + w + BLOB_PAD, y + h + BLOB_PAD
    return not any(
        j != k and rx < x1 and x0 < rx + rw and ry < y1 and y0 < ry + rh
        for j, (rx, ry, rw, rh) in enumerate(rects)
    )


def blob_roi(bbox: tuple[int, int, int, int], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) px: the blob box (x, y, w, h) padded by ``BLOB_PAD``, clipped to the
    (W, H) image ``size``."""
    W, H = size
    x, y, w, h = bbox
    pad = BLOB_PAD
    x0, y0 = max(0, x - pad), max(0, y - pad)
    x1, y1 = min(W, x + w + pad), min(H, y + h + pad)
    return x0, y0, x1, y1


def closed_blob(
    m: np.ndarray, cnt: np.ndarray, roi: tuple[int, int, int, int], alone: bool
) -> np.ndarray:
    """The blob's own pixels in its ROI, (hh, ww) uint8 0/255, closed (3x3). Unless
    ``alone``, other blobs' pixels are masked out by filling its contour first."""
    x0, y0, x1, y1 = roi
    if alone:
        return cv2.morphologyEx(m[y0:y1, x0:x1], cv2.MORPH_CLOSE, K3)
    blob = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(blob, [cnt], -1, 255, -1, offset=(-x0, -y0))
    blob = cv2.bitwise_and(blob, m[y0:y1, x0:x1])
    return cv2.morphologyEx(blob, cv2.MORPH_CLOSE, K3)


@dataclass
class BlobMasks:
    """A blob's masks in its ROI, (hh, ww) uint8 0/255 each: ``blob`` (closed), ``inner``
    (its interior: eroded), ``band`` (interior to one pixel outside: where coverage is
    fractional) and ``ring`` (the background two pixels beyond that); other blobs' pixels
    are left out of band and ring."""

    blob: np.ndarray
    inner: np.ndarray
    band: np.ndarray
    ring: np.ndarray


def blob_masks(blob: np.ndarray, m_roi: np.ndarray | None) -> BlobMasks:
    """Interior, edge band and background ring of a closed ``blob`` (hh, ww); ``m_roi``:
    the red mask over the same ROI when other blobs are near (None when it is alone)."""
    d1 = cv2.dilate(blob, K3)
    inner = cv2.erode(blob, K3X)
    ring = cv2.subtract(cv2.dilate(d1, K3, iterations=2), d1)
    band = cv2.subtract(d1, inner)
    if m_roi is not None:
        other = cv2.subtract(m_roi, blob)  # other blobs near this one
        ring = cv2.subtract(ring, other)
        band = cv2.subtract(band, other)
    return BlobMasks(blob, inner, band, ring)


def touches_border(bbox: tuple[int, int, int, int], size: tuple[int, int]) -> bool:
    """Whether the box (x, y, w, h) px touches the border of the (W, H) image ``size``."""
    W, H = size
    x, y, w, h = bbox
    return x == 0 or y == 0 or x + w == W or y + h == H


def solidity(cnt: np.ndarray, area_px: int) -> float:
    """Blob pixel count over its convex hull's, in pixel counts: a digitised convex shape
    covers about its hull polygon's area plus half its perimeter plus one pixel (the
    polygon runs through pixel centres)."""
    hull = cv2.convexHull(cnt)
    return area_px / (cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0)


def is_round(mo: dict, cnt: np.ndarray, area_px: int, min_solidity: float) -> bool:
    """Cheap pre-test: nearly round in pixels and solid -> certainly one sphere (the
    exact test in ray space is only needed for blobs that fail this). ``mo``: the blob
    mask's ``cv2.moments``."""
    a, b, c = mo["mu20"], mo["mu02"], mo["mu11"]
    d = math.sqrt(max((a - b) ** 2 + 4 * c * c, 0.0))
    if a + b - d <= 0 or (a + b + d) / (a + b - d) > 1.08**2:
        return False
    hull = cv2.convexHull(cnt)
    hull_px = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
    return area_px / hull_px >= max(min_solidity, 0.93)


def ray_radial_px(
    rays: np.ndarray, xs: np.ndarray, ys: np.ndarray, c_hat: np.ndarray, fpx: float
) -> np.ndarray:
    """Radial coordinate (px) of image pixels (xs, ys) (N,) about the unit direction c_hat
    (3,) F_C: the angle between their rays (``rays`` (H, W, 3)) and c_hat times ``fpx`` (px
    per rad). A sphere's outline is a circle in it whatever its off-axis angle."""
    cosang = rays[np.asarray(ys).astype(np.intp), np.asarray(xs).astype(np.intp)] @ c_hat
    return fpx * np.arccos(np.clip(cosang, -1.0, 1.0))


def outline_spread_px(
    cnt: np.ndarray, c_hat: np.ndarray | None, rays: np.ndarray | None, fpx: float
) -> float:
    """How far (px) the blob's outer contour strays from a circle about its centre: the
    largest |ρ - median ρ| of its points' radial coordinate ρ. With a camera (``rays``
    (H, W, 3) unit rays, ``c_hat`` (3,) the centre direction, F_C, ``fpx`` px per rad) ρ is
    the angle from c_hat times fpx, where a sphere's outline is a circle whatever its
    off-axis angle; without one, the pixel distance from the contour's mean."""
    pts = cnt.reshape(-1, 2)
    if c_hat is not None and rays is not None:
        rho = ray_radial_px(rays, pts[:, 0], pts[:, 1], np.asarray(c_hat, dtype=float), fpx)
    else:
        q = pts.astype(float)
        rho = np.hypot(*(q - q.mean(axis=0)).T)
    return float(np.abs(rho - np.median(rho)).max())


def elongation_solidity(
    cnt: np.ndarray, c_hat: np.ndarray | None, area_px: int, rays: np.ndarray | None
) -> tuple[float, float]:
    """(elongation, solidity) of a blob from its outer contour. With a camera (``rays``
    (H, W, 3) unit rays, ``c_hat`` (3,) the centre direction, F_C) the contour is mapped to
    rays and measured in the tangent plane at the centre direction, where a sphere's outline
    is a circle whatever its off-axis angle; without one, in pixels."""
    pts = cnt.reshape(-1, 2)
    if c_hat is not None:
        r = rays[pts[:, 1], pts[:, 0]]  # type: ignore[index]
        cx_, cy_, cz_ = (float(v) for v in c_hat)
        n = math.hypot(cx_, cy_)  # c_hat is near the optical axis (x), so n > 0
        a = np.array([-cy_ / n, cx_ / n, 0.0])  # horizontal, perpendicular to c_hat
        b = np.array([-cz_ * a[1], cz_ * a[0], cx_ * a[1] - cy_ * a[0]])  # c_hat x a
        q = r @ np.stack([a, b], axis=1)
    else:
        q = pts.astype(float)
    q = q - q.mean(axis=0)
    # eigenvalues of the 2x2 scatter matrix [[a, c], [c, b]] in closed form
    a_, b_, c_ = (float(v) for v in ((q[:, 0] @ q[:, 0]), (q[:, 1] @ q[:, 1]), (q[:, 0] @ q[:, 1])))
    d = math.sqrt(max((a_ - b_) ** 2 + 4.0 * c_ * c_, 0.0))
    n_q = len(q)
    ev0, ev1 = 0.5 * (a_ + b_ - d) / n_q, 0.5 * (a_ + b_ + d) / n_q
    elong = math.sqrt(ev1 / max(ev0, 1e-18))
    return elong, solidity(cnt, area_px)


def one_sphere_shape(
    mo: dict,
    cnt: np.ndarray,
    area_px: int,
    c_hat: np.ndarray | None,
    rays: np.ndarray | None,
    small: bool,
    cfg: DetectorConfig,
) -> bool:
    """Whether an unclipped blob is shaped like one sphere: the roundness pre-test, or
    elongation within the limit (ray space with a camera, pixels without; looser for
    small blobs) and, for blobs not small, solidity >= ``min_solidity``. ``mo``: the blob
    mask's ``cv2.moments``; ``c_hat`` (3,) F_C and ``rays`` (H, W, 3): see
    :func:`elongation_solidity`."""
    if is_round(mo, cnt, area_px, cfg.min_solidity):
        return True
    elong, solid = elongation_solidity(cnt, c_hat, area_px, rays)
    lim = cfg.max_elongation if c_hat is not None else cfg.max_elongation_pix
    if small:
        lim = max(lim, cfg.max_elongation_small)
    return not (elong > lim or (not small and solid < cfg.min_solidity))
