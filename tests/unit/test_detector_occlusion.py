"""The detector on a near sphere partly hiding a farther one (issue 16's occlusion case).

Frames are the simulator's renderer (default camera, noise 2 DN, JPEG q90 as the stream
sends them, measured by :class:`MultiScaleDetector` as the companion does). The far
sphere's centre lies inside or near the near one's disc, 30-80 % of its disc hidden, so
the union blob is not round and does not split at its distance-transform peaks: before
``occlusion_split`` such blobs were dropped whole (random layout 122 of seed 16 saw
nothing of a sphere 118 m ahead for 6.5 s and passed it at 73 ft).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from sim.camera.render import Calibration, Renderer, Sphere
from sim.flights.fault_inject import DistractorBoxes
from sim.scenarios.scenario import DATA_DIR
from visavoid.core.camera import CameraModel
from visavoid.vision import detector, fit
from visavoid.vision.detector import DetectorConfig, MultiScaleDetector, RedSphereDetector
from visavoid.vision.frames import JpegImage

CAL_FILE = DATA_DIR / "cameras" / "default_640x480.yaml"
RED = (30, 30, 200)
#: a detection this far (px) from both true centres is a wrong measurement (the missions'
#: measurement sigma is 2 px)
WRONG_PX = 1.5
NO_OCCLUSION_SPLIT = dataclasses.replace(DetectorConfig(), occlusion_split=False)


def _jpeg(img: np.ndarray) -> JpegImage:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return JpegImage(buf.tobytes(), img.shape[1], img.shape[0])


def _ned(rng_m: float, az: float, el: float) -> np.ndarray:
    """The NED point (m) at range rng_m, azimuth az and elevation el (rad) from the camera at
    the origin looking north (F_C = F_L, R_CL = I)."""
    return rng_m * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                             -math.sin(el)])  # fmt: skip


def _hidden_fraction(d: float, r_near: float, r_far: float) -> float:
    """Fraction of a disc of radius r_far hidden by one of r_near, centres d apart (px)."""
    if d >= r_near + r_far:
        return 0.0
    if d <= r_near - r_far:
        return 1.0
    a = r_far**2 * math.acos((d * d + r_far**2 - r_near**2) / (2 * d * r_far))
    b = r_near**2 * math.acos((d * d + r_near**2 - r_far**2) / (2 * d * r_near))
    c = 0.5 * math.sqrt((-d + r_far + r_near) * (d + r_far - r_near) * (d - r_far + r_near)
                        * (d + r_far + r_near))  # fmt: skip
    return (a + b - c) / (math.pi * r_far**2)


def _pairs(n: int, rng: np.random.Generator):
    """n scenes (camera at the origin looking north)
    of a near and a far sphere, 30-80 % of the far disc hidden: (spheres, hidden)."""
    f = 554.0  # px per rad near the axis (60 deg across 640 px)
    out = []
    while len(out) < n:
        r_near, r_far = rng.uniform(4.0, 9.0), rng.uniform(4.0, 9.0)
        rng_near = rng.uniform(60.0, 150.0)
        rng_far = rng_near * rng.uniform(1.3, 2.5)
        az, el = rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2)
        a_near, a_far = r_near / rng_near, r_far / rng_far
        off = rng.uniform(0.0, a_near + a_far)  # angle between the centres (rad)
        hid = _hidden_fraction(f * off, f * a_near, f * a_far)
        if not 0.3 <= hid <= 0.8:
            continue
        th = rng.uniform(0.0, 2.0 * math.pi)

        near = Sphere("near", _ned(rng_near, az, el), r_near, RED)
        far = Sphere("far", _ned(rng_far, az + off * math.cos(th), el + off * math.sin(th)),
                     r_far, RED)  # fmt: skip
        out.append(([near, far], hid))
    return out


def _wrong_and_near(dets, t_near, t_far) -> tuple[int, bool]:
    """(detections more than WRONG_PX from both true centres, whether one is within 1 px
    of the near sphere's)."""
    near = [math.hypot(d.u_px - t_near.u_px, d.v_px - t_near.v_px) for d in dets]
    far = [math.hypot(d.u_px - t_far.u_px, d.v_px - t_far.v_px) for d in dets]
    wrong = sum(min(a, b) > WRONG_PX for a, b in zip(near, far, strict=True))
    return wrong, any(a <= 1.0 for a in near)


def test_a_near_sphere_hiding_a_far_one_is_measured_and_nothing_wrong_is():
    """Measured (seed 16, 30 pairs): without the split the near sphere was measured in 8
    pairs, and 17 detections lay 1.5-8 px from both centres (one at the union's centroid:
    a wrong measurement, worse than none); with it the near sphere is measured in 28
    (median error under 0.2 px), the far one in 21, and one detection is wrong (two
    spheres the same size, 14 px apart: 1.75 px from the far centre)."""
    cal = Calibration.from_file(CAL_FILE)
    model = CameraModel.from_file(CAL_FILE)
    renderer = Renderer(cal, noise_px=2.0, rng=np.random.default_rng(5))
    R_CL = np.eye(3)  # F_C (forward, right, down) = F_L (north, east, down)
    new, old = MultiScaleDetector(model), MultiScaleDetector(model, NO_OCCLUSION_SPLIT)
    near_new = near_old = wrong_new = wrong_old = far_new = 0
    errors_px = []
    for spheres, _hid in _pairs(30, np.random.default_rng(16)):
        img, (t_near, t_far) = renderer.render(R_CL, np.zeros(3), spheres)
        got = new.detect(_jpeg(img))
        w, n = _wrong_and_near(got, t_near, t_far)
        wrong_new, near_new = wrong_new + w, near_new + n
        errors_px += [e for d in got if (e := math.hypot(d.u_px - t_near.u_px,
                                                         d.v_px - t_near.v_px)) <= 1.0]  # fmt: skip
        far_new += any(math.hypot(d.u_px - t_far.u_px, d.v_px - t_far.v_px) <= 1.0 for d in got)
        w, n = _wrong_and_near(old.detect(_jpeg(img)), t_near, t_far)
        wrong_old, near_old = wrong_old + w, near_old + n
    summary = (f"near sphere measured in {near_new}/30 pairs (without the split {near_old}), "
               f"far in {far_new}; wrong detections {wrong_new} (without {wrong_old})")  # fmt: skip
    assert near_new >= 27, summary
    assert wrong_new <= 1, summary
    med = float(np.median(errors_px))
    assert med < 0.3, f"near centre error median {med:.2f} px"
    assert wrong_old >= 10 and near_old <= 12, summary  # what the split is for


def _pairs_px(
    n: int, rng: np.random.Generator, r_px: tuple[float, float], hid_lim: tuple[float, float]
):
    """n scenes of a near and a far sphere (camera at the origin looking north) with image
    radii uniform in ``r_px`` (px) and hidden fraction of the far disc in ``hid_lim``:
    (spheres, hidden)."""
    f = 554.0
    out = []
    while len(out) < n:
        rn, rf = rng.uniform(*r_px), rng.uniform(*r_px)
        rng_near = rng.uniform(120.0, 200.0)
        rng_far = rng_near * rng.uniform(1.1, 1.6)
        off_px = rng.uniform(abs(rn - rf), rn + rf)  # neither disc inside the other
        hid = _hidden_fraction(off_px, rn, rf)
        if not hid_lim[0] <= hid <= hid_lim[1]:
            continue
        az, el, th = rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), rng.uniform(0, 2 * math.pi)

        off = off_px / f
        near = Sphere("near", _ned(rng_near, az, el), rng_near * rn / f, RED)
        far = Sphere("far", _ned(rng_far, az + off * math.cos(th), el + off * math.sin(th)),
                     rng_far * rf / f, RED)  # fmt: skip
        out.append(([near, far], hid))
    return out


