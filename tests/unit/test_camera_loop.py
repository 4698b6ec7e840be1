"""Renderer (sim) and detector (visavoid) together: the camera in the loop.

The two sides share only the calibration file and the camera-frame convention; the renderer
has its own optics, the detector uses visavoid.core.camera.CameraModel. So these tests catch a
convention error on either side.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim.bench.render import random_layout
from sim.camera.render import Calibration, Renderer, Sphere
from visavoid.core.camera import CameraModel
from visavoid.vision.detector import DetectorConfig, RedSphereDetector

DEFAULT_CAL = Path(__file__).parents[2] / "sim" / "data" / "cameras" / "default_640x480.yaml"


def _write_distorted(path: Path) -> Path:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[560.0, 0, 322.3], [0, 558.0, 236.8], [0, 0, 1.0]]))
    fs.write("distortion_coefficients", np.array([[-0.28, 0.09, 0.0012, -0.0008, -0.012]]))
    fs.release()
    return path


@pytest.fixture(scope="module", params=["pinhole", "distorted"])
def setup(request, tmp_path_factory):
    """(calibration path, renderer with noise, detector with the camera model, seed for
    layouts)."""
    if request.param == "pinhole":
        path = DEFAULT_CAL
    else:
        path = _write_distorted(tmp_path_factory.mktemp("cal") / "distorted.yaml")
    seed = 11 if request.param == "pinhole" else 12
    r = Renderer(Calibration.from_file(path), noise_px=4.0, rng=np.random.default_rng(seed + 100))
    det = RedSphereDetector(CameraModel.from_file(path))
    return path, r, det, seed


def _match(dets, truths):
    """Greedy nearest match of detections to drawn truths -> list of (truth, det, err_px)."""
    pairs = sorted(
        (math.hypot(d.u_px - t.u_px, d.v_px - t.v_px), i, j)
        for i, t in enumerate(truths)
        for j, d in enumerate(dets)
    )
    used_t, used_d, out = set(), set(), []
    for e, i, j in pairs:
        if i in used_t or j in used_d:
            continue
        used_t.add(i)
        used_d.add(j)
        out.append((truths[i], dets[j], e))
    return out


def _check_one_each(k, dets, truth, image_px=640 * 480):
    """Every drawn, uncut obstacle detected exactly once; every detection is an obstacle (a
    sliver of a sphere cut by the border may go undetected; distractors never are). A sphere
    covering more than ``max_area_frac`` of the image is rejected by design (as when the
    camera is inside one), so it need not be found, but it must not be found elsewhere."""
    drawn = [t for t in truth if t.kind == "obstacle" and t.drawn]
    too_big = DetectorConfig().max_area_frac * image_px
    required = [t for t in drawn if not t.edge_cut and t.coverage_px <= too_big]
    m = _match(dets, drawn)
    assert len(m) == len(dets), f"layout {k}: more detections than spheres"
    for t, d, e in m:
        assert e < max(3.0, 3 * d.sigma_px), f"layout {k}: detection {d} is not at {t}"
    matched = {id(t) for t, _, _ in m}
    missed = [t for t in required if id(t) not in matched]
    assert not missed, f"layout {k}: missed {missed}; got {dets}"
    return m


def test_accuracy_over_random_layouts(setup):
    """Median <= 0.5 px, p95 <= 2 px for spheres >= 3 px across, sensor noise 4 DN, sky and
    ground behind them, ranges from a 20 ft sphere at 21 ft to one 3 px across; each sphere
    detected once and nothing else; the silhouette centroid's outward bias removed."""
    path, r, det, seed = setup
    rng = np.random.default_rng(seed)  # the layouts' own: renderer noise draws do not move them
    kind = "pinhole" if path == DEFAULT_CAL else "distorted"
    f = float(r.cal.camera_matrix[0, 0])
    errs, cerrs, offaxis, diam, backgrounds = [], [], [], [], set()
    for k in range(160):
        kw = [{"range_m": (21 * 0.3048, 1000 * 0.3048)}, {"diameter_px": (3.0, 14.0)}][k % 2]
        R_CL, spheres = random_layout(rng, r, int(rng.integers(1, 6)), n_distractors=1, **kw)
        img, truth = r.render(R_CL, np.zeros(3), spheres)
        dets = det.detect(img)
        m = _check_one_each(k, dets, truth)
        for t, d, e in m:
            if t.edge_cut or 2 * t.angular_radius_rad * f < 3.0:
                continue
            errs.append(e)
            cerrs.append(math.hypot(d.centroid_u_px - t.u_px, d.centroid_v_px - t.v_px))
            offaxis.append(math.degrees(math.acos(t.p_C_m[0] / t.range_m)))
            diam.append(2 * t.angular_radius_rad * f)
            # which background is behind the sphere's centre
            backgrounds.add(bool((R_CL.T @ (t.p_C_m / t.range_m))[2] > 0))
    errs, cerrs, offaxis, diam = map(np.array, (errs, cerrs, offaxis, diam))
    assert len(errs) > 150 and backgrounds == {True, False}
    assert diam.min() < 4 and diam.max() > 150
    assert np.median(errs) <= 0.5 and np.percentile(errs, 95) <= 2.0
    # the bias the estimator removes: big spheres far off axis. (With this barrel
    # distortion the lens happens to cancel most of the perspective bias of the centroid.)
    big_off = (offaxis > 15) & (diam > 40)
    assert big_off.sum() >= 5
    assert np.median(errs[big_off]) <= 0.5
    if kind == "pinhole":
        assert np.median(cerrs[big_off]) > 0.8
        assert np.median(errs[big_off]) < 0.25 * np.median(cerrs[big_off])


