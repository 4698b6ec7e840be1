"""Outline fits: a sphere's centre from the free part of its boundary.

Used where the silhouette centroid would be wrong: spheres cut by the image border
(``edge_cut``) and the parts of a blob of touching spheres (``merged``). With a camera the
boundary pixels are mapped to unit rays and fitted with a cap (rays p with p·n = 1: a
circle on the unit sphere about n/|n|, ``"cap_fit"``); without one a Kasa circle fit in
pixels (``"circle_fit"``). A fit is reported only if it rests on at least
``min_fit_points`` points spanning ``min_arc_deg`` of the outline with sigma <=
``max_fit_sigma_px`` and rms residual <= ``max_fit_rms_px``. Degenerate boundaries (points
on one line, or rays in one plane through the camera centre) give no fit, never numpy's
``LinAlgError``. Pixels: (u, v) = (column, row), image px; org: a mask's top-left (x0, y0);
size: the image (W, H).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from visavoid.vision.components import K3, K3X, ray_radial_px
from visavoid.vision.detection import DetectorConfig, RayTables


class Fit(NamedTuple):
    """A fitted outline: centre (u, v) raw px, its 1-sigma per axis ``sigma_px``, the
    ``method`` ("cap_fit" or "circle_fit"), the boundary's rms residual px and the outline
    radius px."""

    u: float
    v: float
    sigma_px: float
    method: str
    rms_px: float
    radius_px: float


#: one part of a split blob: (u, v, sigma_fit_px, method, area_px, bbox (x, y, w, h),
#: diameter_px, centroid_u_px, centroid_v_px)
SplitPart = tuple[float, float, float, str, float, tuple[int, int, int, int], float, float, float]


def off_border(xs: np.ndarray, ys: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: whether each pixel (xs, ys) (N,) is off the border of a (W, H) image (a
    boundary pixel on the border is the image's edge, not the sphere's outline)."""
    W, H = size
    return (xs > 0) & (ys > 0) & (xs < W - 1) & (ys < H - 1)


def boundary_points(
    part: np.ndarray, exclude: np.ndarray | None, org: tuple[int, int], size: tuple[int, int]
) -> np.ndarray:
    """Pixel coords (N, 2) of part's boundary pixels that touch the background, not the
    image border and not ``exclude`` (another part of the same blob)."""
    x0, y0 = org
    padded = cv2.copyMakeBorder(part, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    er = cv2.erode(padded, K3X)[1:-1, 1:-1]
    bnd = (part > 0) & (er == 0)
    if exclude is not None:
        near = cv2.dilate(exclude.astype(np.uint8), K3, iterations=2) > 0
        bnd &= ~near
    ys, xs = np.nonzero(bnd)
    xs = xs + x0
    ys = ys + y0
    keep = off_border(xs, ys, size)
    return np.stack([xs[keep], ys[keep]], axis=1).astype(float)


def cap_fit(pts: np.ndarray, geo: RayTables) -> Fit | None:
    """Cap fit in ray space to boundary pixels ``pts`` (N, 2): least squares of P n = 1."""
    ip = pts.astype(np.intp)
    P = geo.rays[ip[:, 1], ip[:, 0]]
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
    fpx = geo.fpx
    tan_a = math.sqrt(nn * nn - 1.0)
    res = P @ n - 1.0
    dof = max(len(P) - 3, 1)
    s2 = max(float(res @ res) / dof, (tan_a * 0.3 / fpx) ** 2)
    cov = s2 * PtP_inv
    c_hat = n / nn
    # centre-direction covariance: components of cov perpendicular to c_hat / |n|
    # (trace of Pp·cov·Pp with Pp = I - c c^T, a projector: trace(cov) - c^T cov c)
    tr_perp = (float(np.trace(cov)) - float(c_hat @ cov @ c_hat)) / nn**2
    sig = fpx * math.sqrt(max(tr_perp / 2.0, 0.0))
    if c_hat[0] <= 1e-3:
        return None
    uv = geo.camera.project_point(*c_hat.tolist())
    rms_px = fpx * math.sqrt(float(res @ res) / len(P)) / tan_a
    r_px = fpx * math.atan(tan_a)
    return Fit(float(uv[0]), float(uv[1]), sig, "cap_fit", rms_px, r_px)


def circle_fit(pts: np.ndarray) -> Fit | None:
    """Kasa circle fit in pixels to boundary pixels ``pts`` (N, 2)."""
    # u^2 + v^2 + D u + E v + F = 0; a radial error dr of a point gives a residual of about
    # 2·r·dr.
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
    return Fit(float(uc), float(vc), sig, "circle_fit", rms_px, r)


def fit_points(pts: np.ndarray, cfg: DetectorConfig, geo: RayTables | None) -> Fit | None:
    """Cap fit (with a camera's ``geo``) or circle fit to boundary pixels ``pts`` (N, 2);
    None for too few points (``min_fit_points``), under 3 px of extent, or a degenerate fit."""
    if len(pts) < cfg.min_fit_points:
        return None
    if max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1]))) < 3:
        return None
    if geo is not None:
        return cap_fit(pts, geo)
    return circle_fit(pts)