def _both_and_wrong(pairs, detectors: dict, noise_seed: int) -> tuple[dict, dict]:
    """Render each (spheres, hidden) pair (noise 2 DN, JPEG q90) and measure it with each
    named detector -> ({name: pairs with both centres within 1 px}, {name: detections
    more than WRONG_PX from both centres})."""
    renderer = Renderer(Calibration.from_file(CAL_FILE), noise_px=2.0,
                        rng=np.random.default_rng(noise_seed))  # fmt: skip
    both = dict.fromkeys(detectors, 0)
    wrong = dict.fromkeys(detectors, 0)
    for spheres, _hid in pairs:
        img, (t_near, t_far) = renderer.render(np.eye(3), np.zeros(3), spheres)
        for name, det in detectors.items():
            got = det.detect(_jpeg(img))
            wrong[name] += _wrong_and_near(got, t_near, t_far)[0]
            both[name] += all(
                any(math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) <= 1.0 for d in got)
                for t in (t_near, t_far)
            )
    return both, wrong


def test_overlapping_spheres_of_the_half_scale_path_are_measured_at_full_resolution():
    """Two spheres 9-16 px in radius, 20-60 % of the far disc hidden: the union is over
    16 px across, so the frame takes the half-scale path, where the near disc is under the
    occlusion split's 10 px minimum and a crescent's bulge under the spread limit. Before
    ``defer_overlaps`` most such blobs were dropped or measured at the union's centroid
    (random layout 15 of seed 16); with it they are measured at full resolution.
    Measured (seed 8, 30 pairs): both centres within 1 px in 27 pairs, against 9 without;
    detections more than 1.5 px from both centres 0, against 6."""
    model = CameraModel.from_file(CAL_FILE)
    new = MultiScaleDetector(model)
    old = MultiScaleDetector(model, dataclasses.replace(DetectorConfig(), defer_overlaps=False))
    pairs = _pairs_px(30, np.random.default_rng(8), (9.0, 16.0), (0.2, 0.6))
    both, wrong = _both_and_wrong(pairs, {"new": new, "old": old}, noise_seed=7)
    summary = f"both centres measured in {both} of 30 pairs; wrong detections {wrong}"
    assert new.frames_deferred > 0, summary
    assert both["new"] >= 24 and wrong["new"] <= 2, summary
    assert both["new"] - both["old"] >= 6, summary  # what defer_overlaps is for