def test_edge_cut_spheres_fitted(setup):
    """A sphere cut by the image border: its centre is fitted to the free boundary (the plain
    centroid would be pulled inwards); slivers too short to fit are dropped, not guessed."""
    _, r, det, _ = setup
    errs, cents, dropped = [], [], 0
    for az in np.linspace(0.50, 0.58, 12):  # centre inside to well outside the right edge
        c = 40.0 * np.array([math.cos(az), math.sin(az), 0.05])
        img, (t,) = r.render(np.eye(3), np.zeros(3), [Sphere("e", c, 1.2, (30, 30, 220))])
        dets = det.detect(img)
        if not t.drawn:
            assert dets == []
            continue
        if not t.edge_cut:
            assert len(dets) == 1
            continue
        if not dets:
            dropped += 1
            continue
        (d,) = dets  # (a faint fringe on the border may leave the blob itself uncut)
        assert d.edge_cut == (d.method == "cap_fit")
        errs.append(math.hypot(d.u_px - t.u_px, d.v_px - t.v_px))
        assert errs[-1] < max(3 * d.sigma_px, 0.5), (az, errs[-1], d.sigma_px)
        cents.append(math.hypot(d.centroid_u_px - t.u_px, d.centroid_v_px - t.v_px))
    assert len(errs) >= 5 and np.median(errs) < 0.5
    assert max(cents) > 3.0  # what the plain centroid would have reported
    assert dropped >= 1 and det.stats.rejected_edge >= dropped


def test_bearing_recovered_within_stated_noise(setup):
    """Render a sphere at a known position in F_C; the detector's pixel, undistorted by the
    companion's CameraModel, gives the bearing back within its own stated sigma."""
    path, r, det, _ = setup
    cam = CameraModel.from_file(path)
    for p_C in ([60.0, 0.0, 0.0], [50.0, 12.0, -9.0], [80.0, -30.0, 17.0], [40.0, 9.0, 11.0]):
        p_C = np.array(p_C)
        img, _ = r.render(np.eye(3), np.zeros(3), [Sphere("s", p_C, 1.5, (30, 30, 220))])
        (d,) = det.detect(img)
        xy = cam.undistort(np.array([[d.u_px, d.v_px]]))[0]
        b = np.array([1.0, xy[0], xy[1]])
        b /= np.linalg.norm(b)
        ang = math.acos(min(1.0, float(b @ p_C) / np.linalg.norm(p_C)))
        assert ang * cam.fx < 3 * d.sigma_px, (p_C, ang * cam.fx, d.sigma_px)
        assert d.angular_radius_rad == pytest.approx(math.asin(1.5 / np.linalg.norm(p_C)), rel=0.03)


