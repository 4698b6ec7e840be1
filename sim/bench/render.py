"""``visavoid-sim bench render``: render and JPEG-encode time per frame; accuracy test sets.

Timing (one core: ``cv2.setNumThreads(1)``): median ms per frame for ``render`` (sky/ground,
spheres, blur, noise) and ``encode`` (JPEG, banded with plain bands reused, as the simulator
does: :mod:`sim.camera.jpeg_bands`; the whole-frame encode of the same bytes is timed beside it)
over seeded random layouts of 1-5 spheres of the paper's 20 ft radius at 100-1,000 ft,
camera noise from ``--noise-px`` (default 2 grey levels), calibration ``--calibration``
(default 640x480, 60 deg). The first frame is not timed (warm-up).

``--write-set DIR`` also writes the layouts as lossless PNG frames plus ``truth.json`` (the
``visavoid-sim render`` format) for ``visavoid bench detect --frames DIR``, which measures the
detector against the truth (the companion never imports the simulator, so the set is the
hand-over). Layouts: camera at the origin with random roll/pitch/yaw (so frames show sky,
ground or both behind the spheres), each sphere on the ray through a random pixel at a
log-uniform range, spheres separated in angle so that none touch; ``--ranges near`` puts the
20 ft spheres at 21-1,000 ft (below ~55 ft a sphere is always cut by the frame), ``far``
makes them 3-14 px across. ``flight`` and ``flown`` are the paper scenario's own frames (its
camera, noise and spheres): along the straight start line, which runs through both spheres,
or along a flown trajectory (``--truth`` the truth.csv of a ``visavoid-sim fly paper`` run),
which passes them at the avoidance distance.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np

from mavlink_bridge.jpeg_layout import BAND_PX
from mavlink_bridge.rotations import euler_to_quat, quat_to_R
from mavlink_bridge.units import FT_TO_M
from sim.camera.jpeg_bands import BandJpegEncoder
from sim.camera.render import Calibration, Renderer, Sphere, undistort_pixels
from sim.camera.render_cli import sphere_json
from sim.scenarios.scenario import DATA_DIR
from sim.vehicle.base import VehicleTruth

DEFAULT_CAL = DATA_DIR / "cameras" / "default_640x480.yaml"
RED_BGR = (30, 30, 220)
DISTRACTOR_BGR = ((40, 180, 40), (200, 80, 30), (30, 210, 230), (235, 235, 235))


def random_layout(
    rng: np.random.Generator,
    renderer: Renderer,
    n_spheres: int,
    radius_m: float = 20 * FT_TO_M,
    range_m: tuple[float, float] = (100 * FT_TO_M, 1000 * FT_TO_M),
    diameter_px: tuple[float, float] | None = None,
    n_distractors: int = 0,
    margin_px: float = 2.0,
) -> tuple[np.ndarray, list[Sphere]]:
    """A seeded random scene -> (R_CL (3, 3), spheres in F_L with the camera at the origin).

    Each sphere's centre lies on the ray through a uniformly drawn (sub-pixel) image point,
    at a log-uniform
    range in ``range_m`` (m) or, if ``diameter_px`` is given, at the range that makes it that
    many pixels across (log-uniform). Spheres (and distractors, non-red) are kept apart by
    their angular radii plus ``margin_px`` pixels, so none touch or occlude another.
    """
    W, H = renderer.cal.width_px, renderer.cal.height_px
    f = float(renderer.cal.camera_matrix[0, 0])
    roll, pitch, yaw = rng.uniform(-0.6, 0.6), rng.uniform(-0.45, 0.45), rng.uniform(-3.1, 3.1)
    R_LC = quat_to_R(euler_to_quat(roll, pitch, yaw))
    placed: list[tuple[np.ndarray, float]] = []
    spheres: list[Sphere] = []
    for k in range(n_spheres + n_distractors):
        for _ in range(200):
            u, v = rng.uniform(-0.5, W - 0.5), rng.uniform(-0.5, H - 0.5)
            xn, yn, _ = undistort_pixels(
                np.array(u), np.array(v), renderer.cal.camera_matrix, renderer.cal.dist
            )
            d = np.array([1.0, float(xn), float(yn)])
            d /= np.linalg.norm(d)
            if diameter_px is not None:
                dpx = math.exp(rng.uniform(*np.log(diameter_px)))
                rng_m = radius_m / math.sin(dpx / (2 * f))
            else:
                rng_m = math.exp(rng.uniform(*np.log(range_m)))
            alpha = math.asin(radius_m / rng_m)
            ok = all(
                math.acos(min(1.0, float(d @ e))) > alpha + a + margin_px / f for e, a in placed
            )
            if ok:
                break
        else:
            continue
        placed.append((d, alpha))
        red = k < n_spheres
        spheres.append(
            Sphere(
                f"s{k}" if red else f"d{k - n_spheres}",
                R_LC @ (d * rng_m),
                radius_m,
                RED_BGR if red else DISTRACTOR_BGR[k % len(DISTRACTOR_BGR)],
                "obstacle" if red else "distractor",
            )
        )
    return R_LC.T, spheres


def flown_poses(truth_csv: Path, n: int) -> list[VehicleTruth]:
    """n vehicle poses evenly spread in time over a flight's truth.csv (F_L NED, SI; the
    recorded rows, not interpolated)."""
    from mavlink_bridge.complog_schema import read_csv_columns as read_csv

    t = read_csv(truth_csv)
    if len(t.get("t_s", ())) < 2:
        raise ValueError("no flight recorded in it")
    idx = np.linspace(0, len(t["t_s"]) - 1, n).round().astype(int)
    cols = lambda *names: np.column_stack([t[c] for c in names])  # noqa: E731
    pos = cols("pos_n_m", "pos_e_m", "pos_d_m")
    vel = cols("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")
    eul = cols("roll_rad", "pitch_rad", "yaw_rad")
    return [
        VehicleTruth(
            time_s=float(t["t_s"][i]),
            position_ned_m=pos[i].copy(),
            velocity_ned_m_s=vel[i].copy(),
            accel_ned_m_s2=np.zeros(3),
            q_LB=euler_to_quat(*(float(x) for x in eul[i])),
            rates_frd_rad_s=np.zeros(3),
        )
        for i in idx
    ]


def _render_as_the_simulator(a, sc, flown, sent: list[bytes]) -> tuple[list[float], int]:
    """The flight / flown frames again, rendered as the simulator renders them (with its
    encoder's cache: bands it holds are not painted) -> (render wall s per frame, bands
    left unpainted). Raises if a frame's JPEG is not the bytes of the first pass."""
    from sim.camera.in_loop import SimCamera
    from sim.camera.render_cli import straight_line_truth

    cam = SimCamera(sc, np.random.default_rng(a.seed))
    enc = BandJpegEncoder(cam.calibration.width_px, cam.calibration.height_px, a.jpeg_quality)
    times, unpainted = [], 0
    for i in range(a.frames + 1):
        tr = flown[i] if flown else straight_line_truth(sc, 25.0 * i / a.frames)
        t0 = time.perf_counter()
        fr = cam.render(tr, enc.cached_bands)
        t1 = time.perf_counter()
        buf = enc.encode(fr.image_bgr, fr.band_keys)
        if i == 0:
            continue
        if buf != sent[i - 1]:
            raise AssertionError(f"frame {i}: unpainted bands changed the JPEG")
        times.append(t1 - t0)
        unpainted += len(fr.unpainted_bands)
    return times, unpainted