def fit_boundary(pts: np.ndarray, cfg: DetectorConfig, geo: RayTables | None) -> Fit | None:
    """Fit the sphere's outline to the free boundary ``pts`` (N, 2) px, or None.

    None also when the free boundary spans less than ``min_arc_deg`` of the fitted
    outline as seen from its centre, when the fit's sigma exceeds ``max_fit_sigma_px`` or
    its rms residual ``max_fit_rms_px``: a short or ragged arc pins the centre down too
    poorly to be worth reporting."""
    fit = fit_points(pts, cfg, geo)
    if fit is None:
        return None
    if fit[2] > cfg.max_fit_sigma_px or fit[4] > cfg.max_fit_rms_px:
        return None
    ang = np.sort(np.arctan2(pts[:, 1] - fit[1], pts[:, 0] - fit[0]))
    gap = max(float(np.diff(ang).max()), float(ang[0]) + 2 * math.pi - float(ang[-1]))
    if math.degrees(2 * math.pi - gap) < cfg.min_arc_deg:
        return None
    return fit


def split_peaks(blob: np.ndarray) -> list[tuple[float, float, float]]:
    """Distance-transform peaks (u, v, radius) ROI px of ``blob`` (hh, ww) uint8, largest
    first, with peaks inside another's inscribed circle merged into it."""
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
    return kept


def _part(part: np.ndarray, fit: Fit, org: tuple[int, int]) -> SplitPart:
    """The SplitPart of a fitted part (hh, ww) 0/1 of a blob whose ROI starts at org."""
    x0, y0 = org
    py, px = np.nonzero(part)
    a = float(part.sum())
    bb = (int(px.min() + x0), int(py.min() + y0), int(np.ptp(px) + 1), int(np.ptp(py) + 1))
    cu, cv = float(px.mean() + x0), float(py.mean() + y0)
    return (fit.u, fit.v, fit.sigma_px, fit.method, a, bb, 2.0 * math.sqrt(a / math.pi), cu, cv)


#: a splitter's circle under BUMP_RADIUS_PX in radius beside one at least BUMP_RATIO times
#: its radius is a bump of that one's outline, not a sphere behind or beside it: a red
#: speck touching it (the distractors preset's boxes on the ground are drawn over the
#: spheres), round enough at that size to fit a circle (random layout 0297, distractors,
#: t = 2.0-2.2 s: a 3.4-4.7 px circle on a box fragment below two spheres 22-24 px in
#: radius, 26-28 px off the nearer centre, started a track 300 m off). The same size as
#: split_circles' smallest circle (SPLIT_MIN_RADIUS_PX). Larger specks' circles (5-7 px on
#: random pairs with specks 3-9 px across) still pass: a far sphere peeking out beside a
#: near one is that size too (8 px and 1/3 of the larger radius dropped 5 of 200 such far
#: spheres on random pairs without specks, for 5 fewer wrong detections on 400 with them).
BUMP_RADIUS_PX, BUMP_RATIO = 5.0, 2.0