def _triples(n: int, rng: np.random.Generator):
    """n scenes of a near sphere with two farther ones partly behind it on roughly opposite
    sides (random layout 153 of seed 17, turned: its outline in two arcs, so no 180 deg arc
    for split_occluded): (spheres,)."""
    f = 554.0
    out = []
    while len(out) < n:
        r0 = rng.uniform(14.0, 26.0)
        rng0 = rng.uniform(150.0, 220.0)
        az, el = rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15)
        th = rng.uniform(0, 2 * math.pi)

        spheres = [Sphere("near", _ned(rng0, az, el), rng0 * r0 / f, RED)]
        for k in range(2):
            rk = rng.uniform(0.6, 0.9) * r0
            d = rng.uniform(0.35, 0.6) * (r0 + rk)  # mostly hidden
            a = th + k * math.pi + rng.uniform(-0.5, 0.5)
            rng_k = rng0 * rng.uniform(1.1, 1.5)
            p_k = _ned(rng_k, az + d / f * math.cos(a), el + d / f * math.sin(a))
            spheres.append(Sphere(f"far{k}", p_k, rng_k * rk / f, RED))
        out.append(spheres)
    return out


def test_a_near_sphere_with_crescents_on_two_sides_is_split_into_three():
    """Three spheres as one blob, the near one's outline cut in two arcs by crescents on
    opposite sides. Before ``circle_split`` the blob was dropped (random layout 153 of seed
    17, turned: two spheres never tracked, passed at 62 and 84 ft). Measured (seed 9, 20
    scenes): all three centres within 1 px in 15, against 0 without; no wrong detection."""
    cal = Calibration.from_file(CAL_FILE)
    model = CameraModel.from_file(CAL_FILE)
    renderer = Renderer(cal, noise_px=2.0, rng=np.random.default_rng(11))
    new = MultiScaleDetector(model)
    old = MultiScaleDetector(model, dataclasses.replace(DetectorConfig(), circle_split=False))
    allthree = {"new": 0, "old": 0}
    wrong = {"new": 0, "old": 0}
    for spheres in _triples(20, np.random.default_rng(9)):
        img, truth = renderer.render(np.eye(3), np.zeros(3), spheres)
        for name, det in (("new", new), ("old", old)):
            got = det.detect(_jpeg(img))
            err = [min(math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) for t in truth) for d in got]
            wrong[name] += sum(e > WRONG_PX for e in err)
            allthree[name] += all(
                any(math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) <= 1.0 for d in got) for t in truth
            )
    summary = f"all three centres measured in {allthree} of 20 scenes; wrong detections {wrong}"
    assert allthree["new"] >= 14 and wrong["new"] <= 1, summary
    assert allthree["old"] <= 4, summary  # what circle_split is for


