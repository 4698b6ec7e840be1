"""Sphere renderer: a pinhole camera with OpenCV-model distortion, implemented here on its own.

The simulator does not share optics code with ``visavoid``: it reads the same OpenCV
FileStorage calibration file and follows the same camera-frame convention (DESIGN.md), so a
convention error on either side shows as a failing test instead of cancelling out.

Camera frame F_C (the paper's): x along the optical axis, y right, z down. The OpenCV frame
(z forward) appears only in :func:`distort` / :func:`undistort_pixels`, as
``x_cv = y_c / x_c``, ``y_cv = z_c / x_c``. Pixel coordinates follow OpenCV: the centre of
pixel (row i, column j) is (u, v) = (j, i).

How a frame is made (all per-pixel work is on precomputed rays):

* once per calibration: the unit ray of every pixel centre (inverse distortion by fixed-point
  iteration, checked by re-distorting), the local pixels-per-radian scale, and a coarse ray
  grid (every 8 px) used to find each sphere's bounding box;
* sky/ground: a pixel is ground when its ray points below the horizontal plane of F_L
  (horizon at infinity, flat earth): one 3-term dot product per pixel;
* each sphere: pixels whose ray lies within the sphere's angular radius of its centre
  direction, which is its exact perspective silhouette (an ellipse off axis, bent by
  distortion), anti-aliased over one pixel, Lambert-shaded, painted far to near; only the
  pixels in the sphere's bounding box are touched. A camera inside a sphere sees only it;
* optional Gaussian blur (sigma ``blur_px``) and additive Gaussian sensor noise
  (``noise_px``: standard deviation in 8-bit grey levels per channel), drawn from the seeded
  Generator as a small bank of noise fields at construction and picked/shifted per frame
  (shifted in whole 16-px steps, so that plain background bands repeat exactly and the
  camera's JPEG encoder can reuse their encoding: :mod:`sim.camera.jpeg_bands`).
  Without blur the noise is folded into the background (sky and ground are read ready-noised
  from the bank, and only the sphere boxes are noised after drawing): the same pixels as
  noising the whole frame, one pass over the frame instead of three.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Container, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mavlink_bridge.jpeg_layout import BAND_PX

SKY_BGR = (228, 190, 150)
GROUND_BGR = (70, 110, 100)
#: Direction of the light in F_L (NED): from above, a little from the south-west.
LIGHT_DIR_NED = np.array([-0.3, -0.2, -0.93])
AMBIENT = 0.6
COARSE_STEP_PX = 8
NOISE_BANK = 4
NOISE_MARGIN_PX = 64
#: a frame's noise window starts on this grid (the stream's JPEG band), so that background
#: bands repeat exactly and their encoding can be reused
NOISE_ALIGN_PX = BAND_PX
#: row codes of Renderer.background(row_sources=...): not plain background, plain sky, plain ground
ROW_MIXED, ROW_SKY, ROW_GROUND = 0, 1, 2
_LIGHT_UNIT_NED = LIGHT_DIR_NED / np.linalg.norm(LIGHT_DIR_NED)
_RENDERER_IDS = itertools.count()


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Calibration:
    """Intrinsics from an OpenCV calibration file.

    camera_matrix: (3, 3) K; dist: (8,) OpenCV (k1, k2, p1, p2, k3, k4, k5, k6), zeros where
    the file gives fewer; thin-prism (s1..s4) terms are supported, tilt (tau) is not.
    """

    width_px: int
    height_px: int
    camera_matrix: np.ndarray
    dist: np.ndarray
    source: Path | None = None

    @staticmethod
    def from_file(path: str | Path) -> Calibration:
        """Read ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``
        from an OpenCV FileStorage YAML/JSON file."""
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"calibration file not found: {path}")
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise CalibrationError(f"{path}: not an OpenCV FileStorage file")
        try:

            def num(key: str) -> int:
                n = fs.getNode(key)
                if n.empty() or not (n.isReal() or n.isInt()):
                    raise CalibrationError(f"{path}: '{key}' missing or not a number")
                return int(n.real())

            w, h = num("image_width"), num("image_height")
            K = fs.getNode("camera_matrix").mat()
            d = fs.getNode("distortion_coefficients").mat()
        finally:
            fs.release()
        if K is None or K.shape != (3, 3):
            raise CalibrationError(f"{path}: 'camera_matrix' must be a 3x3 matrix")
        if d is None or d.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(
                f"{path}: 'distortion_coefficients' must have 4, 5, 8, 12 or 14 entries"
            )
        d = d.reshape(-1).astype(float)
        if d.size == 14 and np.any(d[12:] != 0):
            raise CalibrationError(f"{path}: tilted-sensor (tau) distortion is not supported")
        dist = np.zeros(12)
        dist[: min(d.size, 12)] = d[:12]
        K = K.astype(float)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and w > 0 and h > 0):
            raise CalibrationError(f"{path}: focal lengths and image size must be positive")
        if K[0, 1] != 0.0:
            # the companion's OpenCV projection ignores K[0][1]: render nothing it cannot see
            raise CalibrationError(
                f"{path}: 'camera_matrix' skew K[0][1] = {K[0, 1]:g} is not supported "
                "(OpenCV's projectPoints ignores it)"
            )
        return Calibration(w, h, K, dist, path)


def distort(xn: np.ndarray, yn: np.ndarray, K: np.ndarray, dist: np.ndarray):
    """OpenCV's distortion model, forward: undistorted normalised (x_cv, y_cv) -> pixels (u, v).

    xn = y_c / x_c, yn = z_c / x_c (any equal shapes); dist: (12,) k1 k2 p1 p2 k3 k4 k5 k6
    s1 s2 s3 s4. Returns (u, v) arrays of the same shape, px.
    """
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist
    r2 = xn * xn + yn * yn
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn) + s1 * r2 + s2 * r4
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn + s3 * r2 + s4 * r4
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return u, v


def undistort_pixels(u: np.ndarray, v: np.ndarray, K: np.ndarray, dist: np.ndarray, iters=40):
    """Inverse of :func:`distort` by fixed-point iteration -> (xn, yn, residual_px).

    residual_px is how far ``distort(xn, yn)`` lands from (u, v); large values mark pixels
    where the model cannot be inverted (outside its valid region).
    """
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        icdist = (1 + k4 * r2 + k5 * r4 + k6 * r6) / (1 + k1 * r2 + k2 * r4 + k3 * r6)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        x_new = (xd - dx) * icdist
        y_new = (yd - dy) * icdist
        step = max(
            float(np.max(np.abs(x_new - x), initial=0.0)),
            float(np.max(np.abs(y_new - y), initial=0.0)),
        )
        x, y = x_new, y_new
        if step < 1e-13:
            break
    uu, vv = distort(x, y, K, dist)
    return x, y, np.hypot(uu - u, vv - v)


def project_camera_points(p_C: np.ndarray, cal: Calibration) -> np.ndarray:
    """Project points in F_C (N, 3) (x forward, y right, z down) -> pixels (N, 2), distorted.

    Points with x_c <= 0 (at or behind the camera) give NaN.
    """
    p = np.atleast_2d(np.asarray(p_C, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        front = p[:, 0] > 0
        xn = np.where(front, p[:, 1] / p[:, 0], np.nan)
        yn = np.where(front, p[:, 2] / p[:, 0], np.nan)
    u, v = distort(xn, yn, cal.camera_matrix, cal.dist)
    return np.stack([u, v], axis=1)


@dataclass(frozen=True)
class SphereTruth:
    """What the renderer knows about one sphere in one frame.

    u_px, v_px: the distorted pixel projection of the sphere centre (NaN if x_c <= 0).
    p_C_m: (3,) centre in F_C, m. range_m: distance camera -> centre. angular_radius_rad:
    asin(radius / range) (pi/2 when the camera is inside). in_front: x_c > 0. centre_in_image:
    the centre projection lies inside the image. drawn: some pixel shows it (before occlusion).
    edge_cut: its silhouette reaches the image border. occluded: a nearer sphere overlaps it
    in angle. camera_inside: the camera is inside it. coverage_px: summed pixel coverage
    drawn (before occlusion by nearer spheres). bbox: (x0, y0, x1, y1) pixel box touched, or
    None. kind: "obstacle" or "distractor".
    """

    name: str
    kind: str
    u_px: float
    v_px: float
    p_C_m: np.ndarray
    range_m: float
    angular_radius_rad: float
    in_front: bool
    centre_in_image: bool
    drawn: bool
    edge_cut: bool
    occluded: bool
    camera_inside: bool
    coverage_px: float
    bbox: tuple[int, int, int, int] | None


@dataclass(frozen=True)
class Sphere:
    """A sphere to draw: centre in F_L (NED) m, radius m, colour BGR 0..255, kind label.
    velocity_ned_m_s: (3,) constant velocity in F_L, m/s, with position_ned_m the centre at
    t = 0 of the vehicle clock (None: static); :meth:`at` places it at a capture time. The
    renderer itself draws ``position_ned_m`` as given."""

    name: str
    position_ned_m: np.ndarray
    radius_m: float
    color_bgr: tuple[int, int, int]
    kind: str = "obstacle"
    velocity_ned_m_s: np.ndarray | None = None

    @property
    def moving(self) -> bool:
        """True if it has a non-zero velocity."""
        v = self.velocity_ned_m_s
        return v is not None and bool(np.any(np.asarray(v) != 0.0))

    def at(self, t_s: float) -> Sphere:
        """This sphere at vehicle-clock time t_s (s): itself if static, else a copy whose
        centre is position_ned_m + t_s * velocity_ned_m_s (NED, m)."""
        if not self.moving:
            return self
        p = np.asarray(self.position_ned_m, float) + float(t_s) * np.asarray(
            self.velocity_ned_m_s, float
        )
        return dataclasses.replace(self, position_ned_m=p)


def _disjoint_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1) -> disjoint boxes covering them: overlapping ones merged into
    their bounding box until none overlap (so each input box lies inside exactly one)."""
    out = [list(b) for b in boxes]
    merged = True
    while merged:
        merged = False
        for i, j in itertools.combinations(range(len(out)), 2):
            a, b = out[i], out[j]
            if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                out[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                del out[j]
                merged = True
                break
    return [(a, b, c, d) for a, b, c, d in out]


def _band_runs(skip: list[bool], band_px: int) -> list[tuple[int, int]]:
    """Row runs [a, b) of the bands not skipped (bands of band_px rows, top to bottom)."""
    runs, i, n = [], 0, len(skip)
    while i < n:
        if skip[i]:
            i += 1
            continue
        j = i + 1
        while j < n and not skip[j]:
            j += 1
        runs.append((i * band_px, j * band_px))
        i = j
    return runs


class Renderer:
    """Renders spheres over a sky/ground background for one calibration.

    ``noise_px``: sensor noise std in grey levels; ``blur_px``: Gaussian blur sigma in px;
    ``rng``: the seeded Generator for the noise (required if noise_px > 0).
    """

    def __init__(
        self,
        cal: Calibration,
        noise_px: float = 0.0,
        blur_px: float = 0.0,
        rng: np.random.Generator | None = None,
        sky_bgr: tuple[int, int, int] = SKY_BGR,
        ground_bgr: tuple[int, int, int] = GROUND_BGR,
    ) -> None:
        if noise_px < 0 or blur_px < 0:
            raise ValueError("noise_px and blur_px must be >= 0")
        if noise_px > 0 and rng is None:
            raise ValueError("noise_px > 0 needs a seeded numpy Generator (rng)")
        self.cal = cal
        self.noise_px = float(noise_px)
        self.blur_px = float(blur_px)
        self.rng = rng
        W, H = cal.width_px, cal.height_px
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        xn, yn, res = undistort_pixels(uu, vv, cal.camera_matrix, cal.dist)
        #: pixels where the distortion model could not be inverted are drawn black.
        self.valid = res < 1e-3
        xn = np.where(self.valid, xn, 0.0)
        yn = np.where(self.valid, yn, 0.0)
        rays = np.stack([np.ones_like(xn), xn, yn], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        self.rays = rays.astype(np.float32)  # (H, W, 3) unit rays in F_C
        self._planes = tuple(np.ascontiguousarray(self.rays[..., i]) for i in range(3))
        # local scale in px per rad: sqrt of the pixel area over the ray's solid angle
        dxu = np.gradient(rays, axis=1)
        dyv = np.gradient(rays, axis=0)
        sa = np.linalg.norm(np.cross(dxu, dyv), axis=-1)
        self.px_per_rad = (1.0 / np.sqrt(np.maximum(sa, 1e-12))).astype(np.float32)
        self._k_min = float(self.px_per_rad.min())
        self._all_valid = bool(self.valid.all())
        self._valid_f = self.valid.astype(np.float32)
        self._luts: dict[tuple[int, int, int], np.ndarray] = {}
        # coarse grid for bounding boxes (includes the last row/column)
        gu = np.unique(np.r_[np.arange(0, W, COARSE_STEP_PX), W - 1])
        gv = np.unique(np.r_[np.arange(0, H, COARSE_STEP_PX), H - 1])
        self._gu, self._gv = gu, gv
        g = self.rays[np.ix_(gv, gu)]  # (nv, nu, 3)
        self._grid = g.reshape(-1, 3).astype(float)
        self._grid_img = np.ascontiguousarray(g, dtype=np.float32)  # (nv, nu, 3)
        # largest angle from any pixel to its nearest coarse-grid corner, bounded by the cell
        # diagonal angle (plus one pixel for the anti-aliasing ramp)
        diag = np.arccos(np.clip(np.sum(g[1:, 1:] * g[:-1, :-1], axis=-1), -1, 1)).max()
        diag2 = np.arccos(np.clip(np.sum(g[1:, :-1] * g[:-1, 1:], axis=-1), -1, 1)).max()
        self._grid_margin = float(max(diag, diag2)) + 2.0 / float(self.px_per_rad.min())
        # the widest angle of any pixel ray from the optical axis (F_C x): a cone farther
        # off axis than this plus its half-angle (and the grid margin) cannot reach a pixel
        self._max_off_axis = float(np.arccos(np.clip(self.rays[..., 0].min(), -1.0, 1.0)))
        # vertical strips of the image for the horizon fill: (col0, col1, grid j0, grid j1)
        nstrip = 4  # measured: fewer, taller strips cost less per frame than 8 or more
        edges = np.linspace(0, len(gu) - 1, nstrip + 1).round().astype(int)
        self._strips = [
            (int(gu[j0]) if k else 0, int(gu[j1]) if k < nstrip - 1 else W, int(j0), int(j1) + 1)
            for k, (j0, j1) in enumerate(itertools.pairwise(edges))
        ]
        self._sky = np.empty((H, W, 3), np.uint8)
        self._sky[:] = np.array(sky_bgr, np.uint8)
        self._ground = np.empty((H, W, 3), np.uint8)
        self._ground[:] = np.array(ground_bgr, np.uint8)
        self._noise: list[tuple[np.ndarray, np.ndarray]] = []
        # the same bank applied to plain sky and ground: a background pixel's noisy value,
        # (sky + n+) - n- with saturation, read in one copy instead of two passes per frame
        self._noisy_bg: list[tuple[np.ndarray, np.ndarray]] = []
        self._canvas = np.empty((H, W, 3), np.uint8)  # plain-background sphere boxes
        self._noise_off = (NOISE_MARGIN_PX // NOISE_ALIGN_PX,) * 2  # window offsets, in steps
        self._token = next(_RENDERER_IDS)  # names this renderer's pixels in band keys
        #: the last frame: per row, ROW_SKY / ROW_GROUND when the whole row is a plain copy
        #: of the (noisy) background, else ROW_MIXED; None when unknown (blur, inside)
        self._rows: np.ndarray | None = None
        self._row_buf = np.empty(H, np.int8)
        #: the bands the last render left unpainted (``render(reused=...)``), top = 0
        self.unpainted_bands: tuple[int, ...] = ()
        # (band_px, band_keys(band_px)) of the last frame, once worked out
        self._keys_of_last: tuple[int, tuple[Hashable | None, ...] | None] | None = None
        self._last_noise: tuple[int, int, int] | None = None
        if self.noise_px > 0:
            assert rng is not None
            Hm, Wm = H + NOISE_MARGIN_PX, W + NOISE_MARGIN_PX
            for _ in range(NOISE_BANK):
                n = rng.normal(0.0, self.noise_px, (Hm, Wm, 3))
                n = np.rint(n)
                pos = np.clip(n, 0, 255).astype(np.uint8)
                neg = np.clip(-n, 0, 255).astype(np.uint8)
                self._noise.append((pos, neg))
                self._noisy_bg.append(
                    tuple(
                        cv2.subtract(
                            cv2.add(np.broadcast_to(np.array(c, np.uint8), pos.shape).copy(), pos),
                            neg,
                        )
                        for c in (sky_bgr, ground_bgr)
                    )
                )

    # -- background -------------------------------------------------------------------------

    def background(
        self,
        R_CL: np.ndarray,
        out: np.ndarray | None = None,
        sky: np.ndarray | None = None,
        ground: np.ndarray | None = None,
        row_sources: np.ndarray | None = None,
    ) -> np.ndarray:
        """Sky above, ground below the horizon implied by the attitude R_CL (F_L -> F_C).

        A pixel is ground when its ray has a positive 'down' component. Exact per pixel, but
        cheap: the coarse ray grid says, per vertical strip of the image, which rows the
        horizon can touch (grid points within one grid-cell angle of it); only those rows are
        tested per pixel, the rest of the strip is filled in one go. ``sky``, ``ground``:
        (H, W, 3) images to take those pixels from (default: the plain colours). ``row_sources``:
        an (H,) int8 array to receive, per row, ROW_SKY or ROW_GROUND if every pixel of the
        row was copied from that image, else ROW_MIXED.
        Returns (H, W, 3) uint8 BGR (written into ``out`` if given)."""
        down_C = np.asarray(R_CL, float)[:, 2]  # F_L 'down' expressed in F_C
        strips = self._horizon_strips(down_C)
        if row_sources is not None:
            self._row_sources(strips, row_sources)
        img = out if out is not None else np.empty_like(self._sky)
        self._paint(down_C, strips, img, sky, ground)
        return img

    def _horizon_strips(self, down_C: np.ndarray) -> list[tuple[int, int, int, int, bool, bool]]:
        """Per vertical strip of the image, (c0, c1, r0, r1, top_ground, bottom_ground): its
        columns [c0, c1), the rows [r0, r1) the horizon can touch, and whether the rows
        above r0 and below r1 (uniform) are ground."""
        H = self.cal.height_px
        g = (self._grid @ down_C).reshape(len(self._gv), len(self._gu))
        near = np.abs(g) <= self._grid_margin
        out = []
        for c0, c1, j0, j1 in self._strips:
            rows = np.flatnonzero(near[:, j0:j1].any(axis=1))
            if rows.size == 0:
                r0 = r1 = 0
            else:
                r0 = max(0, int(self._gv[rows[0]]) - COARSE_STEP_PX)
                r1 = min(H, int(self._gv[rows[-1]]) + COARSE_STEP_PX + 1)
            # above r0 and below r1 the strip is uniform; its sign from any grid point there
            out.append((c0, c1, r0, r1, bool(g[0, j0] > 0), bool(g[-1, j0] > 0)))
        return out

    def _row_sources(self, strips, row_sources: np.ndarray) -> None:
        """Per row, ROW_SKY / ROW_GROUND when every strip copies it from that image, else
        ROW_MIXED (see :meth:`background`)."""
        H = self.cal.height_px
        for k, (_, _, r0, r1, top_ground, bottom_ground) in enumerate(strips):
            for a, b, is_ground in ((0, r0, top_ground), (r1, H, bottom_ground)):
                if b > a:
                    code = ROW_GROUND if is_ground else ROW_SKY
                    if k == 0:
                        row_sources[a:b] = code
                    else:  # a row is plain only if every strip took it from one image
                        seg = row_sources[a:b]
                        seg[seg != code] = ROW_MIXED
            row_sources[r0:r1] = ROW_MIXED

    def _paint(self, down_C, strips, img, sky=None, ground=None, rows=None) -> None:
        """Paint the background of :meth:`_horizon_strips` into img; ``rows``: the row runs
        [a, b) to paint (default all), which must contain every strip's horizon rows."""
        H = self.cal.height_px
        sky = self._sky if sky is None else sky
        ground = self._ground if ground is None else ground
        runs = ((0, H),) if rows is None else rows
        for c0, c1, r0, r1, top_ground, bottom_ground in strips:
            for a, b, is_ground in ((0, r0, top_ground), (r1, H, bottom_ground)):
                src = ground if is_ground else sky
                for a2, b2 in runs:
                    a2, b2 = max(a, a2), min(b, b2)
                    if b2 > a2:
                        img[a2:b2, c0:c1] = src[a2:b2, c0:c1]
            if r1 > r0:
                d = self._down_dot(down_C, r0, r1, c0, c1)
                img[r0:r1, c0:c1] = sky[r0:r1, c0:c1]
                cv2.copyTo(ground[r0:r1, c0:c1], cv2.compare(d, 0.0, cv2.CMP_GT), img[r0:r1, c0:c1])

    def _background_box(self, down_C: np.ndarray, img: np.ndarray, box) -> None:
        """Plain sky/ground into img within box (x0, y0, x1, y1), per pixel: the same pixels
        :meth:`background` gives there."""
        x0, y0, x1, y1 = box
        img[y0:y1, x0:x1] = self._sky[y0:y1, x0:x1]
        d = self._down_dot(down_C, y0, y1, x0, x1)
        cv2.copyTo(self._ground[y0:y1, x0:x1], cv2.compare(d, 0.0, cv2.CMP_GT), img[y0:y1, x0:x1])

    # -- one sphere -------------------------------------------------------------------------

    def _bbox(self, c_hat: np.ndarray, alpha: float) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1) that surely contains the cone of half-angle alpha about
        c_hat: coarse-grid rays within alpha + grid margin, widened by one grid step. None
        at once for a cone wholly outside the field of view (behind the camera, say): no ray
        is within alpha + margin of c_hat when c_hat is farther than that from every ray."""
        off_axis = math.acos(max(-1.0, min(1.0, float(c_hat[0]))))
        if off_axis > self._max_off_axis + alpha + self._grid_margin:
            return None
        return self._bbox_grid(c_hat, alpha)

    def _bbox_grid(self, c_hat: np.ndarray, alpha: float) -> tuple[int, int, int, int] | None:
        """:meth:`_bbox` by the coarse grid alone."""
        cosmin = math.cos(min(math.pi, alpha + self._grid_margin))
        dots = cv2.transform(self._grid_img, np.array([c_hat], np.float32))
        bx, by, bw, bh = cv2.boundingRect(cv2.compare(dots, cosmin, cv2.CMP_GE))
        if bw == 0 or bh == 0:
            return None
        W, H = self.cal.width_px, self.cal.height_px
        s = COARSE_STEP_PX
        x0 = max(0, int(self._gu[bx]) - s)
        x1 = min(W, int(self._gu[bx + bw - 1]) + s + 1)
        y0 = max(0, int(self._gv[by]) - s)
        y1 = min(H, int(self._gv[by + bh - 1]) + s + 1)
        return x0, y0, x1, y1

    def _draw_sphere(
        self,
        img: np.ndarray,
        c: np.ndarray,
        radius_m: float,
        color_bgr: tuple[int, int, int],
        light_C: np.ndarray,
        box: tuple[int, int, int, int],
    ) -> tuple[float, bool]:
        """Blend one sphere (centre c in F_C, m) into img within box -> (coverage sum, whether
        some coverage lies on the image border).

        Coverage is 1 where the pixel ray is more than half a pixel inside the silhouette
        cone, 0 beyond half a pixel outside, and linear in the angle in between; that band
        is evaluated in float64 with the cross product (no cancellation at small angles),
        the rest in float32 from one ``cv2.transform`` of the precomputed rays."""
        x0, y0, x1, y1 = box
        dist = float(np.linalg.norm(c))
        ch = c / dist
        alpha = math.asin(min(1.0, radius_m / dist))
        half = 0.5 / self._k_min * 1.05
        cos_t = self._dot(ch, y0, y1, x0, x1)
        m_out = cv2.compare(cos_t, math.cos(min(alpha + half, math.pi)), cv2.CMP_GT)
        bx, by, bw, bh = cv2.boundingRect(m_out)
        if bw == 0 or bh == 0:
            return 0.0, False
        # tight box around the silhouette and its anti-aliasing band
        cos_t = cos_t[by : by + bh, bx : bx + bw]
        x0, y0, x1, y1 = x0 + bx, y0 + by, x0 + bx + bw, y0 + by + bh
        if bw < 2 or bh < 2:
            # OpenCV takes a 1x1 array for a scalar (cv2.multiply(a, 2.0) of a 1x1 a is
            # 4x1): grow the box to 2x2; its extra pixels are outside the band, coverage 0
            H, W = self.px_per_rad.shape[:2]
            x0, x1 = _at_least_two(x0, x1, W)
            y0, y1 = _at_least_two(y0, y1, H)
            cos_t = self._dot(ch, y0, y1, x0, x1)
        # coverage: 0.5 + (alpha - theta)·k, with alpha - theta from the cosine linearised
        # at the edge, (cos θ - cos α) / sin α (exact at the edge, where coverage is 0.5;
        # a function of θ only, so symmetric about the centre direction)
        cov = cv2.subtract(cos_t, math.cos(alpha))
        cov = cv2.multiply(cov, self.px_per_rad[y0:y1, x0:x1], scale=1.0 / math.sin(alpha))
        cov = cv2.min(cv2.max(cv2.add(cov, 0.5), 0.0), 1.0)
        if not self._all_valid:
            cov = cv2.multiply(cov, self._valid_f[y0:y1, x0:x1])
        inside = cv2.compare(cov, 1.0, cv2.CMP_GE)
        band = cv2.findNonZero(cv2.subtract(cv2.compare(cov, 0.0, cv2.CMP_GT), inside))
        total = float(cv2.sumElems(cov)[0])
        if total <= 0:
            return 0.0, False
        W, H = self.cal.width_px, self.cal.height_px
        edge = bool(
            (x0 == 0 and cov[:, 0].max() > 0)
            or (x1 == W and cov[:, -1].max() > 0)
            or (y0 == 0 and cov[0].max() > 0)
            or (y1 == H and cov[-1].max() > 0)
        )
        # Lambert shading at the hit point (the limb for edge pixels), float32:
        # t = dist·cos - sqrt(r² - dist²·sin²) along the ray; n·l = (t·(d·l) - c·l) / r.
        dl = self._dot(light_C, y0, y1, x0, x1)
        q = cv2.multiply(cos_t, cos_t, scale=dist * dist)
        q = cv2.sqrt(cv2.max(cv2.subtract(q, dist * dist - radius_m * radius_m), 0.0))
        t = cv2.scaleAdd(cos_t, dist, -q)
        g = 255.0 * (1.0 - AMBIENT) / radius_m
        ndl = cv2.subtract(cv2.multiply(t, dl, scale=g), float(c @ light_C) * g)
        # shade level max(n·l, 0) + ambient, in 8 bits: the cap at 255 (full light) is the
        # conversion's saturation
        s8 = cv2.convertScaleAbs(cv2.max(ndl, 0.0), beta=255.0 * AMBIENT)
        col = cv2.LUT(cv2.cvtColor(s8, cv2.COLOR_GRAY2BGR), self._lut(color_bgr))
        roi = img[y0:y1, x0:x1]
        cv2.copyTo(col, inside, roi)
        if band is not None:
            bxy = band.reshape(-1, 2)
            bu, bv = bxy[:, 0], bxy[:, 1]
            w = cov[bv, bu][:, None]
            old = roi[bv, bu].astype(np.float32)
            roi[bv, bu] = (old + w * (col[bv, bu] - old) + 0.5).astype(np.uint8)
        return total, edge

    def _lut(self, color_bgr: tuple[int, int, int]) -> np.ndarray:
        """(256, 1, 3) uint8 table: shade level 0..255 -> shaded colour."""
        lut = self._luts.get(color_bgr)
        if lut is None:
            lvl = np.arange(256, dtype=float)[:, None] / 255.0
            lut = np.clip(lvl * np.asarray(color_bgr, float) + 0.5, 0, 255).astype(np.uint8)
            lut = self._luts[color_bgr] = lut.reshape(256, 1, 3)
        return lut

    def _down_dot(self, down_C: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """(h, w) float32: the box's pixel rays dotted with F_L 'down' (3,) in F_C, in one
        pass (cv2.transform); only its sign is used (sky or ground), by :meth:`background`
        and :meth:`_background_box` alike, so the two give the same pixels."""
        return cv2.transform(self.rays[y0:y1, x0:x1], np.asarray([down_C], np.float32))

    def _dot(self, vec: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """(h, w) float32: pixel rays in the box dotted with ``vec`` (3,) (F_C)."""
        px, py, pz = self._planes
        if (y1 - y0) * (x1 - x0) == 1:  # OpenCV would take the 1x1 array for a scalar
            v = np.asarray(vec, np.float32)
            p = (px[y0:y1, x0:x1], py[y0:y1, x0:x1], pz[y0:y1, x0:x1])
            return (p[0] * v[0] + p[1] * v[1] + p[2] * v[2]).astype(np.float32)
        a = cv2.multiply(px[y0:y1, x0:x1], float(vec[0]))
        a = cv2.scaleAdd(py[y0:y1, x0:x1], float(vec[1]), a)
        return cv2.scaleAdd(pz[y0:y1, x0:x1], float(vec[2]), a)

    # -- whole frame ------------------------------------------------------------------------

    def band_keys(self, band_px: int) -> tuple[Hashable | None, ...] | None:
        """Per band of ``band_px`` rows of the last rendered frame (top to bottom), a key
        naming its exact pixels when the band is plain background (sky or ground, with this
        frame's noise window), else None; None when the frame's rows are not known (blur,
        camera inside a sphere) or H is not a whole number of bands. Two bands of this
        renderer with equal keys hold identical pixels, so their encodings can be shared.
        A key is a tuple whose second item is the band's ROW_SKY or ROW_GROUND."""
        if self._keys_of_last is not None and self._keys_of_last[0] == band_px:
            return self._keys_of_last[1]  # worked out already for this frame (render)
        keys = self._band_keys(band_px)
        self._keys_of_last = (band_px, keys)
        return keys

    def _band_keys(self, band_px: int) -> tuple[Hashable | None, ...] | None:
        rows, H = self._rows, self.cal.height_px
        if rows is None or band_px <= 0 or H % band_px:
            return None
        b = rows.reshape(-1, band_px)
        code = b[:, 0]
        plain = (b.min(axis=1) == code) & (b.max(axis=1) == code) & (code != ROW_MIXED)
        if self._last_noise is None:  # plain colours: every sky (ground) band is the same
            return tuple(
                (self._token, int(c)) if p else None for c, p in zip(code, plain, strict=True)
            )
        k, oy, ox = self._last_noise
        return tuple(
            (self._token, int(c), k, oy + i * band_px, ox) if p else None
            for i, (c, p) in enumerate(zip(code, plain, strict=True))
        )

    def render(
        self,
        R_CL: np.ndarray,
        p_cam_ned_m: np.ndarray,
        spheres: list[Sphere] | tuple,
        reused: Container[Hashable] | None = None,
        band_px: int = NOISE_ALIGN_PX,
        overlay_rows: Sequence[tuple[int, int]] = (),
    ) -> tuple[np.ndarray, list[SphereTruth]]:
        """Render one frame.

        R_CL: (3, 3) rotation F_L -> F_C; p_cam_ned_m: (3,) camera position in F_L (NED), m;
        spheres: what to draw. Returns (image (H, W, 3) uint8 BGR, one SphereTruth per sphere
        in the order given).

        reused: band keys (:meth:`band_keys` of ``band_px`` rows) whose pixels the caller
        already holds encoded (a :class:`sim.camera.jpeg_bands.BandJpegEncoder`'s cache). Those
        plain background bands are left unpainted, their pixels undefined, and listed in
        :attr:`unpainted_bands`: the image is then only for that encoder.

        overlay_rows: rows [y0, y1) the caller will draw over after this render (say the
        ``distractors`` boxes): like a sphere's rows, their bands get no key, so they are
        painted and never reused.
        """
        R_CL = np.asarray(R_CL, float)
        p_cam = np.asarray(p_cam_ned_m, float).reshape(3)
        W, H = self.cal.width_px, self.cal.height_px
        light_C = R_CL @ _LIGHT_UNIT_NED
        geo = []
        for s in spheres:
            c = R_CL @ (np.asarray(s.position_ned_m, float) - p_cam)
            dist = float(np.linalg.norm(c))
            geo.append((c, dist, dist <= s.radius_m))
        inside = [i for i, g in enumerate(geo) if g[2]]
        drawn: dict[int, tuple[float, tuple[int, int, int, int] | None, bool]] = {}
        noise = None  # (bank, row offset, column offset) of this frame's sensor noise
        if self._noise:
            assert self.rng is not None
            k, sy, sx = (int(v) for v in self.rng.integers(0, (len(self._noise), *self._noise_off)))
            noise = (k, sy * NOISE_ALIGN_PX, sx * NOISE_ALIGN_PX)
        # Noise without blur is folded: the background comes noisy from the bank, spheres are
        # drawn on a plain background in their boxes and only those boxes are noised. The
        # same pixels as noising the whole frame, in one pass over it instead of three.
        folded = noise is not None and self.blur_px == 0 and not inside
        # which rows stay plain background copies (for band_keys): known without blur
        rows = self._row_buf if self.blur_px == 0 and not inside else None
        self._rows, self._last_noise = None, noise
        self._keys_of_last = None
        self.unpainted_bands = ()
        down_C = R_CL[:, 2]  # F_L 'down' expressed in F_C
        strips = self._horizon_strips(down_C)
        if rows is not None:
            self._row_sources(strips, rows)
        img = np.empty((H, W, 3), np.uint8)
        sky_src = ground_src = None
        canvas = img
        if folded:
            k, oy, ox = noise
            sky_n, ground_n = self._noisy_bg[k]
            win = (slice(oy, oy + H), slice(ox, ox + W))
            sky_src, ground_src = sky_n[win], ground_n[win]
            canvas = self._canvas
        if inside:
            # The camera is inside a sphere: it sees the inside of the nearest such shell.
            i = min(inside, key=lambda k: geo[k][1] - spheres[k].radius_m)
            img[:] = (np.asarray(spheres[i].color_bgr, float) * AMBIENT * 0.8).astype(np.uint8)
            drawn[i] = (float(W * H), (0, 0, W, H), True)
        else:
            plan = []  # (sphere index, pixel box), far to near
            for i in sorted(range(len(spheres)), key=lambda k: -geo[k][1]):
                c, dist, _ = geo[i]
                box = self._bbox(c / dist, math.asin(spheres[i].radius_m / dist))
                if box is None or box[2] <= box[0] or box[3] <= box[1]:
                    drawn[i] = (0.0, None, False)
                else:
                    plan.append((i, box))
            rects = _disjoint_boxes([b for _, b in plan]) if folded else []
            if rows is not None:  # rows a sphere box (or, folded, a noised box) touches
                for _, y0, _, y1 in rects if folded else [b for _, b in plan]:
                    rows[y0:y1] = ROW_MIXED
                for y0, y1 in overlay_rows:
                    rows[max(0, y0) : max(0, y1)] = ROW_MIXED
                self._rows = rows
            paint = None
            keys = self.band_keys(band_px) if reused is not None else None
            if keys is not None:
                skip = [key is not None and key in reused for key in keys]  # type: ignore[operator]
                self.unpainted_bands = tuple(b for b, sk in enumerate(skip) if sk)
                paint = _band_runs(skip, band_px)
            self._paint(down_C, strips, img, sky_src, ground_src, paint)
            for r in rects:
                self._background_box(R_CL[:, 2], canvas, r)
            for i, box in plan:
                s = spheres[i]
                cov, edge = self._draw_sphere(
                    canvas, geo[i][0], s.radius_m, s.color_bgr, light_C, box
                )
                drawn[i] = (cov, box if cov > 0 else None, edge)
            if folded:
                pos, neg = self._noise[k]
                for x0, y0, x1, y1 in rects:
                    box_n = cv2.add(canvas[y0:y1, x0:x1], pos[oy + y0 : oy + y1, ox + x0 : ox + x1])
                    cv2.subtract(
                        box_n, neg[oy + y0 : oy + y1, ox + x0 : ox + x1], img[y0:y1, x0:x1]
                    )
        if self.blur_px > 0:
            cv2.GaussianBlur(img, (0, 0), self.blur_px, dst=img)
        if noise is not None and not folded:
            k, oy, ox = noise
            pos, neg = self._noise[k]
            cv2.add(img, pos[oy : oy + H, ox : ox + W], dst=img)
            cv2.subtract(img, neg[oy : oy + H, ox : ox + W], dst=img)
        truths = []
        for i, s in enumerate(spheres):
            c, dist, ins = geo[i]
            alpha = math.pi / 2 if ins else math.asin(s.radius_m / dist)
            if c[0] > 0:
                uv = distort(c[1] / c[0], c[2] / c[0], self.cal.camera_matrix, self.cal.dist)
            else:
                uv = (math.nan, math.nan)
            in_img = bool(c[0] > 0 and -0.5 <= uv[0] < W - 0.5 and -0.5 <= uv[1] < H - 0.5)
            cov, box, edge = drawn.get(i, (0.0, None, False))
            occl = False
            for j, (cj, dj, inside_j) in enumerate(geo):
                if j == i or ins:
                    continue
                if inside_j:  # the camera is inside sphere j: it hides everything else
                    occl = True
                    continue
                if dj >= dist:
                    continue
                aj = math.asin(spheres[j].radius_m / dj)
                ang = math.acos(max(-1.0, min(1.0, float(c @ cj) / (dist * dj))))
                if ang < alpha + aj:
                    occl = True
            truths.append(
                SphereTruth(
                    name=s.name,
                    kind=s.kind,
                    u_px=float(uv[0]),
                    v_px=float(uv[1]),
                    p_C_m=c,
                    range_m=dist,
                    angular_radius_rad=alpha,
                    in_front=bool(c[0] > 0),
                    centre_in_image=in_img,
                    drawn=cov > 0,
                    edge_cut=bool(edge),
                    occluded=occl or (bool(inside) and i not in drawn),
                    camera_inside=bool(ins),
                    coverage_px=cov,
                    bbox=box,
                )
            )
        return img, truths


__all__ = [
    "GROUND_BGR",
    "SKY_BGR",
    "Calibration",
    "CalibrationError",
    "Renderer",
    "Sphere",
    "SphereTruth",
    "distort",
    "project_camera_points",
    "undistort_pixels",
]


def _at_least_two(lo: int, hi: int, size: int) -> tuple[int, int]:
    """A pixel range [lo, hi) grown to at least two pixels within [0, size)."""
    if hi - lo >= 2 or size < 2:
        return lo, hi
    return (lo, hi + 1) if hi < size else (lo - 1, hi)