def is_bump(r_px: float, r_max_px: float) -> bool:
    """Whether a fitted circle of radius r_px (px) beside one of r_max_px (the split's
    largest) is a bump of that one's outline (BUMP_RADIUS_PX, BUMP_RATIO), not a sphere.
    (Two small spheres touching, the same size, are not bumps.)"""
    return r_px < BUMP_RADIUS_PX and BUMP_RATIO * r_px <= r_max_px


def split_blob(
    blob: np.ndarray,
    org: tuple[int, int],
    size: tuple[int, int],
    cfg: DetectorConfig,
    geo: RayTables | None,
) -> list[SplitPart]:
    """Split a blob (hh, ww) uint8 0/1 of touching spheres at its distance-transform peaks;
    fit each part to its own free boundary. Returns a list of per-part tuples, or [] if
    not splittable (fewer than two peaks, or any part not explained as one sphere: its fit
    fails, or it is a bump of a larger part's outline, :func:`is_bump`)."""
    kept = split_peaks(blob)
    if len(kept) < 2:
        return []
    ys, xs = np.nonzero(blob)
    score = np.stack([np.hypot(xs - p[0], ys - p[1]) - p[2] for p in kept], axis=1)
    owner = np.argmin(score, axis=1)
    out: list[SplitPart] = []
    radii: list[float] = []  # each part's fitted outline radius, px
    x0, y0 = org
    for i in range(len(kept)):
        part = np.zeros_like(blob)
        part[ys[owner == i], xs[owner == i]] = 1
        rest = (blob > 0) & (part == 0)
        d = fit_boundary(boundary_points(part, rest, org, size), cfg, geo)
        if d is None:  # a part we cannot explain as a sphere: drop the whole blob
            return []
        py, px = np.nonzero(part)
        # accept a part only if it looks like (part of) one disk: boundary on the fitted
        # outline, and the part inside it (an ellipse or a bar cut in pieces fails this)
        u, v, _, _, rms_px, r_px = d
        inside = np.hypot(px + x0 - u, py + y0 - v) <= 1.15 * r_px + 1.5
        if rms_px > cfg.max_fit_rms_px or inside.mean() < 0.97:
            return []
        out.append(_part(part, d, org))
        radii.append(r_px)
    if any(is_bump(r, max(radii)) for r in radii):
        return []  # a speck on a sphere's outline took a peak: not touching spheres alone
    return out


#: split_occluded: a boundary pixel lies on the front sphere's outline within this many px
#: or this fraction of its radius, if more: first of the inscribed circle's, then of the fit's
OCCLUDED_BAND_PX, OCCLUDED_BAND_FRAC = 1.5, (0.05, 0.02)
#: the front sphere's visible outline is one arc of at least this many degrees, its other
#: gaps (pixel steps) at most OCCLUDED_STEP_DEG
OCCLUDED_ARC_DEG, OCCLUDED_STEP_DEG = 180.0, 25.0
#: the front sphere is at least this big (px radius): below it the pixel steps of a box's
#: short end read as one arc
OCCLUDED_MIN_RADIUS_PX = 10.0


def _arc_gaps_deg(pts: np.ndarray, u: float, v: float) -> tuple[float, float]:
    """The largest and second-largest angular gaps (deg) between the points (N, 2) px seen
    from (u, v), around the full circle."""
    ang = np.sort(np.arctan2(pts[:, 1] - v, pts[:, 0] - u))
    gaps = np.sort(np.r_[np.diff(ang), ang[0] + 2.0 * math.pi - ang[-1]])
    return math.degrees(float(gaps[-1])), math.degrees(float(gaps[-2])) if len(gaps) > 1 else 0.0


