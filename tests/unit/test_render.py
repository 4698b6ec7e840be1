"""Renderer optics and drawing: own OpenCV-model distortion, exact silhouettes, horizon."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mavlink_bridge.rotations import euler_to_quat, quat_to_R
from sim.camera.in_loop import SimCamera, mount_R_BC
from sim.camera.render import (
    GROUND_BGR,
    NOISE_ALIGN_PX,
    NOISE_BANK,
    NOISE_MARGIN_PX,
    SKY_BGR,
    Calibration,
    CalibrationError,
    Renderer,
    Sphere,
    distort,
    project_camera_points,
    undistort_pixels,
)
from sim.scenarios.scenario import load_scenario
from sim.vehicle.base import VehicleTruth

DEFAULT_CAL = Path(__file__).parents[2] / "sim" / "data" / "cameras" / "default_640x480.yaml"
RED = (30, 30, 220)


def write_cal(path: Path, K, dist, w=640, h=480) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", w)
    fs.write("image_height", h)
    fs.write("camera_matrix", np.asarray(K, float))
    fs.write("distortion_coefficients", np.asarray(dist, float).reshape(1, -1))
    fs.release()
    return path


DIST_K = [[560.0, 0.0, 322.3], [0.0, 558.0, 236.8], [0.0, 0.0, 1.0]]
DIST_D = [-0.28, 0.09, 0.0012, -0.0008, -0.012]


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(Calibration.from_file(DEFAULT_CAL))


def R_CL_from_euler(roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    """Camera aligned with a body of this attitude (R_BC = I): R_CL = R_LB^T."""
    return quat_to_R(euler_to_quat(roll, pitch, yaw)).T


# --- calibration and optics ------------------------------------------------------------------


def test_calibration_loads_default():
    cal = Calibration.from_file(DEFAULT_CAL)
    assert (cal.width_px, cal.height_px) == (640, 480)
    assert cal.camera_matrix[0, 0] == pytest.approx(554.256, abs=1e-3)
    assert np.all(cal.dist == 0)


def test_calibration_errors_name_file_and_field(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        Calibration.from_file(tmp_path / "nope.yaml")
    p = write_cal(tmp_path / "bad.yaml", DIST_K, [0.1, 0.2, 0.3])
    with pytest.raises(CalibrationError, match=r"bad\.yaml.*distortion_coefficients"):
        Calibration.from_file(p)
    p = write_cal(tmp_path / "tilt.yaml", DIST_K, [0.0] * 12 + [0.01, 0.0])
    with pytest.raises(CalibrationError, match="tau"):
        Calibration.from_file(p)
    p = write_cal(
        tmp_path / "skew.yaml", [[560.0, 0.5, 322.3], [0.0, 558.0, 236.8], [0, 0, 1]], DIST_D
    )
    with pytest.raises(CalibrationError, match=r"skew\.yaml.*skew"):
        Calibration.from_file(p)
    p = tmp_path / "nokey.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.release()
    with pytest.raises(CalibrationError, match="image_height"):
        Calibration.from_file(p)


@pytest.mark.parametrize(
    "dist",
    [
        DIST_D,
        [0.05, -0.02, 0.001, 0.002, 0.0, 0.01, -0.003, 0.002],  # rational model
        [-0.1, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001, -0.0005, 0.0008, 0.0002],  # thin prism
    ],
)
def test_own_distortion_matches_opencv_convention(dist):
    """The renderer's optics are its own; they must agree with OpenCV's model and with the
    paper's camera frame (x forward, y right, z down)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(5, 50, 200)  # within the field of view, where the model is valid
    p_C = np.column_stack([x, x * rng.uniform(-0.6, 0.6, 200), x * rng.uniform(-0.45, 0.45, 200)])
    cal = Calibration(640, 480, np.array(DIST_K), np.r_[dist, np.zeros(12 - len(dist))])
    mine = project_camera_points(p_C, cal)
    X_cv = p_C[:, [1, 2, 0]]  # OpenCV camera frame: x right, y down, z forward
    ref, _ = cv2.projectPoints(X_cv, np.zeros(3), np.zeros(3), cal.camera_matrix, np.array(dist))
    assert np.max(np.abs(mine - ref.reshape(-1, 2))) < 1e-6
    # and the undistortion inverts it
    xn, yn, res = undistort_pixels(mine[:, 0], mine[:, 1], cal.camera_matrix, cal.dist)
    assert np.max(res) < 1e-6
    assert np.allclose(xn, p_C[:, 1] / p_C[:, 0], atol=1e-8)
    assert np.allclose(yn, p_C[:, 2] / p_C[:, 0], atol=1e-8)


