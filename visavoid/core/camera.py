"""Camera model: intrinsics + distortion (OpenCV calibration), mount, measurement model.

Frames. The camera frame F_C is the paper's: x_c along the optical axis, y_c right,
z_c down. OpenCV's camera frame is x right, y down, z forward; the conversion lives
in ONE place, :data:`R_CV_C` / :func:`paper_to_opencv`. ``R_BC`` maps F_C vectors
into body FRD (identity: camera looks along body x). For a vehicle attitude R_LB
the camera attitude is ``R_CL = (R_LB @ R_BC).T``.

Measurement space (decision, DESIGN errata 3). The EKF measures *undistorted ideal
pixels*: z = [cx + fx·y_c/x_c, cy + fy·z_c/x_c] (px), i.e. the paper's eq. (5) with
f in pixels and the principal point added. Raw detector pixels are undistorted
through OpenCV first (:meth:`CameraModel.undistort_px`). Measurement noise is then
specified directly in pixels, R = σ_px²·I, which is what a detector's error is
measured in. (Distortion stretches the noise slightly off-centre; for the small
distortions of a calibrated lens this is ignored.)
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np

from visavoid.core.types import InputError, as_rotation

#: Rotation from the paper's camera frame (x fwd, y right, z down) to OpenCV's
#: camera frame (x right, y down, z fwd): X_cv = R_CV_C @ X_C.
R_CV_C = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

#: Smallest optical-axis depth (m) at which h is evaluated; nearer/behind = not measurable.
MIN_DEPTH_M = 1e-3

_DIST_LENGTHS = (4, 5, 8, 12, 14)


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the key."""


def paper_to_opencv(X_C: np.ndarray) -> np.ndarray:
    """Convert (N,3) points from the paper's camera frame to OpenCV's (z forward)."""
    return np.asarray(X_C, dtype=float) @ R_CV_C.T


def _read_matrix(fs: cv2.FileStorage, key: str, path: Path) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: missing key '{key}'")
    mat = None
    try:
        mat = node.mat()
    except cv2.error:
        mat = None
    if mat is None and node.isSeq():  # plain JSON/YAML nested lists
        rows = []
        for i in range(node.size()):
            item = node.at(i)
            if item.isSeq():
                rows.append([item.at(j).real() for j in range(item.size())])
            else:
                rows.append([item.real()])
        try:
            mat = np.array(rows, dtype=float)
        except ValueError:
            raise CalibrationError(f"{path}: key '{key}': ragged matrix") from None
        if mat.ndim == 2 and mat.shape[1] == 1:
            mat = mat.ravel()
    if mat is None:
        raise CalibrationError(f"{path}: key '{key}': not a matrix")
    mat = np.asarray(mat, dtype=float)
    if not np.isfinite(mat).all():
        raise CalibrationError(f"{path}: key '{key}': non-finite entries")
    return mat


def _read_int(fs: cv2.FileStorage, key: str, path: Path) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: missing key '{key}'")
    if not (node.isInt() or node.isReal()):
        raise CalibrationError(f"{path}: key '{key}': not a number")
    value = node.real()
    if not math.isfinite(value) or value != int(value) or value <= 0:
        raise CalibrationError(f"{path}: key '{key}': must be a positive integer, got {value}")
    return int(value)


def _parse_error_text(path: Path, exc: BaseException) -> str:
    """OpenCV's FileStorage parse error (a SystemError wrapping a cv2.error that says
    ``FILE(LINE): WHAT``) -> one line naming the file, the line, the key there and what is
    wrong."""
    cause = exc.__cause__ or exc.__context__ or exc
    m = re.search(r"\((\d+)\): (.*?)'?\s*$", str(cause).strip())
    if m is None:
        return f"{path}: not a readable OpenCV FileStorage file ({cause})"
    line_no, what = int(m.group(1)), m.group(2).strip()
    try:
        text = path.read_text(errors="replace").splitlines()[line_no - 1].strip()
    except (OSError, IndexError):
        text = ""
    key = re.split(r"[:\s]", text.lstrip("{[ "), maxsplit=1)[0].strip('"') if text else ""
    near = f" at key '{key}'" if key and not key.startswith(("%", "-", "#")) else ""
    return (
        f"{path}: not a readable OpenCV FileStorage file: line {line_no}{near}: {what} ({text!r})"
    )


