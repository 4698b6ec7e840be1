"""Camera model: calibration loading, OpenCV conventions, h (5) and H (9)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from visavoid.core.camera import R_CV_C, CalibrationError, CameraModel, paper_to_opencv
from visavoid.core.types import InputError

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CAL = REPO / "sim" / "data" / "cameras" / "default_640x480.yaml"


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def distorted_camera() -> CameraModel:
    K = np.array([[500.0, 0.0, 330.0], [0.0, 505.0, 235.0], [0.0, 0.0, 1.0]])
    return CameraModel(640, 480, K, np.array([-0.25, 0.08, 0.001, -0.0005, -0.01]))


def write_fs(path: Path, width=640, height=480, K=None, D=None, skip=()) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if "image_width" not in skip:
        fs.write("image_width", width)
    if "image_height" not in skip:
        fs.write("image_height", height)
    if "camera_matrix" not in skip:
        fs.write(
            "camera_matrix",
            np.eye(3) * [500, 500, 1] + [[0, 0, 320], [0, 0, 240], [0, 0, 0]] if K is None else K,
        )
    if "distortion_coefficients" not in skip:
        fs.write("distortion_coefficients", np.zeros((1, 5)) if D is None else D)
    fs.release()
    return path


def test_default_calibration_is_the_60deg_pinhole():
    cam = CameraModel.from_file(DEFAULT_CAL)
    ideal = CameraModel.from_hfov(640, 480, 60.0)
    assert (cam.width_px, cam.height_px) == (640, 480)
    np.testing.assert_allclose(cam.K, ideal.K, rtol=1e-12)
    # 60° HFOV: a point 30° right lands on the sensor's right edge, u = w - 0.5
    uv = ideal.project(np.array([[1.0, np.tan(np.radians(30.0)), 0.0]]))
    np.testing.assert_allclose(uv, [[639.5, 239.5]], atol=1e-9)  # edge of pixel 639


def test_json_and_yaml_files_load_the_same(tmp_path):
    K = np.array([[510.0, 0.0, 321.0], [0.0, 512.0, 238.0], [0.0, 0.0, 1.0]])
    D = np.array([[-0.1, 0.01, 0.0, 0.0, 0.0]])
    a = CameraModel.from_file(write_fs(tmp_path / "c.yaml", K=K, D=D))
    b = CameraModel.from_file(write_fs(tmp_path / "c.json", K=K, D=D))
    plain = tmp_path / "plain.json"
    plain.write_text(
        json.dumps(
            {
                "image_width": 640,
                "image_height": 480,
                "camera_matrix": K.tolist(),
                "distortion_coefficients": D.ravel().tolist(),
            }
        )
    )
    c = CameraModel.from_file(plain)
    for cam in (a, b, c):
        np.testing.assert_allclose(cam.K, K)
        np.testing.assert_allclose(cam.dist, D.ravel())


@pytest.mark.parametrize(
    "case, expect",
    [
        ("missing_file", "not found"),
        ("garbage", "not a readable"),
        ("no_width", "image_width"),
        ("no_height", "image_height"),
        ("no_matrix", "camera_matrix"),
        ("no_dist", "distortion_coefficients"),
        ("bad_matrix_shape", "camera_matrix"),
        ("bad_dist_len", "distortion_coefficients"),
        ("negative_width", "image_width"),
        ("zero_focal", "camera_matrix"),
        ("skew", "skew"),
    ],
)
def test_malformed_calibration_names_file_and_key(tmp_path, case, expect):
    p = tmp_path / f"{case}.yaml"
    if case == "garbage":
        p.write_text("%YAML:1.0\ncamera_matrix: [1, 2\n  ::: {\n")
    elif case.startswith("no_"):
        key = {
            "no_width": "image_width",
            "no_height": "image_height",
            "no_matrix": "camera_matrix",
            "no_dist": "distortion_coefficients",
        }[case]
        write_fs(p, skip=(key,))
    elif case == "bad_matrix_shape":
        write_fs(p, K=np.eye(2))
    elif case == "bad_dist_len":
        write_fs(p, D=np.zeros((1, 3)))
    elif case == "negative_width":
        write_fs(p, width=-640)
    elif case == "zero_focal":
        write_fs(p, K=np.array([[0.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    elif case == "skew":  # OpenCV's projection ignores it: refused, not half applied
        write_fs(p, K=np.array([[500.0, 0.7, 320], [0, 500, 240], [0, 0, 1]]))
    with pytest.raises(CalibrationError) as ei:
        CameraModel.from_file(p)
    msg = str(ei.value)
    assert str(p) in msg and expect in msg


def test_opencv_frame_conversion_lives_in_one_place():
    # paper F_C: x forward, y right, z down -> OpenCV: x right, y down, z forward
    np.testing.assert_array_equal(paper_to_opencv(np.array([[1.0, 2.0, 3.0]])), [[2.0, 3.0, 1.0]])
    assert np.allclose(R_CV_C @ R_CV_C.T, np.eye(3)) and np.isclose(np.linalg.det(R_CV_C), 1.0)


def test_project_follows_the_pinhole_convention():
    cam = CameraModel.from_hfov(640, 480, 60.0)
    X = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0], [10.0, 0.0, 2.0], [5.0, -1.0, -0.5]])
    uv = cam.project(X)
    expect = np.c_[cam.cx + cam.fx * X[:, 1] / X[:, 0], cam.cy + cam.fy * X[:, 2] / X[:, 0]]
    np.testing.assert_allclose(uv, expect, atol=1e-9)
    assert uv[1, 0] > cam.cx and uv[2, 1] > cam.cy  # right is +u, down is +v
    with pytest.raises(InputError, match=r"X_C\[1\]"):
        cam.project(np.array([[1.0, 0, 0], [-1.0, 0, 0]]))


def test_undistort_inverts_opencv_projection_with_distortion():
    cam = distorted_camera()
    rng = np.random.default_rng(3)
    n = rng.uniform(-0.5, 0.5, (200, 2))
    X = np.c_[np.ones(200), n] * rng.uniform(1, 50, (200, 1))
    uv = cam.project(X)
    np.testing.assert_allclose(cam.undistort(uv), n, atol=1e-9)
    ideal = cam.undistort_px(uv)
    np.testing.assert_allclose(ideal, n * (cam.fx, cam.fy) + (cam.cx, cam.cy), atol=1e-6)
    # the no-distortion fast path equals OpenCV's own undistortPoints
    pin = CameraModel.from_hfov(640, 480, 60.0)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), pin.K, pin.dist).reshape(-1, 2)
    np.testing.assert_allclose(pin.undistort(uv), ref, atol=1e-12)


@pytest.mark.parametrize(
    "dist",
    [
        [0.0] * 5,
        [-0.25, 0.08, 0.001, -0.0005, -0.01],
        [-0.2, 0.05, 0.002, 0.001, -0.01, 0.03, -0.01, 0.005],
        [-0.2, 0.05, 0.002, 0.001, -0.01, 0.03, -0.01, 0.005, 0.001, -0.002, 0.0015, 0.0005],
        [-0.2, 0.05, 0.002, 0.001, -0.01, 0, 0, 0, 0, 0, 0, 0, 0.01, -0.02],  # tilted sensor
    ],
)
def test_project_point_is_opencvs_projection(dist):
    """The one-point path writes OpenCV's distortion model out by hand; it must give
    cv2.projectPoints' pixels (to 1e-9 px) for every coefficient it handles."""
    K = np.array([[500.0, 0.0, 330.0], [0.0, 505.0, 235.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(640, 480, K, np.array(dist))
    rng = np.random.default_rng(8)
    X = np.c_[np.ones(100), rng.uniform(-0.6, 0.6, (100, 2))] * rng.uniform(0.5, 300, (100, 1))
    ref = cam.project(X)
    got = np.array([cam.project_point(*x) for x in X.tolist()])
    np.testing.assert_allclose(got, ref, atol=1e-9, rtol=0)
    with pytest.raises(InputError, match="front"):
        cam.project_point(-1.0, 0.0, 0.0)
    with pytest.raises(InputError, match="finite"):
        cam.project_point(1.0, float("nan"), 0.0)


def test_half_resolution_sees_the_same_rays_on_half_pixels():
    """Half pixel (u', v') covers full pixels 2u'..2u'+1: every point projects to
    ((u - 0.5) / 2, (v - 0.5) / 2) in the half camera, distortion included, and a
    libjpeg 1/2-scale decode of a one-dot image puts the dot there."""
    import simplejpeg

    cam = distorted_camera()
    half = cam.half_resolution()
    assert (half.width_px, half.height_px) == (320, 240)
    rng = np.random.default_rng(3)
    X = np.c_[np.ones(200), rng.uniform(-0.6, 0.6, (200, 2))] * rng.uniform(0.5, 300, (200, 1))
    np.testing.assert_allclose(half.project(X), (cam.project(X) - 0.5) / 2.0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(half.R_BC, cam.R_BC, atol=0)
    # a 4x4 white square at full pixels 100..103 x 60..63 (centre 101.5, 61.5) -> half
    # pixels 50..51 x 30..31 (centre 50.5, 30.5), from the decoder's own scaling
    img = np.zeros((480, 640, 3), np.uint8)
    img[60:64, 100:104] = 255
    h = simplejpeg.decode_jpeg(
        simplejpeg.encode_jpeg(img, 95, colorspace="BGR"), colorspace="BGR",
        min_height=240, min_width=320,
    )  # fmt: skip
    assert h.shape == (240, 320, 3)
    w = h[..., 1].astype(float)
    vv, uu = np.mgrid[0:240, 0:320]
    u_c, v_c = (w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()
    assert abs(u_c - (101.5 - 0.5) / 2) < 0.05 and abs(v_c - (61.5 - 0.5) / 2) < 0.05, (u_c, v_c)
    with pytest.raises(CalibrationError, match="even"):
        CameraModel.from_hfov(641, 480, 60.0).half_resolution()


def test_in_view():
    cam = CameraModel.from_hfov(640, 480, 60.0)
    t30 = np.tan(np.radians(30.0))
    X = np.array(
        [
            [10.0, 0.0, 0.0],  # centre
            [-10.0, 0.0, 0.0],  # behind
            [10.0, 10 * t30 * 0.99, 0.0],  # just inside the right edge
            [10.0, 10 * t30 * 1.01, 0.0],  # just outside
            [10.0, 0.0, 10 * (240.0 / cam.fy) * 1.01],  # below the bottom edge
            [0.0, 1.0, 0.0],  # in the image plane
            [1e-9, 1.0, 0.0],  # far off axis
        ]
    )
    np.testing.assert_array_equal(cam.in_view(X), [True, False, True, False, False, False, False])
    # distortion wrap-around: a far-off-axis point must not come back into the image
    assert not distorted_camera().in_view(np.array([[1.0, 5.0, 5.0]]))[0]


def test_H_matches_finite_differences():
    rng = np.random.default_rng(11)
    cams = [CameraModel.from_hfov(640, 480, 60.0), distorted_camera()]
    checked = 0
    for _ in range(200):
        cam = cams[checked % 2]
        R_CL = random_rotation(rng)
        X_C = np.r_[rng.uniform(2.0, 500.0), rng.uniform(-0.6, 0.6, 2)]
        X_C[1:] *= X_C[0]
        X_L = R_CL.T @ X_C
        H = cam.H(X_L, R_CL)
        num = np.empty((2, 3))
        for k in range(3):
            e = np.zeros(3)
            step = 1e-6 * max(1.0, abs(X_L[k]))
            e[k] = step
            num[:, k] = (cam.h(X_L + e, R_CL) - cam.h(X_L - e, R_CL)) / (2 * step)
        scale = np.abs(H).max()
        np.testing.assert_allclose(H, num, rtol=1e-6, atol=1e-6 * scale)
        # and h itself is eq. (5) in pixels
        np.testing.assert_allclose(
            cam.h(X_L, R_CL), [cam.cx + cam.fx * X_C[1] / X_C[0], cam.cy + cam.fy * X_C[2] / X_C[0]]
        )
        checked += 1
    assert checked == 200


def test_h_refuses_points_behind_the_camera():
    cam = CameraModel.from_hfov(640, 480, 60.0)
    with pytest.raises(InputError, match="not in front"):
        cam.h(np.array([-5.0, 0.0, 0.0]), np.eye(3))


def test_mount_R_BC_rotates_the_view():
    # camera looking down (pitch -90° about body y): body z is the optical axis
    R_BC = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    cam = CameraModel.from_hfov(640, 480, 60.0, R_BC=R_BC)
    R_CL = (np.eye(3) @ cam.R_BC).T
    below = np.array([0.0, 0.0, 20.0])  # 20 m below the vehicle in NED
    np.testing.assert_allclose(cam.h(below, R_CL), [cam.cx, cam.cy], atol=1e-12)
    with pytest.raises(InputError, match="R_BC"):
        CameraModel.from_hfov(640, 480, 60.0, R_BC=np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize(
    ("text", "suffix", "expect"),
    [
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height 480\n", ".yaml",
         r"line 4 at key 'image_height': Missing ':'"),
        ('{"image_width": 640, "camera_matrix": [1, 2,\n', ".json", r"line 1 at key 'image_width'"),
    ],
)  # fmt: skip
def test_a_calibration_parse_error_names_the_line_and_key(tmp_path, text, suffix, expect):
    """Not OpenCV's "returned a result with an exception set": the line, the key there and
    what the parser says."""
    path = tmp_path / f"cal{suffix}"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=expect) as err:
        CameraModel.from_file(path)
    assert "exception set" not in str(err.value)