def test_pixel_rays_point_through_their_pixels(tmp_path):
    cal = Calibration.from_file(write_cal(tmp_path / "d.yaml", DIST_K, DIST_D))
    r = Renderer(cal)
    for v, u in [(0, 0), (100, 600), (236, 322), (479, 639), (300, 17)]:
        ray = r.rays[v, u].astype(float)
        uu, vv = distort(ray[1] / ray[0], ray[2] / ray[0], cal.camera_matrix, cal.dist)
        assert (uu, vv) == pytest.approx((u, v), abs=1e-3)
    assert r.valid.all()


def test_behind_point_projects_to_nan():
    cal = Calibration.from_file(DEFAULT_CAL)
    uv = project_camera_points(np.array([[-10.0, 1.0, 1.0], [0.0, 1.0, 0.0]]), cal)
    assert np.isnan(uv).all()


# --- drawing ---------------------------------------------------------------------------------


def test_off_axis_sphere_is_the_exact_ellipse_not_a_circle(renderer, monkeypatch):
    """Cone of half-angle alpha about a direction theta off axis, cut by the image plane:
    radial extent f·tan(theta ± alpha), tangential half-width from the cone equation. Its
    centroid lies outwards of the projected centre f·tan(theta)."""
    import sim.camera.render

    # flat shading: coverage from one channel
    monkeypatch.setattr(sim.camera.render, "AMBIENT", 1.0)
    cal = renderer.cal
    f, cx, cy = cal.camera_matrix[0, 0], cal.camera_matrix[0, 2], cal.camera_matrix[1, 2]
    theta, alpha, rng_m = math.radians(21), math.radians(5), 100.0
    c = rng_m * np.array([math.cos(theta), math.sin(theta), 0.0])  # right, on the horizon
    s = Sphere("s", c, rng_m * math.sin(alpha), RED)
    img, (tr,) = renderer.render(np.eye(3), np.zeros(3), [s])  # R_CL = I: F_C = F_L here
    cov = (SKY_BGR[0] - img[..., 0].astype(float)) / (SKY_BGR[0] - RED[0])
    cov[int(cy) + 1 :] = np.clip(  # below the horizon the background is ground
        (GROUND_BGR[1] - img[int(cy) + 1 :, :, 1].astype(float)) / (GROUND_BGR[1] - RED[1]), 0, 1
    )

    def crossings(profile):  # sub-pixel positions where coverage crosses 0.5
        idx = np.nonzero(np.diff(np.sign(profile - 0.5)))[0]
        return [i + (0.5 - profile[i]) / (profile[i + 1] - profile[i]) for i in idx]

    y0 = (math.tan(theta + alpha) + math.tan(theta - alpha)) / 2
    b = math.sqrt((math.cos(theta) + y0 * math.sin(theta)) ** 2 / math.cos(alpha) ** 2 - 1 - y0**2)
    row = 0.5 * (cov[239] + cov[240])  # v = cy = 239.5
    u_lo, u_hi = crossings(row)
    assert u_lo == pytest.approx(cx + f * math.tan(theta - alpha), abs=0.25)
    assert u_hi == pytest.approx(cx + f * math.tan(theta + alpha), abs=0.25)
    col = cov[:, round(cx + f * y0)]
    v_lo, v_hi = crossings(col)
    assert v_lo == pytest.approx(cy - f * b, abs=0.25)
    assert v_hi == pytest.approx(cy + f * b, abs=0.25)
    assert (u_hi - u_lo) - (v_hi - v_lo) > 5  # clearly an ellipse (7.3 px longer radially)
    # truth is the projected centre; the silhouette centroid is outwards of it
    assert tr.u_px == pytest.approx(cx + f * math.tan(theta), abs=1e-6)
    vv, uu = np.mgrid[0:480, 0:640]
    w = np.clip(cov, 0, 1) * (np.abs(uu - tr.u_px) < 80) * (np.abs(vv - cy) < 80)
    centroid_u = float((w * uu).sum() / w.sum())
    assert centroid_u - tr.u_px == pytest.approx(f * (y0 - math.tan(theta)), abs=0.3)
    assert centroid_u - tr.u_px > 1.5  # 1.84 px outwards here