class CameraModel:
    """Pinhole camera with OpenCV distortion, mounted on the body by ``R_BC``.

    Attributes: width_px, height_px (int); K (3,3) camera matrix; dist (k,)
    distortion coefficients (OpenCV order); fx, fy, cx, cy (px); R_BC (3,3)
    F_C -> body FRD; source (Path | None) the calibration file.
    """

    def __init__(
        self,
        width_px: int,
        height_px: int,
        K: np.ndarray,
        dist: np.ndarray | None = None,
        R_BC: np.ndarray | None = None,
        source: Path | None = None,
    ) -> None:
        where = str(source) if source is not None else "CameraModel"
        if int(width_px) <= 0 or int(height_px) <= 0:
            raise CalibrationError(
                f"{where}: image size must be positive, got {width_px}x{height_px}"
            )
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise CalibrationError(f"{where}: key 'camera_matrix' must be a finite 3x3 matrix")
        if (
            K[0, 0] <= 0
            or K[1, 1] <= 0
            or abs(K[2, 2] - 1.0) > 1e-9
            or K[1, 0]
            or K[2, 0]
            or K[2, 1]
        ):
            raise CalibrationError(
                f"{where}: key 'camera_matrix' must be [[fx,0,cx],[0,fy,cy],[0,0,1]], fx, fy > 0"
            )
        if K[0, 1] != 0.0:
            # cv2.projectPoints and cv2.undistortPoints ignore K[0][1], so a skewed matrix
            # would be half applied (the simulator's renderer does apply it)
            raise CalibrationError(
                f"{where}: key 'camera_matrix': skew K[0][1] = {K[0, 1]:g} is not supported "
                "(OpenCV's projection ignores it; cv2.calibrateCamera fixes it at 0)"
            )
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=float).ravel()
        if dist.size not in _DIST_LENGTHS or not np.isfinite(dist).all():
            raise CalibrationError(
                f"{where}: key 'distortion_coefficients' must have 4, 5, 8, 12 or 14 finite entries"
            )
        self.width_px = int(width_px)
        self.height_px = int(height_px)
        self.K = K.copy()
        self.dist = dist.copy()
        self.fx, self.fy = float(K[0, 0]), float(K[1, 1])
        self.cx, self.cy = float(K[0, 2]), float(K[1, 2])
        self.R_BC = np.eye(3) if R_BC is None else as_rotation(R_BC, "R_BC").copy()
        self.source = source
        self._distorted = bool(np.any(dist != 0.0))
        # the 12 coefficients project_point writes out (None: a tilted sensor, use OpenCV)
        d12 = np.zeros(12)
        d12[: min(dist.size, 12)] = dist[:12]
        self._dist12 = None if np.any(dist[12:] != 0.0) else tuple(float(v) for v in d12)
        self._rmax: float | None = None
        # the principal point must lie in the image or in_view tests are meaningless
        if not (0 <= self.cx < self.width_px and 0 <= self.cy < self.height_px):
            raise CalibrationError(f"{where}: key 'camera_matrix': principal point outside image")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_file(cls, path: str | Path, R_BC: np.ndarray | None = None) -> CameraModel:
        """Load an OpenCV FileStorage calibration (YAML or JSON).

        Keys: image_width, image_height (int), camera_matrix (3x3), distortion_coefficients
        (1xk, k in 4/5/8/12/14). Matrices may be ``!!opencv-matrix`` nodes or plain
        nested lists. Raises :class:`CalibrationError` naming the file and the key.
        """
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"{path}: calibration file not found")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except Exception as exc:  # OpenCV raises cv2.error/SystemError on parse errors
            raise CalibrationError(_parse_error_text(path, exc)) from None
        try:
            if not fs.isOpened():
                raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file")
            width = _read_int(fs, "image_width", path)
            height = _read_int(fs, "image_height", path)
            K = _read_matrix(fs, "camera_matrix", path)
            if K.shape != (3, 3):
                raise CalibrationError(f"{path}: key 'camera_matrix': expected 3x3, got {K.shape}")
            dist = _read_matrix(fs, "distortion_coefficients", path).ravel()
            if dist.size not in _DIST_LENGTHS:
                raise CalibrationError(
                    f"{path}: key 'distortion_coefficients': expected 4, 5, 8, 12 or 14 "
                    f"entries, got {dist.size}"
                )
        finally:
            fs.release()
        return cls(width, height, K, dist, R_BC=R_BC, source=path)

    @classmethod
    def from_hfov(
        cls, width_px: int, height_px: int, hfov_deg: float, R_BC: np.ndarray | None = None
    ) -> CameraModel:
        """Ideal pinhole (no distortion, square pixels) with the given horizontal FOV (deg).

        fx = fy = (width/2)/tan(hfov/2); principal point at the image centre
        ((w-1)/2, (h-1)/2), the convention of sim/data/cameras/default_640x480.yaml.
        """
        if not (0.0 < float(hfov_deg) < 180.0):
            raise CalibrationError(
                f"CameraModel.from_hfov: hfov_deg must be in (0, 180), got {hfov_deg}"
            )
        f = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width_px - 1) / 2.0], [0.0, f, (height_px - 1) / 2.0], [0, 0, 1.0]])
        return cls(width_px, height_px, K, np.zeros(5), R_BC=R_BC)

    def half_resolution(self) -> CameraModel:
        """The same camera seen at half resolution (width and height halved, as libjpeg's
        1/2 DCT scaling decodes a frame): half pixel (u', v') covers full pixels 2u'..2u'+1,
        so u = 2u' + 0.5 (pixel centres at integers), fx' = fx/2, cx' = (cx - 0.5)/2;
        distortion acts on normalised coordinates and is unchanged. Needs even sizes."""
        if self.width_px % 2 or self.height_px % 2:
            raise CalibrationError(
                f"half_resolution: needs an even image size, got {self.width_px}x{self.height_px}"
            )
        K = self.K.copy()
        K[0, 0], K[1, 1] = self.fx / 2.0, self.fy / 2.0
        K[0, 2], K[1, 2] = (self.cx - 0.5) / 2.0, (self.cy - 0.5) / 2.0
        return CameraModel(
            self.width_px // 2,
            self.height_px // 2,
            K,
            self.dist,
            R_BC=self.R_BC,
            source=self.source,
        )

    # ------------------------------------------------------------ pixel geometry
    def undistort(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N,2) -> undistorted normalised coordinates (N,2) = (y_c/x_c, z_c/x_c).

        Through ``cv2.undistortPoints`` (iterated to convergence); for a camera without
        distortion this is exactly (uv - c)/f and is computed directly.
        """
        uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
        if uv.shape[0] == 0:
            return np.zeros((0, 2))
        if not self._distorted:
            return (uv - (self.cx, self.cy)) / (self.fx, self.fy)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, criteria=criteria)
        return out.reshape(-1, 2)

    def undistort_px(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N,2) -> undistorted ideal pixels (N,2), the EKF's measurement space."""
        return self.normalised_to_ideal_px(self.undistort(uv_px))

    def normalised_to_ideal_px(self, xy: np.ndarray) -> np.ndarray:
        """Normalised (N,2) -> ideal (undistorted) pixels (N,2): c + f·xy."""
        return np.asarray(xy, dtype=float) * (self.fx, self.fy) + (self.cx, self.cy)

    def ideal_px_to_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pixels (N,2) -> normalised (N,2)."""
        return (np.asarray(uv, dtype=float) - (self.cx, self.cy)) / (self.fx, self.fy)

    def project(self, X_C: np.ndarray) -> np.ndarray:
        """Points (N,3) in F_C (m) -> raw distorted pixels (N,2) via ``cv2.projectPoints``.

        Raises :class:`InputError` if a point is not in front of the camera (x_c <= 0)
        or is not finite.
        """
        X = np.asarray(X_C, dtype=float).reshape(-1, 3)
        if not np.isfinite(X).all():
            raise InputError("CameraModel.project: X_C has non-finite entries")
        bad = np.flatnonzero(X[:, 0] <= MIN_DEPTH_M)
        if bad.size:
            raise InputError(
                f"CameraModel.project: X_C[{int(bad[0])}] is not in front of the camera"
            )
        if X.shape[0] == 0:
            return np.zeros((0, 2))
        zero = np.zeros(3)
        uv, _ = cv2.projectPoints(
            paper_to_opencv(X).reshape(-1, 1, 3), zero, zero, self.K, self.dist
        )
        return uv.reshape(-1, 2)

    def project_point(self, x_c: float, y_c: float, z_c: float) -> tuple[float, float]:
        """One point in F_C (m) -> raw distorted pixel (u, v): :meth:`project` without the
        array set-up (the detector projects one direction per sphere, and the overhead of
        ``cv2.projectPoints`` was most of it). OpenCV's model written out: radial k1..k6,
        tangential p1, p2, thin prism s1..s4; a tilted sensor (tau) goes through
        :meth:`project`. Raises :class:`InputError` as :meth:`project` does."""
        if not (math.isfinite(x_c) and math.isfinite(y_c) and math.isfinite(z_c)):
            raise InputError("CameraModel.project_point: non-finite point")
        if x_c <= MIN_DEPTH_M:
            raise InputError("CameraModel.project_point: point is not in front of the camera")
        d = self._dist12
        if d is None:
            u, v = self.project(np.array([[x_c, y_c, z_c]]))[0]
            return float(u), float(v)
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
        x, y = y_c / x_c, z_c / x_c  # OpenCV's normalised coordinates
        r2 = x * x + y * y
        r4 = r2 * r2
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r4
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + s3 * r2 + s4 * r4
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def pixel_in_image(self, u_px: float, v_px: float) -> bool:
        """True if (u, v) lies on the sensor: [-0.5, w-0.5] x [-0.5, h-0.5] (centres at ints)."""
        return -0.5 <= u_px <= self.width_px - 0.5 and -0.5 <= v_px <= self.height_px - 0.5

    def in_view(self, X_C: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Field-of-view test: (N,3) points in F_C -> (N,) bool, True if in front and imaged.

        margin_px shrinks the image on every side. Points far outside the lens' model
        (normalised radius beyond 1.5x the image corners') are out of view, which also
        guards against the wrap-around of polynomial distortion.
        """
        X = np.asarray(X_C, dtype=float).reshape(-1, 3)
        ok = np.isfinite(X).all(axis=1) & (X[:, 0] > MIN_DEPTH_M)
        out = np.zeros(X.shape[0], dtype=bool)
        if not ok.any():
            return out
        Xf = X[ok]
        xy = Xf[:, 1:] / Xf[:, :1]
        if self._rmax is None:  # computed once: 4 undistortions
            self._rmax = 1.5 * float(np.abs(self._corner_normalised()).max()) * math.sqrt(2.0)
        rmax = self._rmax
        near = np.hypot(xy[:, 0], xy[:, 1]) <= rmax
        uv = np.full((Xf.shape[0], 2), np.inf)
        if near.any():
            uv[near] = self.project(Xf[near])
        m = float(margin_px)
        inside = (
            (uv[:, 0] >= -0.5 + m)
            & (uv[:, 0] <= self.width_px - 0.5 - m)
            & (uv[:, 1] >= -0.5 + m)
            & (uv[:, 1] <= self.height_px - 0.5 - m)
        )
        out[np.flatnonzero(ok)] = inside
        return out

    def _corner_normalised(self) -> np.ndarray:
        w, h = self.width_px - 0.5, self.height_px - 0.5
        return self.undistort(np.array([[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h]]))

    # ------------------------------------------------------ measurement model (5), (9)
    def h(self, X_L: np.ndarray, R_CL: np.ndarray) -> np.ndarray:
        """Eq. (5) in ideal pixels: relative position X_L (3,) in F_L (m), camera attitude
        R_CL (3,3) -> z (2,) = [cx + fx·y_c/x_c, cy + fy·z_c/x_c] (px), X_C = R_CL X_L.

        Raises :class:`InputError` if the point is not in front of the camera. The z of
        :meth:`h_and_H` without H (the UKF asks it of every sigma point).
        """
        xc, yc, zc = (R_CL @ X_L).tolist()
        if not xc > MIN_DEPTH_M:
            raise InputError(
                f"h: relative position is not in front of the camera (x_c = {xc:.3g} m)"
            )
        return np.array([self.cx + self.fx * (yc / xc), self.cy + self.fy * (zc / xc)])

    def H(self, X_L: np.ndarray, R_CL: np.ndarray) -> np.ndarray:
        """Eq. (9) in ideal pixels: ∂h/∂X_L (2,3) (px/m) at X_L (3,) for attitude R_CL (3,3)."""
        _, H, _ = self.h_and_H(X_L, R_CL)
        return H

    def h_and_H(self, X_L: np.ndarray, R_CL: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """h (2,) px, H (2,3) px/m and the depth x_c (m) in one pass.

        H = diag(fx, fy) · (1/x_c)·[-h_n, I] · R_CL with h_n = (y_c/x_c, z_c/x_c) (eq. 9).
        Raises :class:`InputError` if x_c <= MIN_DEPTH_M (behind or at the camera).
        """
        R0, R1, R2 = R_CL[0], R_CL[1], R_CL[2]
        xc = float(R0 @ X_L)
        if not xc > MIN_DEPTH_M:
            raise InputError(
                f"h: relative position is not in front of the camera (x_c = {xc:.3g} m)"
            )
        inv = 1.0 / xc
        n1 = float(R1 @ X_L) * inv
        n2 = float(R2 @ X_L) * inv
        z = np.array([self.cx + self.fx * n1, self.cy + self.fy * n2])
        # rows: fx/x_c·(R_CL[1] - n1·R_CL[0]), fy/x_c·(R_CL[2] - n2·R_CL[0])
        H = np.array([(self.fx * inv) * (R1 - n1 * R0), (self.fy * inv) * (R2 - n2 * R0)])
        return z, H, xc

    def __repr__(self) -> str:
        return (
            f"CameraModel({self.width_px}x{self.height_px}, fx={self.fx:.2f}, fy={self.fy:.2f}, "
            f"cx={self.cx:.2f}, cy={self.cy:.2f}, distorted={self._distorted})"
        )
