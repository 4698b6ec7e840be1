"""``visavoid bench detect``: JPEG decode and detect time per frame; detector accuracy.

Timing (one core, ``cv2.setNumThreads(1)``): median ms per 640x480 frame to decode the JPEG
(quality ``--jpeg-quality``) at full resolution (:func:`visavoid.vision.frames.decode_image`), with
``cv2.imdecode`` on the same frames as the baseline, and to run
:class:`visavoid.vision.detector.RedSphereDetector` with the camera model; and decode + detect as
the companion runs them: the JPEG (:class:`visavoid.vision.frames.JpegImage`) to
:class:`visavoid.vision.detector.MultiScaleDetector`, which decodes at half scale first.

Frames: by default drawn here with OpenCV (sky/ground at a random horizon, 1-5 anti-aliased
red disks 4-120 px across, Gaussian noise) -- good for timing only. With ``--frames DIR``
(written by ``visavoid-sim bench render --write-set DIR`` or ``visavoid-sim render``, whose
``truth.json`` carries the true projected centres; the companion never imports the
simulator) the same timing runs on those frames and the accuracy is reported against the
truth, on the lossless frames and after the JPEG round trip: error of the estimated centre
and of the plain silhouette centroid (the bias the estimator removes), by range and by
off-axis angle, plus missed and false detections.

``--instructions``: the same decode and detect as machine instructions per frame, counted by
valgrind's callgrind (needs ``valgrind``). Wall and CPU time moved by up to 45% within
minutes on the shared machine this was written on; the count was the same to the
instruction in two runs over the same 30 frames, so it shows what a change to the code
costs or saves (it does not see cache misses and memory traffic).
Callgrind counts only the per-frame work over the first ``--instructions-frames`` frames
(three runs, two at a time), so set-up and start-up are left out.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from mavlink_bridge.framestream import Encoding
from mavlink_bridge.units import FT_TO_M
from visavoid.core.camera import CameraModel
from visavoid.vision.detector import MultiScaleDetector, RedSphereDetector
from visavoid.vision.frames import JpegImage, decode_image

RANGE_BINS_FT = (20, 50, 100, 200, 500, 1000, 2000, 10000)
OFFAXIS_BINS_DEG = (0, 10, 20, 30, 45)


def synthetic_frames(rng: np.random.Generator, n: int, w: int = 640, h: int = 480):
    """n seeded (H, W, 3) uint8 frames for timing: sky/ground, 1-5 red disks, noise 2 DN."""
    out = []
    for _ in range(n):
        img = np.empty((h, w, 3), np.uint8)
        hz = int(rng.integers(h // 4, 3 * h // 4))
        img[:hz] = (228, 190, 150)
        img[hz:] = (70, 110, 100)
        for _ in range(int(rng.integers(1, 6))):
            r = math.exp(rng.uniform(math.log(2), math.log(60)))
            c = (int(rng.uniform(0, w) * 16), int(rng.uniform(0, h) * 16))
            cv2.circle(img, c, int(r * 16), (30, 30, 220), -1, cv2.LINE_AA, 4)
        noise = rng.normal(0, 2.0, img.shape)
        out.append(np.clip(img + noise, 0, 255).astype(np.uint8))
    return out


def _match(dets, spheres):
    pairs = sorted(
        (math.hypot(d.u_px - s["u_px"], d.v_px - s["v_px"]), i, j)
        for i, s in enumerate(spheres)
        for j, d in enumerate(dets)
    )
    ut, ud, out = set(), set(), []
    for e, i, j in pairs:
        if i not in ut and j not in ud and e < max(3.0, 3 * dets[j].sigma_px):
            ut.add(i)
            ud.add(j)
            out.append((spheres[i], dets[j], e))
    return out


def _table(title, rows, key, bins, unit):
    print(f"  {title}")
    print(f"    {unit:>12s}    n   median  p95 px  | centroid median  p95 px")
    v = np.array([key(r) for r in rows])
    e = np.array([r[1] for r in rows])
    c = np.array([r[2] for r in rows])
    for lo, hi in itertools.pairwise(bins):
        s = (v >= lo) & (v < hi)
        if s.sum() == 0:
            continue
        print(
            f"    {lo:5g}-{hi:<6g} {s.sum():5d}  {np.median(e[s]):6.3f}"
            f"  {np.percentile(e[s], 95):6.3f}  |      {np.median(c[s]):6.3f}"
            f"  {np.percentile(c[s], 95):6.3f}"
        )


def accuracy(
    frames_dir: Path, det: RedSphereDetector | MultiScaleDetector, jpeg_quality: int | None
) -> dict:
    """Detector vs truth.json in ``frames_dir`` (optionally through a JPEG round trip; a
    MultiScaleDetector then gets the JPEG, as the companion's does)."""
    doc = json.loads((frames_dir / "truth.json").read_text())
    cam = det.full.camera if isinstance(det, MultiScaleDetector) else det.camera
    f = cam.fx if cam is not None else 1.0  # type: ignore[attr-defined]
    rows, cut_rows, missed, false, cut_found, cut_total = [], [], 0, 0, 0, 0
    for fr in doc["frames"]:
        img = cv2.imread(str(frames_dir / fr["image"]), cv2.IMREAD_COLOR)
        if jpeg_quality is not None:
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if isinstance(det, MultiScaleDetector):
                img = JpegImage(buf.tobytes(), img.shape[1], img.shape[0])
            else:
                img = decode_image(buf.tobytes(), Encoding.JPEG)
        drawn = [s for s in fr["spheres"] if s["kind"] == "obstacle" and s["drawn"]]
        dets = det.detect(img)
        m = _match(dets, drawn)
        false += len(dets) - len(m)
        hit = {id(s) for s, _, _ in m}
        missed += sum(1 for s in drawn if not s["edge_cut"] and id(s) not in hit)
        cut_total += sum(1 for s in drawn if s["edge_cut"])
        cut_found += sum(1 for s in drawn if s["edge_cut"] and id(s) in hit)
        for s, d, e in m:
            if s["edge_cut"]:
                cut_rows.append((s, e, d.sigma_px))
                continue
            if 2 * s["angular_radius_rad"] * f < 3.0:
                continue
            ce = math.hypot(d.centroid_u_px - s["u_px"], d.centroid_v_px - s["v_px"])
            rows.append((s, e, ce, d.sigma_px))
    return {
        "rows": rows,
        "cut_rows": cut_rows,
        "missed": missed,
        "false": false,
        "cut_found": cut_found,
        "cut_total": cut_total,
        "frames": len(doc["frames"]),
    }


#: what a counting run does per frame; only that is counted (see count_instructions)
COUNT_STAGES = ("imdecode", "decode", "detect")


def _count_child(bufs: list[bytes], det: RedSphereDetector, stage: str, k: int) -> None:
    """The work one callgrind run counts: ``stage`` on the first k JPEG frames, inside
    ``itertools.starmap`` (whose C function is the only one collected)."""
    if stage == "imdecode":
        work = lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)  # noqa: E731
        args = [(b,) for b in bufs[:k]]
    elif stage == "decode":
        work = lambda b: decode_image(b, Encoding.JPEG)  # noqa: E731
        args = [(b,) for b in bufs[:k]]
    else:
        work = det.detect
        args = [(decode_image(b, Encoding.JPEG),) for b in bufs[:k]]
    for a in args:  # a first pass fills lazy tables and caches: they are not per frame
        work(*a)
    collections.deque(itertools.starmap(work, args), maxlen=0)