def _radial_px(xs: np.ndarray, ys: np.ndarray, u: float, v: float, geo: RayTables | None):
    """Radial coordinate (px) of image pixels (xs, ys) (N,) about a centre (u, v): with a
    camera the angle between their rays and the centre's ray times ``fpx`` (an off-axis
    sphere's outline is a circle of rays, not of pixels), else the pixel distance."""
    if geo is None:
        return np.hypot(xs - u, ys - v)
    xy = geo.camera.undistort(np.array([[u, v]], dtype=float))[0]
    c = np.array([1.0, float(xy[0]), float(xy[1])])
    return ray_radial_px(geo.rays, xs, ys, c / float(np.linalg.norm(c)), geo.fpx)


def split_occluded(
    blob: np.ndarray,
    org: tuple[int, int],
    size: tuple[int, int],
    cfg: DetectorConfig,
    geo: RayTables | None,
) -> list[SplitPart]:
    """A near sphere in front of farther ones, as one blob (hh, ww) uint8 0/1: the near
    one's disc is whole, the others show crescents beside it, and the far centres may lie
    inside the near disc, so :func:`split_blob`'s distance-transform peaks find one sphere.

    The front sphere: the blob's largest inscribed circle, refined by a fit to the
    boundary pixels on its outline (twice, the band narrowing, the second time in ray
    space). It is accepted if those pixels form one arc of at least OCCLUDED_ARC_DEG (its
    other gaps pixel steps; a box's inscribed circle touches its sides in several short
    arcs), the fit passes :func:`fit_boundary`, and its disc is all blob. Each remaining
    piece (the blob less the front disc) is a sphere behind it if its own free outline
    (away from the front disc) passes :func:`fit_boundary` and the piece lies inside that
    outline; other pieces (slivers, or the crescents of two spheres behind) are passed
    over, and so are pieces whose circle is a bump of the front one (:func:`is_bump`). The
    front sphere is at least OCCLUDED_MIN_RADIUS_PX: the pixel steps of a small
    box's short end, where its inscribed circle touches three sides, read as one arc.
    Returns the front part first, or [] if the blob is not explained so (pixels: module
    doc)."""
    x0, y0 = org
    dt = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
    r = float(dt.max())
    if r < OCCLUDED_MIN_RADIUS_PX:
        return []
    iy, ix = np.unravel_index(int(np.argmax(dt)), dt.shape)
    pts = boundary_points(blob, None, org, size)
    if len(pts) < cfg.min_fit_points:
        return []
    u, v = float(ix + x0), float(iy + y0)
    rho = np.hypot(pts[:, 0] - u, pts[:, 1] - v)  # the inscribed circle's, in pixels
    front = None
    band = 0.0
    for frac in OCCLUDED_BAND_FRAC:
        band = max(OCCLUDED_BAND_PX, frac * r)
        on = np.abs(rho - r) <= band
        if on.sum() < cfg.min_fit_points:
            return []
        front = fit_boundary(pts[on], cfg, geo)
        if front is None:
            return []
        u, v = front.u, front.v
        rho = _radial_px(pts[:, 0], pts[:, 1], u, v, geo)
        r = float(np.median(rho[on]))
    assert front is not None
    gap, step = _arc_gaps_deg(pts[on], u, v)
    if 360.0 - gap < OCCLUDED_ARC_DEG or step > OCCLUDED_STEP_DEG:
        return []
    ys, xs = np.indices(blob.shape).reshape(2, -1)
    dist = _radial_px(xs + x0, ys + y0, u, v, geo).reshape(blob.shape)
    disc_in = dist <= r - 1.0
    if not disc_in.any() or blob[disc_in].mean() < 0.97:
        return []  # the front disc is not whole: not a sphere in front
    front_part = (blob > 0) & (dist <= r + 0.5)
    out = [_part(front_part.astype(np.uint8), front, org)]
    rest = ((blob > 0) & (dist > r + band)).astype(np.uint8)
    n, lab = cv2.connectedComponents(rest, connectivity=8)
    for k in range(1, n):
        piece = (lab == k).astype(np.uint8)
        if piece.sum() < cfg.min_area_px:
            continue
        free = boundary_points(piece, front_part, org, size)
        d = fit_boundary(free, cfg, geo)
        if d is None:
            continue  # a sliver, or several spheres' crescents: no centre to report
        py, px = np.nonzero(piece)
        r_d = float(np.median(_radial_px(free[:, 0], free[:, 1], d.u, d.v, geo)))
        if is_bump(r_d, r):
            continue  # a speck on the front sphere's outline, not a sphere behind it
        inside = _radial_px(px + x0, py + y0, d.u, d.v, geo) <= 1.15 * r_d + 1.5
        if inside.mean() >= 0.97:
            out.append(_part(piece, d, org))
    return out