def test_horizon_follows_attitude(renderer):
    f, cy = renderer.cal.camera_matrix[1, 1], renderer.cal.camera_matrix[1, 2]

    def horizon_row(img, col):
        g = np.all(img[:, col] == GROUND_BGR, axis=1)
        return int(np.argmax(g))  # first ground row

    img = renderer.background(R_CL_from_euler())
    assert np.all(img[: int(cy)] == SKY_BGR) and np.all(img[int(cy) + 1 :] == GROUND_BGR)
    pitch = math.radians(10)  # nose up: the horizon drops in the image
    img = renderer.background(R_CL_from_euler(pitch=pitch))
    assert horizon_row(img, 320) == pytest.approx(cy + f * math.tan(pitch), abs=1.0)
    roll = math.radians(20)  # right wing down: horizon rises on the right side
    img = renderer.background(R_CL_from_euler(roll=roll))
    slope = (horizon_row(img, 520) - horizon_row(img, 120)) / 400
    assert slope == pytest.approx(-math.tan(roll), abs=0.01)
    # looking straight down (pitch -90): all ground; straight up: all sky
    assert np.all(renderer.background(R_CL_from_euler(pitch=-math.pi / 2 + 0.01)) == GROUND_BGR)
    assert np.all(renderer.background(R_CL_from_euler(pitch=math.pi / 2 - 0.01)) == SKY_BGR)


def test_fast_horizon_fill_is_exact_per_pixel(tmp_path):
    """The strip-wise fill must equal the brute-force per-pixel test, distortion included."""
    cal = Calibration.from_file(write_cal(tmp_path / "d.yaml", DIST_K, DIST_D))
    r = Renderer(cal)
    rng = np.random.default_rng(4)
    for _ in range(12):
        R_CL = R_CL_from_euler(*rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1]))
        ground = (r.rays.astype(float) @ R_CL[:, 2]) > 0
        expected = np.where(ground[..., None], GROUND_BGR, SKY_BGR).astype(np.uint8)
        got = r.background(R_CL)
        # rays within float32 rounding of the horizon may go either way
        tie = np.abs(r.rays.astype(float) @ R_CL[:, 2]) < 1e-6
        assert np.array_equal(got[~tie], expected[~tie])


def test_behind_and_outside_view_not_drawn(renderer):
    bg = renderer.background(np.eye(3))
    behind = Sphere("b", np.array([-50.0, 0.0, 0.0]), 5.0, RED)
    aside = Sphere("a", np.array([10.0, 40.0, 0.0]), 2.0, RED)  # ~76 deg to the right
    img, trs = renderer.render(np.eye(3), np.zeros(3), [behind, aside])
    assert np.array_equal(img, bg)
    assert [t.drawn for t in trs] == [False, False]
    assert not trs[0].in_front and math.isnan(trs[0].u_px)
    assert trs[1].in_front and not trs[1].centre_in_image


