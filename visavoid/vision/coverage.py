"""Sub-pixel coverage of a blob's edge pixels, its weighted centroid, noise and mean ray.

Each pixel of the blob's edge band gets a coverage weight c in [0, 1] by unmixing its
colour p as ``p - B = a·S - c·B`` (B: background colour from the ring around the blob, in
the pixel's direction from the blob centre, 16 sectors, when the ring is not uniform;
S: sphere colour from its interior; a = c·shade): shading scales S but not its direction,
so anti-aliased edge pixels count by their true coverage even on the dark limb, and a
horizon behind the sphere is followed. Interior pixels count 1.

The noise of the centroid (1-sigma per axis, px) is the image noise (spread of each colour
channel in the ring, DN) propagated through the edge weights, plus a floor for
discretisation and shading. Colours are BGR float64 (3,); band pixel coordinates (bu, bv)
are (N,) intp in the blob's ROI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from visavoid.vision.components import BlobMasks
from visavoid.vision.detection import DetectorConfig

_C3 = np.arange(3)
_SECTOR_R = 160  # px: half-size of the precomputed sector-index tables


def sectors(du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Index 0..15 of the 22.5 deg sector of each offset (du, dv) px from a blob centre."""
    return (np.arctan2(dv, du) * (8 / math.pi) + 8.0).astype(np.intp) & 15


_SECTOR_TABLES: dict[tuple[int, int], np.ndarray] = {}


def sector_image(cu: float, cv: float, hh: int, ww: int) -> np.ndarray | None:
    """(hh, ww) uint8 view: :func:`sectors` of every ROI pixel about the centre (cu, cv),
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
        t = sectors((off - fu)[None, :], (off - fv)[:, None]).astype(np.uint8)
        t = _SECTOR_TABLES[key] = t
    return t[R - iv : R - iv + hh, R - iu : R - iu + ww]


def ring_colour(roi: np.ndarray, ring: np.ndarray, n_ring: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) BGR (3,) of the ring pixels of ``roi`` (hh, ww, 3); without a ring the
    ROI's mean colour and zero spread."""
    if n_ring:
        mean, std = cv2.meanStdDev(roi, mask=ring)
        return mean.ravel(), std.ravel()
    return np.asarray(cv2.mean(roi)[:3]), np.zeros(3)


def sphere_colour(roi: np.ndarray, masks: BlobMasks, n_inner: int) -> np.ndarray:
    """Sphere colour S, BGR (3,): the interior mean, or the reddest blob pixel for tiny
    blobs (fewer than 3 interior pixels)."""
    if n_inner >= 3:
        return np.asarray(cv2.mean(roi, masks.inner)[:3])
    pv, pu = np.nonzero(masks.blob)
    pts = roi[pv, pu].astype(float)
    return pts[int(np.argmax(pts[:, 2] - 0.5 * (pts[:, 0] + pts[:, 1])))]


def band_pixels(band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bu, bv): ROI column and row (N,) intp of the band's pixels."""
    nz = cv2.findNonZero(band)
    if nz is None:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    nz = nz.reshape(-1, 2).astype(np.intp)
    return nz[:, 0], nz[:, 1]


def sector_weights(
    roi: np.ndarray,
    ring: np.ndarray,
    bu: np.ndarray,
    bv: np.ndarray,
    p: np.ndarray,
    sc: np.ndarray,
    bg_all: np.ndarray,
    centre: tuple[float, float],
) -> np.ndarray:
    """Coverage (N,) of band pixels with colours ``p`` (N, 3) against a varied ring (say
    the horizon behind the sphere): local background as the mean ring colour in 16 angular
    sectors around the blob ``centre`` (u, v) ROI px (cost ~ perimeter)."""
    hh, ww = ring.shape
    rz = cv2.findNonZero(ring).reshape(-1, 2)
    ru, rv = rz[:, 0], rz[:, 1]
    rc = roi[rv, ru]  # (integer colours: the sector sums below are exact)
    cu0, cv0 = centre
    S = sector_image(cu0, cv0, hh, ww)
    if S is not None:  # uint8 sector indices
        sec_r, sec_b = S[rv, ru], S[bv, bu]
    else:
        sec_r, sec_b = sectors(ru - cu0, rv - cv0), sectors(bu - cu0, bv - cv0)
    sums = np.bincount((sec_r[:, None] * 4 + _C3).ravel(), rc.ravel(), 64).reshape(16, 4)
    cnt_s = np.bincount(sec_r, minlength=16)[:, None]
    sec_mean = np.where(cnt_s > 0, sums[:, :3] / np.maximum(cnt_s, 1), bg_all)
    # per sector k the unmixing is affine in p: c = p·V_k + g_k with
    # V_k = (sb·S - ss·B_k) / det_k, g_k = (ss·bb - sb²) / det_k (sb = B_k·S, bb = B_k·B_k)
    ss = float(sc @ sc)
    sb_k = sec_mean @ sc
    bb_k = (sec_mean * sec_mean).sum(axis=1)
    det_k = np.maximum(ss * bb_k - sb_k * sb_k, 1e-6)
    V = (sb_k[:, None] * sc - ss * sec_mean) / det_k[:, None]
    g_k = (ss * bb_k - sb_k * sb_k) / det_k
    return np.clip((p @ V.T)[np.arange(len(sec_b)), sec_b] + g_k[sec_b], 0.0, 1.0)