#: split_circles: a hypothesis is the circle through three outline points this fraction of
#: the outline apart in turn (about 15 deg of a lone circle), one from every
#: 1/SPLIT_HYPOTHESES of it; an outline point supports a circle within SPLIT_BAND_PX px or
#: SPLIT_BAND_FRAC of its radius, if more (tight: two spheres 4 px apart, 16 px in radius,
#: have a blend circle within 1 px of most of both outlines); at most SPLIT_MAX_CIRCLES
#: circles a blob
SPLIT_STEP_FRAC, SPLIT_HYPOTHESES = 1.0 / 24.0, 120
SPLIT_BAND_PX, SPLIT_BAND_FRAC = 0.7, 0.02
SPLIT_MAX_CIRCLES = 6
#: the smallest circle (px radius) split_circles takes, as a hypothesis and refitted: a
#: smaller one fits a bump of a lone sphere's outline (the paper camera's MJPG frame 12 of
#: tests/flights/test_camera_file.py: a 3.7 px circle beside an 11 px sphere, its detection
#: then 2 px off), or a red speck touching it (:data:`BUMP_RADIUS_PX`); a refit shrunk
#: under it is not taken either
SPLIT_MIN_RADIUS_PX = BUMP_RADIUS_PX
#: at most this many hypotheses are tried a blob; one tried takes with it those whose
#: unexplained support is more than SPLIT_SAME_FRAC its own points
SPLIT_MAX_TRIES, SPLIT_SAME_FRAC = 24, 0.85
#: a hypothesis's disc is tested shrunk by this fraction of its radius (SPLIT_DISC_SHRINK)
SPLIT_DISC_SHRINK = 0.05
#: the found discs cover at least this fraction of the blob, or it is not explained
SPLIT_COVER = 0.9