def test_field_of_view_pretest_of_the_sphere_box_changes_no_box(tmp_path):
    """The sphere box's quick out (a cone wholly outside the field of view) gives the grid
    search's answer for directions all round the camera, at the edge of the view too, with
    and without distortion."""
    cals = [DEFAULT_CAL, write_cal(tmp_path / "d.yaml", DIST_K, DIST_D)]
    rng = np.random.default_rng(11)
    for cal in cals:
        r = Renderer(Calibration.from_file(cal))
        c = rng.normal(size=(3000, 3))
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        alpha = 10.0 ** rng.uniform(-3.0, -0.2, len(c))
        quick = 0
        for c_hat, a in zip(c, alpha, strict=True):
            box = r._bbox(c_hat, float(a))
            assert box == r._bbox_grid(c_hat, float(a)), f"{cal.name}: c {c_hat}, alpha {a}"
            off = math.acos(float(c_hat[0]))
            quick += off > r._max_off_axis + a + r._grid_margin
        assert 1000 < quick < 2900, f"{quick} of 3000 took the quick out"
        # the boundary: the field of view's widest ray is reached, and not just beyond it
        edge = r.rays.reshape(-1, 3)[np.argmin(r.rays[..., 0])].astype(float)
        assert r._bbox(edge / np.linalg.norm(edge), 1e-3) is not None


def test_partly_visible_sphere_centre_outside_image_is_cut(renderer):
    s = Sphere("e", np.array([20.0, 12.5, 0.0]), 2.0, RED)  # centre just right of the image
    img, (t,) = renderer.render(np.eye(3), np.zeros(3), [s])
    assert t.drawn and t.edge_cut and not t.centre_in_image
    assert (img[:, -1, 2].astype(int) - img[:, -1, 0] > 100).any()


def test_camera_inside_sphere_and_occlusion(renderer):
    big = Sphere("in", np.array([1.0, 0.0, 0.0]), 3.0, RED)
    other = Sphere("o", np.array([50.0, 0.0, 0.0]), 3.0, (40, 180, 40), "distractor")
    img, trs = renderer.render(np.eye(3), np.zeros(3), [big, other])
    assert trs[0].camera_inside and trs[0].edge_cut and not trs[1].drawn and trs[1].occluded
    assert np.all(img == img[0, 0]) and img[0, 0, 2] > 2 * img[0, 0, 0]
    # the camera exactly at a sphere's centre (the paper's path goes through obstacle 2)
    img, trs = renderer.render(np.eye(3), np.zeros(3), [Sphere("z", np.zeros(3), 3.0, RED), other])
    assert trs[0].camera_inside and trs[1].occluded and math.isnan(trs[0].u_px)
    near = Sphere("n", np.array([50.0, 0.0, 0.0]), 3.0, (40, 180, 40), "distractor")
    far = Sphere("f", np.array([100.0, 0.0, 0.0]), 10.0, RED)
    img, (tn, tf) = renderer.render(np.eye(3), np.zeros(3), [near, far])
    c = img[240, 320].astype(int)
    assert c[1] > c[2]  # the near green sphere is in front at the centre
    assert tf.occluded and not tn.occluded
    far_px = img[240, 320 + 45].astype(int)
    assert far_px[2] > 2 * far_px[1]  # the far red sphere shows around it


def test_noise_is_seeded_and_has_the_stated_std():
    cal = Calibration.from_file(DEFAULT_CAL)
    s = [Sphere("s", np.array([60.0, 3.0, -1.0]), 3.0, RED)]
    clean, _ = Renderer(cal).render(np.eye(3), np.zeros(3), s)
    a1, _ = Renderer(cal, 5.0, rng=np.random.default_rng(1)).render(np.eye(3), np.zeros(3), s)
    a2, _ = Renderer(cal, 5.0, rng=np.random.default_rng(1)).render(np.eye(3), np.zeros(3), s)
    b, _ = Renderer(cal, 5.0, rng=np.random.default_rng(2)).render(np.eye(3), np.zeros(3), s)
    assert np.array_equal(a1, a2) and not np.array_equal(a1, b)
    d = a1.astype(float) - clean
    assert d.std() == pytest.approx(5.0, rel=0.1) and abs(d.mean()) < 0.2
    with pytest.raises(ValueError, match="Generator"):
        Renderer(cal, 2.0)


