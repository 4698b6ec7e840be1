"""Red-sphere detector on images drawn here with OpenCV (no simulator involved)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from visavoid.vision.detector import Detection, RedSphereDetector

SKY = (228, 190, 150)
GROUND = (70, 110, 100)
SHIFT = 4  # cv2 drawing with 1/16-pixel precision


def background(w=640, h=480, horizon=240) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:horizon] = SKY
    img[horizon:] = GROUND
    return img


def disk(img, u, v, r, color=(30, 30, 220)):
    """Anti-aliased filled disk centred at (u, v) px (pixel (i, j) has its centre at (j, i))."""
    s = 1 << SHIFT
    cv2.circle(img, (round(u * s), round(v * s)), round(r * s), color, -1, cv2.LINE_AA, SHIFT)
    return img


def noisy(img, sigma, seed):
    n = np.random.default_rng(seed).normal(0, sigma, img.shape)
    return np.clip(img + n, 0, 255).astype(np.uint8)


def test_red_at_both_ends_of_the_hue_circle():
    img = background()
    colors = [(30, 30, 220), (70, 20, 210), (20, 70, 210)]  # hue ~0, ~172 (wrap), ~8
    hues = [cv2.cvtColor(np.uint8([[c]]), cv2.COLOR_BGR2HSV)[0, 0, 0] for c in colors]
    assert hues[1] > 165 and hues[2] < 10
    centres = [(150.3, 120.7), (400.6, 300.2), (520.1, 100.9)]
    for (u, v), c in zip(centres, colors, strict=True):
        disk(img, u, v, 12, c)
    dets = RedSphereDetector().detect(noisy(img, 3, 0))
    assert len(dets) == 3
    for u, v in centres:
        d = min(dets, key=lambda d: math.hypot(d.u_px - u, d.v_px - v))
        assert math.hypot(d.u_px - u, d.v_px - v) < 0.15
        assert d.method == "pixel_centroid" and not d.edge_cut and not d.merged
        # OpenCV's anti-aliased disk is about half a pixel wider than its radius
        assert d.area_px == pytest.approx(math.pi * 12.5**2, rel=0.03)
        assert 0.05 < d.sigma_px < 1.0


def test_distractors_sky_ground_and_noise_give_no_detections():
    det = RedSphereDetector()
    for seed in range(4):
        img = background(horizon=200 + 20 * seed)
        for i, c in enumerate([(40, 180, 40), (200, 80, 30), (30, 210, 230), (235, 235, 235),
                               (20, 20, 20), (0, 140, 255)]):  # fmt: skip
            disk(img, 60 + 100 * i, 100 + 50 * seed, 20, c)
        assert det.detect(noisy(img, 10, seed)) == []
    assert det.stats.detections == 0


def test_size_limits():
    det = RedSphereDetector()
    img = background()
    img[100:102, 100:102] = (30, 30, 220)  # 4 px but not a sphere's worth after rejection?
    img[300, 300] = (30, 30, 220)  # single pixel
    disk(img, 500.2, 100.4, 1.5)  # 3 px across: kept
    dets = det.detect(img)
    assert len(dets) == 2 and det.stats.rejected_small == 1
    d = min(dets, key=lambda d: abs(d.u_px - 500.2))
    assert math.hypot(d.u_px - 500.2, d.v_px - 100.4) < 0.3
    full = np.full((480, 640, 3), (25, 25, 200), np.uint8)  # camera inside a sphere
    assert det.detect(full) == [] and det.stats.rejected_large == 1


def test_elongated_blob_rejected_by_shape():
    det = RedSphereDetector()
    img = background()
    cv2.rectangle(img, (100, 100), (180, 108), (30, 30, 220), -1)
    cv2.ellipse(img, (400, 300), (40, 12), 30, 0, 360, (30, 30, 220), -1, cv2.LINE_AA)
    assert det.detect(img) == []
    assert det.stats.rejected_shape == 2


def test_edge_cut_sphere_centre_from_the_free_boundary():
    det = RedSphereDetector()
    for u, v, r in [(633.0, 200.3, 20.0), (10.4, 470.0, 25.0), (300.2, -6.0, 18.0)]:
        img = disk(background(), u, v, r)
        (d,) = det.detect(noisy(img, 3, 1))
        assert d.edge_cut and d.method == "circle_fit"
        assert math.hypot(d.u_px - u, d.v_px - v) < 3 * d.sigma_px + 0.2
        # the plain centroid is pulled inwards
        assert math.hypot(d.centroid_u_px - u, d.centroid_v_px - v) > 2.0


def test_touching_spheres_are_split_and_each_fitted():
    det = RedSphereDetector()
    img = background()
    a, b = (300.0, 200.0, 20.0), (339.5, 203.0, 20.0)  # overlapping by half a pixel
    for u, v, r in (a, b):
        disk(img, u, v, r)
    dets = det.detect(noisy(img, 2, 3))
    assert len(dets) == 2 and all(d.merged for d in dets) and det.stats.merged_split == 1
    for u, v, _ in (a, b):
        d = min(dets, key=lambda d: math.hypot(d.u_px - u, d.v_px - v))
        assert math.hypot(d.u_px - u, d.v_px - v) < 0.6


def test_bad_input_is_rejected_with_a_clear_error():
    det = RedSphereDetector()
    with pytest.raises(ValueError, match="uint8 BGR"):
        det.detect(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="uint8 BGR"):
        det.detect(np.zeros((10, 10, 3), np.float32))


def test_camera_size_mismatch_named():
    from visavoid.core.camera import CameraModel

    det = RedSphereDetector(CameraModel.from_hfov(320, 240, 60.0))
    with pytest.raises(ValueError, match=r"640x480.*320x240"):
        det.detect(background())


def test_detection_json_and_cli(tmp_path, capsys):
    from visavoid.vision.detect_cli import main

    img = disk(background(), 200.25, 150.75, 10)
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), img)
    (tmp_path / "bad.png").write_bytes(b"nope")
    rc = main([str(p), str(tmp_path / "bad.png"), "--json", "--no-camera"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 1 and len(lines) == 2
    doc = json.loads(lines[0])
    assert doc["image"] == str(p) and len(doc["detections"]) == 1
    d = doc["detections"][0]
    assert {"u_px", "v_px", "area_px", "sigma_px", "bbox"} <= set(d)
    assert (d["u_px"], d["v_px"]) == pytest.approx((200.25, 150.75), abs=0.15)
    assert json.loads(lines[1])["error"] == "cannot read image"
    assert isinstance(Detection(**{**_fields(d)}), Detection)
    # default: a 60 deg pinhole for the image size, so the projection-centre estimate
    assert main([str(p)]) == 0
    d = json.loads(capsys.readouterr().out)["detections"][0]
    assert d["method"] == "ray_centroid" and d["angular_radius_rad"] > 0


def _fields(d: dict) -> dict:
    out = dict(d)
    out["bbox"] = tuple(d["bbox"])
    out["angular_radius_rad"] = (
        math.nan if d["angular_radius_rad"] is None else d["angular_radius_rad"]
    )
    return out


def test_red_mask_is_both_ends_of_the_hue_circle():
    """The one-interval test on R/B-swapped HSV is the two-interval red test (up to the
    rounding of hue at the interval ends), and the half-size prefilter loses nothing."""
    rng = np.random.default_rng(0)
    det = RedSphereDetector()
    img = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    two = cv2.bitwise_or(
        cv2.inRange(hsv, (0, 90, 50), (10, 255, 255)),
        cv2.inRange(hsv, (165, 90, 50), (180, 255, 255)),
    )
    one = cv2.inRange(cv2.cvtColor(img, cv2.COLOR_RGB2HSV), (110, 90, 50), (135, 255, 255))
    diff = two != one
    assert diff.mean() < 1e-3 and set(np.unique(hsv[..., 0][diff])) <= {10, 11, 164, 165}
    # the prefilter: frames of small and large red disks of many shades, sky and ground
    for seed in range(5):
        r = np.random.default_rng(seed)
        img = background(horizon=int(r.integers(100, 380)))
        for _ in range(12):
            col = (int(r.integers(0, 90)), int(r.integers(0, 90)), int(r.integers(120, 256)))
            disk(img, r.uniform(0, 640), r.uniform(0, 480), r.uniform(1.2, 25), col)
        img = noisy(img, 4, seed)
        full = cv2.inRange(cv2.cvtColor(img, cv2.COLOR_RGB2HSV), (110, 90, 50), (135, 255, 255))
        assert np.array_equal(det.mask(img), full)


@pytest.mark.parametrize("with_camera", [False, True])
def test_degenerate_edge_fit_drops_the_blob_instead_of_raising(with_camera):
    """A red band across the whole top of the frame: its only free boundary is one straight
    row, which fixes no circle (the Kasa fit's normal matrix is singular). It used to raise
    numpy.linalg.LinAlgError('Singular matrix'); now the blob is dropped and counted."""
    from visavoid.core.camera import CameraModel

    cam = CameraModel.from_hfov(640, 480, 60.0) if with_camera else None
    det = RedSphereDetector(cam)
    img = background()
    img[0:30, :] = (30, 30, 220)
    disk(img, 320.3, 300.6, 15.0)  # a sphere in the same frame is still reported
    dets = det.detect(noisy(img, 2, 5))
    assert len(dets) == 1 and math.hypot(dets[0].u_px - 320.3, dets[0].v_px - 300.6) < 0.5
    assert det.stats.rejected_edge == 1
    # the fit itself, on exactly collinear boundary points, says "no fit"
    row = np.stack([np.arange(5.0, 200.0), np.full(195, 29.0)], axis=1)
    assert det._fit_points(row) is None


def test_a_speck_on_a_large_spheres_rim_keeps_the_frame_at_half_scale():
    """MultiScaleDetector: a candidate too small for the half-scale path sends the frame to
    the full decode, unless it lies within RIM_PX of a large candidate's box (a speck at
    the sphere's edge, too small for either path to measure). The speck is a 2x2 block of
    red: one half-scale pixel."""
    from visavoid.vision.detector import RIM_PX, MultiScaleDetector
    from visavoid.vision.frames import JpegImage

    big_u, big_v, big_r = 300.0, 200.0, 30.0

    def frame(speck_at: tuple[int, int]) -> JpegImage:
        img = disk(background(), big_u, big_v, big_r)
        x, y = speck_at
        img[y : y + 2, x : x + 2] = (30, 30, 220)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        return JpegImage(buf.tobytes(), 640, 480)

    # on the rim: 2 half px left of the big candidate's box; far: a separate red dot
    rim = (int(big_u - big_r) - 2 * 2 - 2, int(big_v))
    far = (500, 100)
    for speck, path in ((rim, "half"), (far, "full")):
        msd = MultiScaleDetector()
        half = frame(speck).half_bgr()
        rects = msd.full.loose_candidates(half)
        assert sorted(min(w, h) for *_, w, h in rects)[0] < msd.min_half_side_px, rects
        dets = msd.detect(frame(speck))
        taken = "half" if msd.frames_half else "full"
        assert taken == path, f"speck at {speck} (RIM_PX {RIM_PX}): {rects} took {taken}"
        big = [d for d in dets if math.hypot(d.u_px - big_u, d.v_px - big_v) < 1.0]
        assert len(big) == 1, f"speck at {speck}: {dets}"
