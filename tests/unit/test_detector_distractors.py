"""The detector against the ``distractors`` preset: red boxes on the ground are not spheres.

Frames are the simulator's own (the paper scenario's camera and noise, JPEG q90 as the
stream sends them, measured by :class:`MultiScaleDetector` as the companion does): the
boxes' detections are mostly rejected by shape, and the spheres' detections are the same
with the boxes' test on or off, on the paper frames and on spheres only 3-14 px across.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from sim.bench.render import random_layout
from sim.camera.in_loop import SimCamera
from sim.camera.render import Calibration, Renderer
from sim.camera.render_cli import straight_line_truth
from sim.scenarios.scenario import DATA_DIR, load_scenario
from visavoid.core.camera import CameraModel
from visavoid.vision.detector import DetectorConfig, MultiScaleDetector
from visavoid.vision.frames import JpegImage

#: the small-blob shape test switched off (the detector before it)
NO_SMALL_TEST = dataclasses.replace(DetectorConfig(), small_elongation_k=math.inf)


def _jpeg(img: np.ndarray) -> JpegImage:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return JpegImage(buf.tobytes(), img.shape[1], img.shape[0])


def _near(d, truths, px: float = 10.0) -> bool:
    return any(
        t.kind == "obstacle" and t.drawn and math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) < px
        for t in truths
    )


def _key(d) -> tuple:
    return (round(d.u_px, 6), round(d.v_px, 6), round(d.sigma_px, 6), d.method, d.scale)


def test_red_boxes_on_the_ground_are_rejected_and_the_spheres_kept():
    """Paper start line, 0-25 s, with the distractors preset's 6 boxes: without the
    small-blob test most boxes in view are reported as spheres (measured: 890 of 1080
    sightings); with it under 40% of those are left (268: the smallest boxes, a few px
    across, are as round as a sphere that size), and every sphere detection is unchanged."""
    sc = load_scenario("paper", ("distractors",))
    cam = SimCamera(sc, np.random.default_rng(3))
    model = CameraModel.from_file(sc.camera.calibration)
    new, old = MultiScaleDetector(model), MultiScaleDetector(model, NO_SMALL_TEST)
    boxes_seen = boxes_new = boxes_old = spheres = 0
    for i in range(300):
        tr = straight_line_truth(sc, 25.0 * i / 300)
        fr = cam.render(tr)
        boxes_seen += cam.boxes.draw(fr.image_bgr.copy(), cam.R_CL(tr), tr.position_ned_m,
                                     cam.calibration)  # fmt: skip
        got_new, got_old = (det.detect(_jpeg(fr.image_bgr)) for det in (new, old))
        s_new = sorted(_key(d) for d in got_new if _near(d, fr.truth))
        s_old = sorted(_key(d) for d in got_old if _near(d, fr.truth))
        assert s_new == s_old, f"frame {i}: sphere detections changed"
        spheres += len(s_new)
        boxes_new += sum(not _near(d, fr.truth) for d in got_new)
        boxes_old += sum(not _near(d, fr.truth) for d in got_old)
    assert spheres > 300 and boxes_seen > 600, (spheres, boxes_seen)
    assert boxes_old > 0.6 * boxes_seen, (boxes_old, boxes_seen)  # what the test is for
    assert boxes_new < 0.4 * boxes_old, (boxes_new, boxes_old)


@pytest.mark.parametrize("noise_px", [2.0, 4.0])
def test_small_spheres_pass_the_small_blob_test(noise_px):
    """Spheres 3-14 px across (the bench's ``far`` layouts, JPEG q90): the same detections
    with the small-blob test on or off."""
    cal = Calibration.from_file(DATA_DIR / "cameras" / "default_640x480.yaml")
    model = CameraModel.from_file(DATA_DIR / "cameras" / "default_640x480.yaml")
    r = Renderer(cal, noise_px=noise_px, rng=np.random.default_rng(11))
    rng = np.random.default_rng(12)
    new, old = MultiScaleDetector(model), MultiScaleDetector(model, NO_SMALL_TEST)
    n = 0
    for _ in range(120):
        R_CL, spheres = random_layout(rng, r, int(rng.integers(1, 6)), diameter_px=(3.0, 14.0))
        img, _ = r.render(R_CL, np.zeros(3), spheres)
        frame = img.copy()
        a, b = new.detect(_jpeg(frame)), old.detect(_jpeg(frame))
        assert sorted(map(_key, a)) == sorted(map(_key, b))
        n += len(a)
    assert n > 250
    assert new.full.stats.rejected_shape == old.full.stats.rejected_shape