def test_folded_noise_is_the_clean_frame_plus_the_noise_field():
    """Without blur the renderer takes noisy sky/ground from its bank and noises only the
    sphere boxes; every pixel must equal the clean frame plus the frame's noise field
    (saturating), with overlapping, horizon-crossing and edge-cut spheres."""
    import copy

    cal = Calibration.from_file(DEFAULT_CAL)
    clean_r = Renderer(cal)
    noisy_r = Renderer(cal, 4.0, rng=np.random.default_rng(9))
    g = np.random.default_rng(3)
    for n_frame in range(25):
        R_CL = R_CL_from_euler(*g.uniform([-0.6, -0.4, -3.1], [0.6, 0.4, 3.1]))
        spheres = [
            Sphere(
                f"s{j}",
                R_CL.T @ np.array([g.uniform(20, 300), g.uniform(-150, 150), g.uniform(-110, 110)]),
                g.uniform(2.0, 30.0),
                RED if j % 2 else (200, 60, 40),
            )
            for j in range(int(g.integers(0, 6)))
        ]
        rng_next = copy.deepcopy(noisy_r.rng)  # the draw render() is about to make
        steps = NOISE_MARGIN_PX // NOISE_ALIGN_PX  # windows start on the 16-px band grid
        k, sy, sx = (int(v) for v in rng_next.integers(0, (NOISE_BANK, steps, steps)))
        oy, ox = sy * NOISE_ALIGN_PX, sx * NOISE_ALIGN_PX
        pos, neg = noisy_r._noise[k]
        clean, _ = clean_r.render(R_CL, np.zeros(3), spheres)
        want = cv2.subtract(
            cv2.add(clean, pos[oy : oy + 480, ox : ox + 640]), neg[oy : oy + 480, ox : ox + 640]
        )
        got, _ = noisy_r.render(R_CL, np.zeros(3), spheres)
        bad = np.argwhere(np.any(got != want, axis=-1))
        assert len(bad) == 0, f"frame {n_frame}: {len(bad)} pixels differ, first at (v, u) {bad[0]}"


def test_blur_softens_edges():
    cal = Calibration.from_file(DEFAULT_CAL)
    s = [Sphere("s", np.array([60.0, 0.0, 0.0]), 3.0, RED)]
    sharp, _ = Renderer(cal).render(np.eye(3), np.zeros(3), s)
    soft, _ = Renderer(cal, blur_px=2.0).render(np.eye(3), np.zeros(3), s)

    def ramp(img):  # pixels along the centre row in transition between sky and red
        r = img[225, 300:400, 2].astype(int) - img[225, 300:400, 0]  # sky behind
        return int(np.sum((r > -60) & (r < 100)))

    assert ramp(soft) >= ramp(sharp) + 3


# --- SimCamera and the render tool ------------------------------------------------------------


def test_simcamera_pose_mount_and_time(tmp_path):
    sc = load_scenario("paper")
    cam = SimCamera(sc, np.random.default_rng(0))
    st = sc.start
    tr = VehicleTruth(
        12.3456789, st.position_ned_m, st.velocity_ned_m_s, np.zeros(3),
        euler_to_quat(0.0, 0.0, 0.0), np.zeros(3),
    )  # fmt: skip
    fr = cam.render(tr)
    assert fr.time_usec == 12_345_679
    o1 = fr.obstacle_truth()[0]
    f, cx, cy = 554.25625842204079, 319.5, 239.5
    assert (o1.u_px, o1.v_px) == pytest.approx((cx + f * 50 / 400, cy + f * -20 / 400), abs=1e-6)
    # yawed 90 deg right the obstacles ahead leave the view
    tr_yaw = VehicleTruth(
        0.0, st.position_ned_m, st.velocity_ned_m_s, np.zeros(3),
        euler_to_quat(0.0, 0.0, math.pi / 2), np.zeros(3),
    )  # fmt: skip
    assert not any(t.drawn for t in cam.render(tr_yaw).truth)
    # a camera mounted pitched -90 deg looks straight down at the ground
    R_BC = mount_R_BC(type(sc.camera)(sc.camera.calibration, (0.0, -90.0, 0.0), 30, 0, 0, 90))
    assert R_BC @ np.array([1.0, 0, 0]) == pytest.approx([0, 0, 1.0], abs=1e-12)