def test_two_nearly_concentric_spheres_are_measured_apart():
    """Two spheres of about the same image size, 75-95 % of the far disc hidden: the union
    is nearly round and passed as one sphere, measured between the two centres (random
    layouts 15 and 327 of seed 16: a track given the other sphere's measurements for 38-50
    frames). ``circle_split_doubt``: a round blob whose outline spread is over 0.6 of the
    limit is tried with split_circles. Measured (seed 12, 30 pairs, 60-85 % of the far
    disc hidden): detections more than 1.5 px from both centres 2, against 6 without (1.0:
    the band off, at both scales); both centres within 1 px in 10 either way (the rest:
    the far sphere's outline too short to fit, the near one measured). No lone-sphere blob
    comes near the band at full resolution (spread at most 0.48 of the limit on rendered
    spheres 6-45 px in radius; at half scale 0.70, under ``defer_doubt``)."""
    model = CameraModel.from_file(CAL_FILE)
    new = MultiScaleDetector(model)
    no_band = dataclasses.replace(DetectorConfig(), circle_split_doubt=1.0, defer_doubt=1.0)
    old = MultiScaleDetector(model, no_band)
    pairs = _pairs_px(30, np.random.default_rng(12), (11.0, 20.0), (0.6, 0.85))
    both, wrong = _both_and_wrong(pairs, {"new": new, "old": old}, noise_seed=13)
    summary = f"both centres measured in {both} of 30 pairs; wrong detections {wrong}"
    assert wrong["new"] <= 3 and both["new"] >= both["old"], summary
    assert wrong["old"] >= wrong["new"] + 3, summary  # what circle_split_doubt is for


def test_lone_spheres_keep_the_half_scale_path():
    """A lone sphere's outline at half scale strays from its circle by up to 0.70 of the
    full-resolution spread limit (coarser pixels): with the full-resolution doubt band
    (0.6) there, some lone spheres sent their frame to a full decode and measurement for
    nothing. ``defer_doubt`` = 0.8 at half scale: 80 lone spheres 9-45 px in radius, no
    frame deferred; at 0.6, 5. (``visavoid bench detect --n 60``, 1-5 disks a frame: 15
    of 60 frames at half scale, 7 with the band at 0.6 and touching pairs deferred too,
    20 before the deferral.)"""
    cal = Calibration.from_file(CAL_FILE)
    model = CameraModel.from_file(CAL_FILE)
    renderer = Renderer(cal, noise_px=2.0, rng=np.random.default_rng(3))
    new = MultiScaleDetector(model)
    old = MultiScaleDetector(model, dataclasses.replace(DetectorConfig(), defer_doubt=0.6))
    rng = np.random.default_rng(4)
    for _ in range(80):
        r_px, rng_m = rng.uniform(9.0, 45.0), rng.uniform(60.0, 300.0)
        az, el = rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)
        p = _ned(rng_m, az, el)
        img, (t,) = renderer.render(
            np.eye(3), np.zeros(3), [Sphere("s", p, rng_m * r_px / 554.0, RED)]
        )
        for det in (new, old):
            got = det.detect(_jpeg(img))
            assert len(got) == 1 and math.hypot(got[0].u_px - t.u_px, got[0].v_px - t.v_px) < 1.0
    assert new.frames_deferred == 0, f"{new.frames_deferred} of 80 lone-sphere frames deferred"
    assert old.frames_deferred >= 3, old.frames_deferred  # what defer_doubt is for