def uniform_weights(p: np.ndarray, sc: np.ndarray, bg_all: np.ndarray) -> np.ndarray:
    """Coverage (N,) of band pixels with colours ``p`` (N, 3) against one background colour
    ``bg_all`` (3,): the unmixing with scalars."""
    ss = float(sc @ sc)
    sb = float(bg_all @ sc)
    bb = float(bg_all @ bg_all)
    det = max(ss * bb - sb * sb, 1e-6)
    return np.clip((sb * (p @ sc - sb) - ss * (p @ bg_all - bb)) / det, 0.0, 1.0)


def weight_noise(sc: np.ndarray, bg_all: np.ndarray, sig_ch: np.ndarray) -> float:
    """1-sigma noise of a coverage weight from the ring's per-channel noise ``sig_ch`` (3,)
    DN: d c / d p = (sb·S - ss·B) / det at the ring-mean background."""
    # (three-vectors: plain floats are cheaper than numpy here)
    ss = float(sc @ sc)
    b0, b1, b2 = bg_all.tolist()
    s0, s1, s2 = sc.tolist()
    sbb = b0 * s0 + b1 * s1 + b2 * s2
    den = max(ss * (b0 * b0 + b1 * b1 + b2 * b2) - sbb * sbb, 1e-6)
    return math.sqrt(
        sum(
            ((sbb * si - ss * bi) / den * ni) ** 2
            for si, bi, ni in zip((s0, s1, s2), (b0, b1, b2), sig_ch.tolist(), strict=True)
        )
    )


@dataclass
class Coverage:
    """A blob's edge band: pixels (bu, bv) (N,) intp ROI px, their coverage ``wb`` (N,) in
    [0, 1], the 1-sigma noise ``sig_w`` of one weight, and the interior / ring pixel counts."""

    bu: np.ndarray
    bv: np.ndarray
    wb: np.ndarray
    sig_w: float
    n_inner: int
    n_ring: int


def blob_coverage(
    roi: np.ndarray, masks: BlobMasks, centre: tuple[float, float], cfg: DetectorConfig
) -> Coverage:
    """Coverage of the band pixels of a blob in ``roi`` (hh, ww, 3) uint8 BGR; ``centre``:
    the blob box centre (u, v), ROI px (for the background sectors)."""
    n_inner = cv2.countNonZero(masks.inner)
    n_ring = cv2.countNonZero(masks.ring)
    bg_all, sig_ch = ring_colour(roi, masks.ring, n_ring)
    sc = sphere_colour(roi, masks, n_inner)
    bu, bv = band_pixels(masks.band)
    p = roi[bv, bu].astype(np.float64)
    if n_ring and float(sig_ch.max()) > cfg.uniform_ring_std:
        wb = sector_weights(roi, masks.ring, bu, bv, p, sc, bg_all, centre)
    else:
        wb = uniform_weights(p, sc, bg_all)
    return Coverage(bu, bv, wb, weight_noise(sc, bg_all, sig_ch), n_inner, n_ring)


def interior_moments(
    masks: BlobMasks, cov: Coverage, from_blob: bool
) -> tuple[float, float, float, dict | None]:
    """(m00, m10, m01, blob moments): the interior's raw pixel moments (ROI px). With
    ``from_blob`` they follow from the blob's moments (returned too, for the roundness
    pre-test) minus its edge pixels (all in the band), exactly, in integers; otherwise from
    the interior mask (blob moments None)."""
    if from_blob:
        mo_b = cv2.moments(masks.blob, binaryImage=True)
        bu, bv = cov.bu, cov.bv
        e = masks.blob[bv, bu] > 0
        m00 = mo_b["m00"] - float(np.count_nonzero(e))
        m10 = mo_b["m10"] - float(bu[e].sum())
        m01 = mo_b["m01"] - float(bv[e].sum())
        return m00, m10, m01, mo_b
    mo = cv2.moments(masks.inner, binaryImage=True)
    return mo["m00"], mo["m10"], mo["m01"], None