def test_render_cli_writes_frames_and_truth(tmp_path):
    from sim.camera.render_cli import main

    out = tmp_path / "r"
    assert main(["paper", "--at", "0", "3.5", "--out", str(out)]) == 0
    doc = json.loads((out / "truth.json").read_text())
    assert [f["time_s"] for f in doc["frames"]] == [0.0, 3.5]
    sc = load_scenario("paper")
    for fr in doc["frames"]:
        img = cv2.imread(str(out / fr["image"]))
        assert img.shape == (480, 640, 3)
        p = np.array(fr["vehicle"]["position_ned_m"])
        assert p == pytest.approx(
            sc.start.position_ned_m + sc.start.velocity_ned_m_s * fr["time_s"]
        )
        o = fr["spheres"][0]
        assert o["name"] == "obstacle1" and o["drawn"] and o["kind"] == "obstacle"
        u, v = round(o["u_px"]), round(o["v_px"])
        assert img[v, u, 2] > 2 * img[v, u, 0]  # red at the truth centre
    assert main(["no-such-scenario", "--at", "1", "--out", str(out)]) == 2
    assert main(["paper", "--at", "-1", "--out", str(out)]) == 2


def test_flown_poses_follow_the_recorded_truth(tmp_path):
    """``bench render --ranges flown`` poses the camera at recorded truth rows, spread evenly
    in time; attitude comes back as the quaternion of the logged Euler angles."""
    from mavlink_bridge.rotations import euler_to_quat
    from sim.bench.render import flown_poses

    rows = [
        "t_s,pos_n_m,pos_e_m,pos_d_m,vel_n_m_s,vel_e_m_s,vel_d_m_s,roll_rad,pitch_rad,yaw_rad,mode"
    ]
    for k in range(121):  # 1 s at 120 Hz, turning and climbing
        t = k / 120
        rows.append(
            f"{t},{15 * t},{2 * t * t},{-30 - t},15,{4 * t},-1,0.1,{-0.05 * t},{0.3 * t},OFFBOARD"
        )
    path = tmp_path / "truth.csv"
    path.write_text("\n".join(rows) + "\n")
    poses = flown_poses(path, 5)
    assert [p.time_s for p in poses] == pytest.approx([0, 0.25, 0.5, 0.75, 1.0], abs=1e-12)
    last = poses[-1]
    assert np.allclose(last.position_ned_m, [15, 2, -31]), last.position_ned_m
    assert np.allclose(last.velocity_ned_m_s, [15, 4, -1]), last.velocity_ned_m_s
    assert np.allclose(last.q_LB, euler_to_quat(0.1, -0.05, 0.3)), last.q_LB
    (tmp_path / "empty.csv").write_text(rows[0] + "\n")
    with pytest.raises(ValueError, match="no flight"):
        flown_poses(tmp_path / "empty.csv", 5)


def test_a_sphere_smaller_than_a_pixel_renders_and_is_drawn(renderer):
    """A sphere far enough to cover part of one pixel: its silhouette box is 1x1, which
    OpenCV took for a scalar (cv2.multiply of a 1x1 array by 2.0 is 4x1) and the
    simulator died mid-flight (a turned random layout). 1 in 12 of these draws crashed."""
    rng = np.random.default_rng(0)
    drawn = 0
    for _ in range(300):
        d, rad = rng.uniform(200.0, 3000.0), rng.uniform(0.005, 0.05)
        az, el = rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)
        c = d * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        img, (tr,) = renderer.render(np.eye(3), np.zeros(3), [Sphere("s", c, rad, RED)])
        assert img.shape == (renderer.cal.height_px, renderer.cal.width_px, 3)
        drawn += bool(tr.drawn)
    assert drawn > 0, "none of the sub-pixel spheres was drawn"