def count_instructions(argv: list[str], k: int) -> dict[str, float] | None:
    """Instructions per frame for cv2.imdecode, decode and detect (callgrind, run as
    ``argv`` plus a counting stage); None if valgrind is not installed.

    Callgrind collects only inside ``itertools.starmap``'s C function, which runs the
    stage's work and nothing else: set-up, imports and start-up are not counted."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        return None
    env = dict(os.environ, PYTHONHASHSEED="0")

    def per_frame(stage: str, tmp: str) -> float:
        cmd = [valgrind, "--tool=callgrind", "--toggle-collect=starmap_next"]
        cmd += [f"--callgrind-out-file={tmp}/{stage}.out"]
        cmd += [sys.executable, "-m", "visavoid.bench.detect", *argv]
        cmd += ["--count-stage", stage, "--instructions-frames", str(k)]
        r = subprocess.run(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True
        )
        m = re.search(r"Collected : (\d+)", r.stderr)
        if r.returncode != 0 or m is None:
            raise RuntimeError(f"callgrind run '{stage}' failed: {r.stderr[-500:]}")
        return int(m.group(1)) / k

    with tempfile.TemporaryDirectory(prefix="bench_detect_cg_") as tmp:
        with ThreadPoolExecutor(max_workers=2) as pool:  # two at a time (2 cores)
            counts = list(pool.map(lambda st: per_frame(st, tmp), COUNT_STAGES))
    return dict(zip(COUNT_STAGES, counts, strict=True))


def main(argv: list[str] | None = None) -> int:
    """Entry point; prints the figures; returns the exit code."""
    ap = argparse.ArgumentParser(prog="visavoid bench detect", description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=Path, default=None, metavar="DIR")
    ap.add_argument("--calibration", type=Path, default=None)
    ap.add_argument("--n", type=int, default=200, help="synthetic frames (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--instructions", action="store_true", help="also count instructions per frame")
    ap.add_argument("--instructions-frames", type=int, default=30, metavar="K")
    ap.add_argument("--count-stage", choices=COUNT_STAGES, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.instructions_frames < 1:
        ap.error("--instructions-frames must be >= 1")
    cv2.setNumThreads(1)
    doc = None
    if a.frames is not None:
        doc = json.loads((a.frames / "truth.json").read_text())
    cal = a.calibration or (Path(doc["calibration"]) if doc and "calibration" in doc else None)
    cam = CameraModel.from_file(cal) if cal else CameraModel.from_hfov(640, 480, 60.0)
    det = RedSphereDetector(cam)
    if doc is not None:
        # a counting run reads only the frames it counts: a smaller set-up, less noise
        listed = doc["frames"][: a.instructions_frames] if a.count_stage else doc["frames"]
        imgs = [cv2.imread(str(a.frames / fr["image"]), cv2.IMREAD_COLOR) for fr in listed]
        what = f"{len(imgs)} frames from {a.frames}"
    else:
        n = min(a.n, a.instructions_frames) if a.count_stage else a.n
        imgs = synthetic_frames(np.random.default_rng(a.seed), n, cam.width_px, cam.height_px)
        what = f"{len(imgs)} synthetic frames (1-5 disks, noise 2 DN)"
    q = [cv2.IMWRITE_JPEG_QUALITY, a.jpeg_quality]
    bufs = [cv2.imencode(".jpg", im, q)[1].tobytes() for im in imgs]
    if a.count_stage is not None:  # one run under callgrind (count_instructions)
        _count_child(bufs, det, a.count_stage, a.instructions_frames)
        return 0
    msd = MultiScaleDetector(cam)
    t_dec, t_det, n_det, c_dec, c_det, t_cv, t_ms, c_ms = [], [], [], [], [], [], [], []
    H, W = imgs[0].shape[:2]
    for k, b in enumerate([bufs[0], *bufs]):
        # baseline in the same run, on the same frame: OpenCV's own decoder
        tb = time.perf_counter()
        cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
        t0, c0 = time.perf_counter(), time.thread_time()
        im = decode_image(b, Encoding.JPEG)  # the full-resolution path
        t1, c1 = time.perf_counter(), time.thread_time()
        d = det.detect(im)
        t2, c2 = time.perf_counter(), time.thread_time()
        # what the companion runs: the JPEG to MultiScaleDetector (half-scale decode first)
        msd.detect(JpegImage(b, W, H))
        t3, c3 = time.perf_counter(), time.thread_time()
        if not k:  # the warm-up frame: not timed, not counted
            msd.frames_half = msd.frames_full = 0
        else:
            t_cv.append(t0 - tb)
            t_dec.append(t1 - t0)
            t_det.append(t2 - t1)
            c_dec.append(c1 - c0)
            c_det.append(c2 - c1)
            t_ms.append(t3 - t2)
            c_ms.append(c3 - c2)
            n_det.append(len(d))
    ms = lambda xs: 1e3 * float(np.median(xs))  # noqa: E731
    tot = [x + y for x, y in zip(t_dec, t_det, strict=True)]
    ctot = [x + y for x, y in zip(c_dec, c_det, strict=True)]
    print(
        f"visavoid bench detect: {what}, {cam.width_px}x{cam.height_px}, one core "
        f"(load average {os.getloadavg()[0]:.2f}; cpu = this thread's CPU time)"
    )
    print(
        f"  decode JPEG q{a.jpeg_quality} median {ms(t_dec):6.3f} ms wall  {ms(c_dec):6.3f} ms cpu"
        f"   (cv2.imdecode, same frames: {ms(t_cv):6.3f} ms wall, {ms(t_cv) / ms(t_dec):.2f}x)"
    )
    print(
        f"  detect          median {ms(t_det):6.3f} ms wall  {ms(c_det):6.3f} ms cpu   p90"
        f" {1e3 * np.percentile(t_det, 90):6.3f} ms wall   ({np.mean(n_det):.1f} detections/frame)"
    )
    print(
        f"  decode+detect   median {ms(tot):6.3f} ms wall  {ms(ctot):6.3f} ms cpu"
        "   (full resolution)"
    )
    print(
        f"  decode+detect   median {ms(t_ms):6.3f} ms wall  {ms(c_ms):6.3f} ms cpu   as the"
        f" companion runs it (target <= 1.5 ms): half-scale decode; {msd.frames_half} of"
        f" {len(bufs)} frames measured at half resolution (every candidate >= 16 px across)"
    )
    if a.instructions:
        child = [] if a.frames is None else ["--frames", str(a.frames)]
        child += ["--n", str(a.n), "--seed", str(a.seed), "--jpeg-quality", str(a.jpeg_quality)]
        if a.calibration is not None:
            child += ["--calibration", str(a.calibration)]
        k = min(a.instructions_frames, len(bufs))
        ins = count_instructions(child, k)
        if ins is None:
            print("  instructions: valgrind is not installed")
        else:
            print(
                f"  instructions per frame (callgrind, first {k} frames): decode"
                f" {ins['decode'] / 1e6:.2f} M (cv2.imdecode {ins['imdecode'] / 1e6:.2f} M,"
                f" {ins['imdecode'] / ins['decode']:.2f}x), detect {ins['detect'] / 1e6:.2f} M,"
                f" decode+detect {(ins['decode'] + ins['detect']) / 1e6:.2f} M"
            )
    if doc is None:
        return 0
    runs = (
        ("lossless frames", None, RedSphereDetector(cam)),
        (f"after JPEG q{a.jpeg_quality}, full resolution", a.jpeg_quality, RedSphereDetector(cam)),
        (
            f"after JPEG q{a.jpeg_quality}, as the companion",
            a.jpeg_quality,
            MultiScaleDetector(cam),
        ),
    )
    for label, q, detector in runs:
        acc = accuracy(a.frames, detector, q)
        rows = acc["rows"]
        if not rows:
            print(f"  {label}: no uncut spheres >= 3 px to score")
            continue
        e = np.array([r[1] for r in rows])
        c = np.array([r[2] for r in rows])
        sg = np.array([r[3] for r in rows])
        print(
            f"  accuracy, {label}: {len(rows)} uncut spheres >= 3 px in {acc['frames']} frames:"
            f" median {np.median(e):.3f} px, p95 {np.percentile(e, 95):.3f} px, max {e.max():.3f}"
            f" px (targets 0.5 / 2); plain centroid median {np.median(c):.3f}, p95"
            f" {np.percentile(c, 95):.3f} px"
        )
        print(
            f"    missed {acc['missed']}, false {acc['false']}; edge-cut spheres reported"
            f" {acc['cut_found']}/{acc['cut_total']}; error within 3 sigma:"
            f" {np.mean(e < 3 * sg) * 100:.1f}%"
        )
        cr = acc["cut_rows"]
        if cr:
            ce = np.array([r[1] for r in cr])
            cs = np.array([r[2] for r in cr])
            print(
                f"    edge-cut spheres reported: error median {np.median(ce):.3f} px, p95"
                f" {np.percentile(ce, 95):.3f} px, within 3 sigma {np.mean(ce < 3 * cs) * 100:.1f}%"
                f", ranges {min(r[0]['range_m'] for r in cr) / FT_TO_M:.0f}-"
                f"{max(r[0]['range_m'] for r in cr) / FT_TO_M:.0f} ft"
            )
        _table(
            "by range (ft)", rows, lambda r: r[0]["range_m"] / FT_TO_M, RANGE_BINS_FT, "range ft"
        )
        _table("by off-axis angle", rows, lambda r: r[0]["off_axis_deg"], OFFAXIS_BINS_DEG, "deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