#: three flights' frames (camera rotation F_L -> F_C, camera position NED m, red spheres
#: (centre NED m, radius m)) where a near sphere with a farther one's crescent at its edge
#: (in 0189 a far sphere with a near one's cap at its edge) was measured twice
CRESCENT_FRAMES = {
    # random layout 221, miscalibrated, t = 15.733 s: spheres 36 and 15 px in radius
    "0221": (((0.999854, 0.011261, 0.012842), (-0.006347, 0.942995, -0.332746),
              (-0.015857, 0.332616, 0.942929)), (300.7325, -38.3720, -121.7359),
             (((417.6712, 9.5875, -124.0246), 8.1847), ((461.6578, 19.5972, -124.363), 4.6152))),
    # random layout 537, t = 9.4 s: spheres 38 and 30 px in radius, 13 px apart
    "0537": (((0.999381, -0.000002, 0.035175), (0.001508, 0.999083, -0.042798),
              (-0.035143, 0.042825, 0.998464)), (204.2134, -25.2675, -121.8707),
             (((325.4136, -1.9089, -147.8066), 8.5414), ((339.3312, -2.3066, -150.4829), 7.6593))),
    # random layout 189, distractors, t = 1.4 s: spheres 8 (near) and 15 px in radius
    "0189": (((0.99942, -0.002445, 0.033961), (-0.009215, 0.940775, 0.338908),
              (-0.032778, -0.339024, 0.940207)), (82.2984, 1.1281, -121.9389),
             (((334.5346, 10.3651, -120.836), 3.8018), ((373.4342, 7.5024, -118.8572), 7.8942))),
}  # fmt: skip


def test_a_sphere_with_a_crescent_at_its_edge_is_measured_once(monkeypatch):
    """split_circles fitted one sphere's outline twice: the first circle, fitted to part of
    it or to a blend of it and the crescent's (or cap's) outline, lay 1.7-2.9 px off, more
    than its band, so the rest of the outline stayed unexplained and made a second circle.
    Two detections 1.7-3 px apart of one sphere, the second given to the other sphere's
    track: an association error (layouts 221, 537, 189). Now a circle left with under
    ``min_arc_deg`` of outline of its own, off the other circles' bands, is dropped
    (``fit._own_arcs``: 8-60 deg here, against 132-168 for the circle kept). Measured (the
    three frames re-rendered, 3 noise draws each): a sphere measured twice in 0 of 9
    frames, against 7 without; every detection within 1.7 px of a true centre."""
    model = CameraModel.from_file(CAL_FILE)
    renderer = Renderer(Calibration.from_file(CAL_FILE), noise_px=1.0,
                        rng=np.random.default_rng(1))  # fmt: skip
    twice = {"new": 0, "old": 0}
    worst = 0.0
    for R_CL, p_m, balls in CRESCENT_FRAMES.values():
        spheres = [Sphere(f"s{i}", np.array(c), r, (30, 30, 220)) for i, (c, r) in enumerate(balls)]
        for _ in range(3):
            img, truth = renderer.render(np.array(R_CL), np.array(p_m), spheres)
            for name in ("new", "old"):
                if name == "old":  # every circle kept, as before
                    monkeypatch.setattr(fit, "_own_arcs", lambda cnt, found, cfg: found)
                got = MultiScaleDetector(model).detect(_jpeg(img))
                err = [[math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) for t in truth] for d in got]
                nearest = [int(np.argmin(e)) for e in err]
                twice[name] += len(set(nearest)) < len(nearest)
                if name == "new":
                    worst = max([worst] + [min(e) for e in err])
            monkeypatch.undo()
    summary = f"frames with a sphere measured twice {twice} of 9; worst error {worst:.2f} px"
    assert twice["new"] == 0 and worst < 2.0, summary
    assert twice["old"] >= 5, summary  # what _own_arcs is for