def test_sim_camera_over_the_stream_to_the_detector():
    """SimCamera -> FrameSender -> UDP loopback -> SimStreamSource -> detector."""
    from sim.camera.in_loop import FrameSender, SimCamera
    from sim.camera.render_cli import straight_line_truth
    from sim.scenarios.scenario import load_scenario
    from visavoid.vision.frames import SimStreamSource

    sc = load_scenario("paper")
    cam = SimCamera(sc, np.random.default_rng(3))
    det = RedSphereDetector(CameraModel.from_file(sc.camera.calibration))
    src = SimStreamSource(("127.0.0.1", 0))
    tx = FrameSender(src.address)
    errs = []
    try:
        for seq, t in enumerate(np.arange(0.0, 12.0, 1.5)):
            fr = cam.render(straight_line_truth(sc, float(t)))
            tx.send(seq, fr.time_usec, fr.image_bgr, sc.camera.jpeg_quality)
            got = src.read(2.0)
            assert got is not None and (got.seq, got.time_usec) == (seq, fr.time_usec)
            m = _check_one_each(seq, det.detect(got.image_bgr), fr.truth)
            errs += [e for t, _, e in m if not t.edge_cut]
    finally:
        tx.close()
        src.close()
    assert len(errs) >= 10 and np.median(errs) < 0.5 and max(errs) < 2.0


def test_multiscale_detector_on_jpeg_frames(setup):
    """What the companion runs on the sim stream: the JPEG to MultiScaleDetector. Frames
    whose candidates are all >= 16 px across are measured on the half-scale decode (scale 2)
    and still meet the accuracy targets with errors within 3 sigma; frames with a smaller
    one take the full-resolution path and give exactly RedSphereDetector's detections."""
    import cv2

    from visavoid.vision.detector import MultiScaleDetector
    from visavoid.vision.frames import JpegImage, decode_image

    path, _, det, _ = setup
    # its own layouts and noise, whatever ran before it
    rng = np.random.default_rng(21)
    r = Renderer(Calibration.from_file(path), noise_px=4.0, rng=np.random.default_rng(22))
    msd = MultiScaleDetector(CameraModel.from_file(path))
    f = float(r.cal.camera_matrix[0, 0])
    errs, z = [], []
    for k in range(100):
        kw = [{"range_m": (60 * 0.3048, 1000 * 0.3048)}, {"diameter_px": (3.0, 14.0)}][k % 2]
        R_CL, spheres = random_layout(rng, r, int(rng.integers(1, 4)), n_distractors=1, **kw)
        img, truth = r.render(R_CL, np.zeros(3), spheres)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        half0, full0 = msd.frames_half, msd.frames_full
        dets = msd.detect(JpegImage(buf.tobytes(), 640, 480))
        if msd.frames_full > full0:
            ref = det.detect(decode_image(buf.tobytes(), 1))
            key = lambda d: (d.u_px, d.v_px)  # noqa: E731  (detections come in any order)
            got = [d.to_json() for d in sorted(dets, key=key)]
            assert got == [d.to_json() for d in sorted(ref, key=key)], f"layout {k}"
            continue
        assert msd.frames_half == half0 + 1
        assert all(d.scale == 2 for d in dets), f"layout {k}: {dets}"
        for t, d, e in _check_one_each(k, dets, truth):
            if t.edge_cut:
                continue
            # candidates >= 16 px across (loose thresholds: a little wider than the sphere)
            assert 2 * t.angular_radius_rad * f >= 8.0, f"layout {k}: a small sphere at half scale"
            errs.append(e)
            z.append(e / d.sigma_px)
    assert msd.frames_half >= 20 and msd.frames_full >= 20, (msd.frames_half, msd.frames_full)
    errs, z = np.array(errs), np.array(z)
    assert len(errs) >= 30
    assert np.median(errs) <= 0.5 and np.percentile(errs, 95) <= 2.0, (np.median(errs), errs.max())
    assert np.mean(z < 3.0) >= 0.97, f"half-scale errors beyond 3 sigma: {np.sort(z)[-5:]}"
    # far below the targets (measured: medians 0.01-0.04 px): a quarter-pixel slip in the
    # half-to-full pixel mapping (u = 2u' + 0.5) would show here
    assert np.median(errs) < 0.15, np.median(errs)