def _circumcircles(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (M, 2) and radii (M,) px of the circles through point triples a, b, c (M, 2)
    px; nan for (nearly) collinear triples."""
    ax, ay, bx, by, cx, cy = a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    d = np.where(np.abs(d) < 1e-6, np.nan, d)
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    return np.stack([ux, uy], axis=1), np.hypot(ax - ux, ay - uy)


def _arc_cover_deg(pts: np.ndarray, u: float, v: float, r_px: float) -> float:
    """How much of a circle (centre (u, v), radius r_px) the points (N, 2) px cover, deg:
    the occupied angular bins (about 2 px of outline each, at least 6 deg) times their
    width. Unlike the span less the largest gap, scattered points cover little."""
    width = max(6.0, math.degrees(2.0 / max(r_px, 1e-6)))
    ang = np.degrees(np.arctan2(pts[:, 1] - v, pts[:, 0] - u)) % 360.0
    n_bins = max(1, int(360.0 // width))
    return float(len(np.unique((ang * n_bins / 360.0).astype(int)))) * 360.0 / n_bins


def _split_band(r_px):
    """The support band (px) of a circle of radius r_px (a float or an array of them):
    SPLIT_BAND_PX, or SPLIT_BAND_FRAC of the radius if more."""
    return np.maximum(SPLIT_BAND_PX, SPLIT_BAND_FRAC * np.asarray(r_px, dtype=float))


def _refit_circle(
    cnt: np.ndarray,
    on: np.ndarray,
    explained: np.ndarray,
    cfg: DetectorConfig,
    geo: RayTables | None,
) -> tuple[Fit, np.ndarray, float, np.ndarray] | None:
    """split_circles: a circle fitted (:func:`fit_boundary`) to the outline points ``on``
    (N,) bool of ``cnt`` (N, 2) px, then again to the points within its band that no kept
    circle explains -> (fit, radial coordinate of every outline point px, radius px, the
    points used), or None if either fit fails."""

    def fitted(use: np.ndarray) -> tuple[Fit, np.ndarray, float] | None:
        fit = fit_boundary(cnt[use], cfg, geo)
        if fit is None:
            return None
        rho = _radial_px(cnt[:, 0], cnt[:, 1], fit.u, fit.v, geo)
        return fit, rho, float(np.median(rho[use]))

    first = fitted(on)
    if first is None:
        return None
    _, rho, r = first
    on = (np.abs(rho - r) <= _split_band(r)) & ~explained
    second = fitted(on)
    return None if second is None else (*second, on)


class _Circle(NamedTuple):
    """split_circles: a kept circle: its fit, radius px, the radial coordinate (px) about
    its centre of every blob pixel, its supporting outline points (N,) bool, and the
    outline points it explains (N,) bool: those within its band doubled."""

    fit: Fit
    r: float
    d_pix: np.ndarray
    on: np.ndarray
    band: np.ndarray


def _own_arcs(cnt: np.ndarray, found: list[_Circle], cfg: DetectorConfig) -> list[_Circle]:
    """split_circles: the kept circles less those that do not rest on ``min_arc_deg`` of
    outline of their own, off every other kept circle's ``band`` (what it adds to
    ``explained`` in split_circles; the circle with the smallest such arc first, then the
    rest again).
    Each circle was kept with that much support not yet explained, but an earlier
    circle's support may have been another circle's outline, found later: a circle fitted
    to part of a sphere's outline, or to a blend of it and a crescent's or a cap's, lies
    more than its band off the rest of that outline, which is left unexplained and fitted
    again. Both were reported, 1.7-3 px apart at the one sphere's centre, the second
    detection given to the track of the sphere behind or in front (random layouts 221,
    537, 189)."""
    found = list(found)
    while len(found) > 1:
        own = []
        for k, c in enumerate(found):
            on = c.on.copy()
            for j, o in enumerate(found):
                if j != k:
                    on &= ~o.band
            own.append(_arc_cover_deg(cnt[on], c.fit.u, c.fit.v, c.r))
        k = int(np.argmin(own))
        if own[k] >= cfg.min_arc_deg:
            break
        del found[k]
    return found


def split_circles(
    blob: np.ndarray,
    org: tuple[int, int],
    size: tuple[int, int],
    cfg: DetectorConfig,
    geo: RayTables | None,
) -> list[SplitPart]:
    """Spheres overlapping in any arrangement, as one blob (hh, ww) uint8 0/1: its outer
    outline is made of arcs of their outlines, whichever is in front (all are the same
    red). Circles are taken one at a time, the one most of the still unexplained outline
    points lie on first: hypotheses are circles through three outline points a little
    apart along the outline (deterministic, no random sampling); the best is refined by
    :func:`fit_boundary` on its supporting points and kept if they cover ``min_arc_deg``
    of it (in one piece or several, :func:`_arc_cover_deg`) and its disc is all blob. Two
    or more circles whose discs cover SPLIT_COVER of the blob are the answer, each
    sphere's part the blob pixels nearest its outline; otherwise [] (a lone sphere, a box,
    a sliver). A circle whose support is left under ``min_arc_deg`` of outline once the
    others' bands are taken out is dropped (:func:`_own_arcs`). For the blobs
    the other splitters miss: a near sphere with crescents on two sides (its outline in
    two arcs), two spheres nearly concentric (pixels: module doc)."""
    x0, y0 = org
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        return []
    cnt = max(cnts, key=cv2.contourArea).reshape(-1, 2).astype(float) + np.array([x0, y0])
    n = len(cnt)
    if n < 3 * cfg.min_fit_points:
        return []
    free = off_border(cnt[:, 0], cnt[:, 1], size)
    s = max(2, round(n * SPLIT_STEP_FRAC))
    i0 = np.arange(0, n, max(1, n // SPLIT_HYPOTHESES))
    i1, i2 = (i0 + s) % n, (i0 + 2 * s) % n
    keep = free[i0] & free[i1] & free[i2]
    centres, radii = _circumcircles(cnt[i0[keep]], cnt[i1[keep]], cnt[i2[keep]])
    good = np.isfinite(radii) & (radii >= SPLIT_MIN_RADIUS_PX) & (radii <= max(blob.shape))
    centres, radii = centres[good], radii[good]
    if not len(radii):
        return []
    dist = np.hypot(cnt[None, :, 0] - centres[:, 0:1], cnt[None, :, 1] - centres[:, 1:2])
    support = (np.abs(dist - radii[:, None]) <= _split_band(radii)[:, None]) & free[None, :]
    ys, xs = np.indices(blob.shape).reshape(2, -1)
    inside_blob = blob.reshape(-1) > 0
    # the disc test of a hypothesis on every other pixel each way, in pixels (a quarter of
    # the work, and no ray lookups: the disc is shrunk by SPLIT_DISC_SHRINK for the
    # off-axis difference between a circle of rays and one of pixels)
    grid = (ys % 2 == 0) & (xs % 2 == 0)
    gx, gy, g_in = xs[grid] + x0, ys[grid] + y0, inside_blob[grid]
    explained = ~free
    dead = np.zeros(len(radii), bool)
    found: list[_Circle] = []
    n_support = (support & ~explained[None, :]).sum(axis=1)  # changes when a circle is kept
    for _ in range(SPLIT_MAX_TRIES):
        if len(found) >= SPLIT_MAX_CIRCLES:
            break
        counts = np.where(dead, -1, n_support)
        k = int(np.argmax(counts))
        if counts[k] < cfg.min_fit_points:
            break
        on = support[k] & ~explained
        # a failure takes with it the hypotheses resting mostly on the same outline points
        # (a box's side or a crescent offers many alike)
        dead |= (support & on[None, :]).sum(axis=1) > SPLIT_SAME_FRAC * n_support
        # a raw hypothesis (three points' circle) misses part of its arc in the tight
        # band: half of min_arc_deg there is enough to be worth a fit
        if _arc_cover_deg(cnt[on], *centres[k], radii[k]) < 0.5 * cfg.min_arc_deg:
            continue
        refined = _refit_circle(cnt, on, explained, cfg, geo)
        if refined is None:
            continue
        fit, rho, r, on = refined
        if r < SPLIT_MIN_RADIUS_PX:
            continue  # the refit shrank it to a bump's size (a speck's outline)
        if _arc_cover_deg(cnt[on], fit.u, fit.v, r) < cfg.min_arc_deg:
            continue  # support in scraps (of other outlines), not one sphere's arc
        disc = np.hypot(gx - fit.u, gy - fit.v) <= (1.0 - SPLIT_DISC_SHRINK) * r - 1.0
        if not disc.any() or g_in[disc].mean() < 0.97:
            continue  # its disc is not all blob: not a sphere's outline
        band = np.abs(rho - r) <= 2.0 * _split_band(r)
        found.append(_Circle(fit, r, _radial_px(xs + x0, ys + y0, fit.u, fit.v, geo), on, band))
        explained |= band
        n_support = (support & ~explained[None, :]).sum(axis=1)
    found = _own_arcs(cnt, found, cfg)
    if len(found) < 2:
        return []
    score = np.stack([c.d_pix - c.r for c in found], axis=1)  # < 0 inside a disc
    covered = (score.min(axis=1) <= 1.5) & inside_blob
    if covered.sum() < SPLIT_COVER * inside_blob.sum():
        return []
    # each blob pixel to the disc it is deepest inside (relative to the radius)
    owner = np.argmin(score / np.array([c.r for c in found]), axis=1)
    out = []
    for k, c in enumerate(found):
        part = ((owner == k) & inside_blob).reshape(blob.shape).astype(np.uint8)
        if part.any():
            out.append(_part(part, c.fit, org))
    return out