#: random layout 297 with the distractors preset (seed 1): camera rotation F_L -> F_C and
#: position NED m at t = 1.9, 2.0, 2.067 and 2.167 s, with the outlines (px) of the red
#: boxes on the ground that touch the two spheres' lower edge there (the preset draws them
#: over the render, :meth:`sim.flights.fault_inject.DistractorBoxes.fill`)
SPECK_SPHERES = (((246.5698, 9.3925, -97.3292), 6.7547), ((265.1546, -1.4513, -93.5643), 7.0744))
SPECK_FRAMES = {
    1.9: (((0.999378, 0.002106, 0.0352), (0.000442, 0.997389, -0.072217),
           (-0.03526, 0.072188, 0.996768)), (89.9165, -0.7675, -122.6677),
          (((327, 333), (325, 332), (324, 331), (324, 330), (326, 330), (327, 331)),
           ((294, 325), (291, 325), (290, 324), (290, 323), (292, 323), (294, 324)),
           ((344, 341), (339, 341), (338, 340), (338, 338), (344, 338)))),
    2.0: (((0.999362, 0.000698, 0.035703), (0.001805, 0.997544, -0.070023),
           (-0.035664, 0.070042, 0.996906)), (91.4398, -0.8187, -122.7501),
          (((328, 333), (326, 333), (325, 332), (325, 330), (327, 330), (328, 331)),
           ((295, 325), (292, 325), (290, 324), (291, 323), (293, 323), (295, 324)),
           ((345, 342), (340, 341), (339, 340), (340, 338), (345, 338)))),
    2.067: (((0.999354, -0.000132, 0.035939), (0.002598, 0.997644, -0.068553),
             (-0.035845, 0.068602, 0.997)), (92.5823, -0.8573, -122.8128),
            (((328, 333), (326, 333), (326, 330), (328, 330)),
             ((296, 324), (295, 326), (293, 326), (291, 325), (291, 323), (294, 323)),
             ((346, 342), (340, 341), (340, 338), (346, 338)))),
    2.167: (((0.999349, -0.00084, 0.036061), (0.003266, 0.997731, -0.067254),
             (-0.035923, 0.067328, 0.997084)), (94.1058, -0.909, -122.8976),
            (((329, 333), (327, 333), (326, 332), (326, 331), (328, 331), (329, 332)),
             ((296, 326), (293, 326), (292, 325), (292, 323), (294, 323), (296, 324)),
             ((347, 342), (341, 342), (341, 338), (346, 338), (347, 339)))),
}  # fmt: skip


def test_red_specks_touching_two_spheres_are_not_measured_as_spheres(monkeypatch):
    """Two overlapping spheres 24 and 22 px in radius with three red boxes of the
    distractors preset, 4-7 px across, touching their lower edge (random layout 297,
    t = 1.9-2.17 s).
    split_occluded took the nearer sphere as the front disc; the other's crescent, its
    outline spoilt by a speck, failed its fit and was passed over, and a speck's piece,
    fitted with a 3-5 px circle, was reported as a sphere behind (split_blob likewise gave
    a speck its own part): a detection 26-28 px off the nearer centre, the second sphere not
    measured, and a track 300 m off. Now a circle under 5 px beside one twice its size is a
    bump (:func:`fit.is_bump`), and a split_occluded answer covering under SPLIT_COVER of
    the blob gives way to split_circles'. Measured at full resolution, as in the flight
    (other boxes in view, small, sent its frames there), the four frames re-rendered with
    3 noise draws each: both centres within 1 px in 12 of 12 (worst 0.25 px), no wrong
    detection; without, both in 3, a wrong detection in 9."""
    cal = Calibration.from_file(CAL_FILE)
    model = CameraModel.from_file(CAL_FILE)
    renderer = Renderer(cal, noise_px=1.0, rng=np.random.default_rng(2))
    spheres = [
        Sphere(f"s{i}", np.array(c), r, (30, 30, 220)) for i, (c, r) in enumerate(SPECK_SPHERES)
    ]
    both = {"new": 0, "old": 0}
    wrong = {"new": 0, "old": 0}
    worst = 0.0
    for R_CL, p_m, hulls in SPECK_FRAMES.values():
        for _ in range(3):
            img, truth = renderer.render(np.array(R_CL), np.array(p_m), spheres)
            DistractorBoxes.fill(img, [np.array(h, np.int32).reshape(-1, 1, 2) for h in hulls])
            frame = _jpeg(img).bgr()
            for name in ("new", "old"):
                if name == "old":  # no bump test, split_occluded's partial answer kept
                    monkeypatch.setattr(fit, "is_bump", lambda r_px, r_max_px: False)
                    monkeypatch.setattr(detector, "SPLIT_COVER", 0.0)
                got = RedSphereDetector(model).detect(frame)
                err = [[math.hypot(d.u_px - t.u_px, d.v_px - t.v_px) for t in truth] for d in got]
                wrong[name] += any(min(e) > WRONG_PX for e in err)
                found = [min((e[j] for e in err), default=math.inf) for j in range(len(truth))]
                both[name] += max(found) <= 1.0
                if name == "new":
                    worst = max([worst, *found])
            monkeypatch.undo()
    summary = (
        f"both centres within 1 px in {both} of 12 frames; frames with a wrong detection {wrong}"
    )
    assert both["new"] == 12 and wrong["new"] == 0 and worst < 1.0, summary
    assert wrong["old"] >= 6, summary  # what is_bump and the fallback are for