@dataclass
class Centroid:
    """Coverage-weighted silhouette centroid (cu, cv) image px, weighted area ``wsum`` px²,
    equivalent diameter px and 1-sigma noise per axis px."""

    cu: float
    cv: float
    wsum: float
    diameter_px: float
    sigma_px: float


def weighted_centroid(
    moments: tuple[float, float, float],
    cov: Coverage,
    org: tuple[int, int],
    cfg: DetectorConfig,
) -> Centroid | None:
    """Centroid of interior (``moments`` m00, m10, m01) plus weighted band, in image px
    (``org``: the ROI's top-left (x0, y0)), with its noise; None if nothing is covered."""
    m00, m10, m01 = moments
    bu, bv, wb = cov.bu, cov.bv, cov.wb
    x0, y0 = org
    wsum = m00 + float(wb.sum())
    if wsum <= 0:
        return None
    cu = (m10 + float(wb @ bu)) / wsum + x0
    cv_ = (m01 + float(wb @ bv)) / wsum + y0
    du, dv = bu + x0 - cu, bv + y0 - cv_
    var_n = float(((du * du + dv * dv) * (wb > 0)).sum()) * 0.5 * cov.sig_w**2 / wsum**2
    diam = 2.0 * math.sqrt(wsum / math.pi)
    floor = cfg.sigma_floor_px + cfg.sigma_floor_frac * diam
    sigma = math.sqrt(var_n + floor**2)
    return Centroid(cu, cv_, wsum, diam, sigma)


def coverage_elongation(
    rays: np.ndarray,
    roi: tuple[int, int, int, int],
    masks: BlobMasks,
    cov: Coverage,
    c_hat: np.ndarray,
) -> float:
    """Elongation (sqrt of the eigenvalue ratio of the second moments, >= 1) of the blob's
    coverage: interior pixels weight 1, band pixels their coverage, each mapped to its
    unit ray (``rays`` (H, W, 3), F_C) and measured in the tangent plane at the centre
    direction ``c_hat`` (3,), where a sphere's outline is a circle at any off-axis angle.
    The sub-pixel weights keep it near 1 for spheres only a few pixels across, where the
    binary mask's outline is all steps. ``roi``: (x0, y0, x1, y1) px."""
    x0, y0 = roi[0], roi[1]
    iv, iu = np.nonzero(masks.inner)
    u = np.concatenate([iu, cov.bu]) + x0
    v = np.concatenate([iv, cov.bv]) + y0
    w = np.concatenate([np.ones(len(iu)), cov.wb])
    r = rays[v, u]
    cx, cy, cz = (float(t) for t in c_hat)
    n = math.hypot(cx, cy)  # c_hat is near the optical axis (x), so n > 0
    a = np.array([-cy / n, cx / n, 0.0])  # horizontal, perpendicular to c_hat
    b = np.array([-cz * a[1], cz * a[0], cx * a[1] - cy * a[0]])  # c_hat x a
    q = r @ np.stack([a, b], axis=1)
    ws = float(w.sum())
    q = q - (w @ q) / ws
    qw = q * w[:, None]
    sa, sb, sc = float(qw[:, 0] @ q[:, 0]), float(qw[:, 1] @ q[:, 1]), float(qw[:, 0] @ q[:, 1])
    d = math.sqrt(max((sa - sb) ** 2 + 4.0 * sc * sc, 0.0))
    return math.sqrt((sa + sb + d) / max(sa + sb - d, 1e-30))


def mean_ray(
    omray: np.ndarray, roi: tuple[int, int, int, int], masks: BlobMasks, cov: Coverage
) -> tuple[np.ndarray, float]:
    """(c_hat (3,) unit vector F_C, omega sr): the solid-angle- and coverage-weighted mean
    ray of the blob, which points at the sphere centre, and its total solid angle.
    ``omray``: (H, W, 4) float32 [Ω·ray, Ω] per pixel; ``roi``: (x0, y0, x1, y1) px."""
    x0, y0, x1, y1 = roi
    s4 = np.asarray(cv2.mean(omray[y0:y1, x0:x1], masks.inner)) * cov.n_inner
    s4 = s4 + cov.wb @ omray[cov.bv + y0, cov.bu + x0].astype(np.float64)
    c_hat = s4[:3] / math.sqrt(float(s4[:3] @ s4[:3]))
    return c_hat, float(s4[3])