def main(argv: list[str] | None = None) -> int:
    """Entry point; prints the figures; returns the exit code."""
    ap = argparse.ArgumentParser(
        prog="visavoid-sim bench render", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--frames", type=int, default=200, help="layouts to render (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration", type=Path, default=DEFAULT_CAL)
    ap.add_argument("--noise-px", type=float, default=2.0, help="sensor noise, grey levels")
    ap.add_argument("--blur-px", type=float, default=0.0)
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument(
        "--ranges",
        choices=("paper", "near", "far", "flight", "flown"),
        default="paper",
        help="paper: 20 ft spheres at 100-1,000 ft; near: 21-1,000 ft; far: 3-14 px across; "
        "flight: the paper scenario's own frames along its straight start line, 0-25 s "
        "(through both spheres: the hardest frames); flown: its frames along a flown "
        "trajectory (--truth)",
    )
    ap.add_argument(
        "--truth",
        type=Path,
        metavar="CSV",
        help="with --ranges flown: truth.csv of a `visavoid-sim fly paper` run",
    )
    ap.add_argument("--distractors", type=int, default=0, help="non-red spheres per frame")
    ap.add_argument("--write-set", type=Path, default=None, metavar="DIR")
    a = ap.parse_args(argv)
    if (a.ranges == "flown") != (a.truth is not None):
        ap.error("--truth CSV goes with --ranges flown, and --ranges flown needs it")
    flown: list[VehicleTruth] = []
    if a.truth is not None:
        try:
            flown = flown_poses(a.truth, a.frames + 1)
        except (OSError, KeyError, ValueError) as e:
            ap.error(f"--truth {a.truth}: {e}")
    cv2.setNumThreads(1)
    rng = np.random.default_rng(a.seed)
    cal = Calibration.from_file(a.calibration)
    r = Renderer(cal, noise_px=a.noise_px, blur_px=a.blur_px, rng=rng)
    kw: dict = {}
    if a.ranges == "near":
        kw = {"range_m": (21 * FT_TO_M, 1000 * FT_TO_M)}
    elif a.ranges == "far":
        kw = {"diameter_px": (3.0, 14.0)}
    if a.write_set is not None:
        a.write_set.mkdir(parents=True, exist_ok=True)
    t_render, t_encode, t_whole, sizes, frames = [], [], [], [], []
    sent: list[bytes] = []  # the banded bytes of each frame (flight / flown)
    enc = BandJpegEncoder(cal.width_px, cal.height_px, a.jpeg_quality)
    c_render: list[float] = []
    c_encode: list[float] = []
    flight = None
    if a.ranges in ("flight", "flown"):
        from sim.camera.in_loop import SimCamera
        from sim.camera.render_cli import straight_line_truth
        from sim.scenarios.scenario import load_scenario

        sc = load_scenario("paper")
        cam = SimCamera(sc, np.random.default_rng(a.seed))  # as in _render_as_the_simulator
        r = cam.renderer
        flight = (sc, cam)
    for i in range(a.frames + 1):
        if flight is not None:
            sc, cam = flight
            tr = flown[i] if flown else straight_line_truth(sc, 25.0 * i / a.frames)
            R_CL, spheres, p_cam = cam.R_CL(tr), cam.spheres_at(tr.time_s), tr.position_ned_m
        else:
            R_CL, spheres = random_layout(
                rng, r, int(rng.integers(1, 6)), n_distractors=a.distractors, **kw
            )
            p_cam = np.zeros(3)
        t0, c0 = time.perf_counter(), time.thread_time()
        img, truth = r.render(R_CL, p_cam, spheres)
        t1, c1 = time.perf_counter(), time.thread_time()
        buf = enc.encode(img, r.band_keys(BAND_PX))
        t2, c2 = time.perf_counter(), time.thread_time()
        whole = enc.encode_whole(img)
        t3 = time.perf_counter()
        if whole != buf:
            raise AssertionError(f"frame {i}: the banded encoding differs from the whole frame's")
        if i == 0:
            continue  # warm-up
        t_render.append(t1 - t0)
        t_encode.append(t2 - t1)
        t_whole.append(t3 - t2)
        c_render.append(c1 - c0)
        c_encode.append(c2 - c1)
        sizes.append(len(buf))
        if flight is not None:
            sent.append(buf)
        if a.write_set is not None:
            name = f"layout_{i:04d}.png"
            cv2.imwrite(str(a.write_set / name), img)
            frames.append({"image": name, "spheres": [sphere_json(t) for t in truth]})
    ms = lambda xs: 1e3 * float(np.median(xs))  # noqa: E731
    tot = [x + y for x, y in zip(t_render, t_encode, strict=True)]
    ctot = [x + y for x, y in zip(c_render, c_encode, strict=True)]
    what = f"paper scenario, 2 spheres ({a.ranges})" if flight else f"1-5 spheres ({a.ranges})"
    print(
        f"visavoid-sim bench render: {a.frames} frames {cal.width_px}x{cal.height_px}, "
        f"{what}, noise {r.noise_px} DN, blur {r.blur_px} px, one core "
        f"(load average {os.getloadavg()[0]:.2f}; cpu = this thread's CPU time)"
    )
    print(
        f"  render          median {ms(t_render):6.3f} ms wall  {ms(c_render):6.3f} ms cpu   "
        f"p90 {1e3 * np.percentile(t_render, 90):6.3f} ms wall"
    )
    n_bands = enc.bands_encoded + enc.bands_reused
    print(
        f"  encode JPEG q{a.jpeg_quality} median {ms(t_encode):6.3f} ms wall  "
        f"{ms(c_encode):6.3f} ms cpu   ({np.median(sizes) / 1024:.1f} KiB median; banded as "
        f"the simulator does: {enc.bands_reused} of {n_bands} bands reused)"
    )
    print(
        f"  whole-frame encode median {ms(t_whole):6.3f} ms wall   (the same bytes in one "
        f"libjpeg call: banded/whole {np.median(t_encode) / np.median(t_whole):.2f})"
    )
    print(
        f"  render+encode   median {ms(tot):6.3f} ms wall  {ms(ctot):6.3f} ms cpu"
        "   (target <= 2 ms)"
    )
    if flight is not None:
        sc, _ = flight
        t_lazy, unpainted = _render_as_the_simulator(a, sc, flown, sent)
        print(
            f"  render as the simulator does (bands its encoder holds left unpainted: "
            f"{unpainted} of {n_bands}) median {ms(t_lazy):6.3f} ms wall; the same bytes"
        )
    if a.write_set is not None:
        doc = {
            "calibration": str(Path(a.calibration).resolve()),
            "noise_px": a.noise_px,
            "ranges": a.ranges,
            "seed": a.seed,
            "frames": frames,
        }
        (a.write_set / "truth.json").write_text(json.dumps(doc, indent=1))
        print(f"  wrote {len(frames)} frames + truth.json to {a.write_set}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
