"""``visavoid bench avoider``: µs per ``Avoider.step`` with 0, 2 and 10 tracks, and while
avoiding.

Each case flies a straight pass at 15 m/s past n obstacles spread over the field of
view (n tracks, each measured every frame, 1 px seeded noise), and times every step
after a warm-up with ``time.perf_counter_ns``. Prints median and p99 per case.
The avoiding case flies a point mass through a cluster of three spheres ahead, with
the avoider's command applied, and times the frames in which an obstacle is critical,
with ``aim_search`` on and off in the same run (their ratio is the figure to quote).
Run it on an otherwise idle core for figures worth quoting.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.types import OwnShipState, PixelMeasurement


def run_case(n_tracks: int, n_steps: int, seed: int = 0) -> np.ndarray:
    """Time n_steps avoider steps with n_tracks obstacles in view; returns µs per step."""
    rng = np.random.default_rng(seed)
    cam = CameraModel.from_hfov(640, 480, 60.0)
    az = np.linspace(-20.0, 20.0, n_tracks) if n_tracks > 1 else np.zeros(n_tracks)
    el = np.linspace(-12.0, 12.0, n_tracks)[::-1] if n_tracks > 1 else np.zeros(n_tracks)
    rng_m = 6000.0  # far enough that a long pass keeps every obstacle in view
    av = Avoider(AvoiderConfig(r0_guess_m=rng_m, sigma_r_m=300.0), cam)
    obs = np.array(
        [
            rng_m * np.array([1.0, np.tan(np.radians(a)), np.tan(np.radians(e))])
            for a, e in zip(az, el, strict=True)
        ]
    ).reshape(-1, 3)
    vel = np.array([15.0, 0.0, 0.0])
    acc = np.zeros(3)
    R = np.eye(3)
    wp = np.array([1000.0, 0.0, 0.0])
    dt = 1.0 / 30.0
    warm = 20
    out = np.empty(n_steps)
    for k in range(n_steps + warm):
        t = k * dt
        pos = vel * t
        meas = []
        if n_tracks:
            uv = cam.project(obs - pos) + rng.normal(0.0, 1.0, (n_tracks, 2))
            meas = [PixelMeasurement(float(u), float(v)) for u, v in uv if cam.pixel_in_image(u, v)]
        own = OwnShipState(t, pos, vel, acc, R)
        t0 = time.perf_counter_ns()
        av.step(own, meas, wp)
        t1 = time.perf_counter_ns()
        if k >= warm:
            out[k - warm] = (t1 - t0) / 1000.0
    if n_tracks and len(av.tracker.tracks) != n_tracks:
        print(f"  note: {len(av.tracker.tracks)} tracks for {n_tracks} obstacles", file=sys.stderr)
    return out


def run_avoiding(aim_search: bool, seed: int = 0) -> np.ndarray:
    """Time the avoider's steps while an obstacle is critical: a point mass at 15 m/s
    flies through three spheres 150-190 m ahead (1 px noise, tracks started at the true
    range); returns µs per critical step."""
    rng = np.random.default_rng(seed)
    cam = CameraModel.from_hfov(640, 480, 60.0)
    obs = np.array([[150.0, 3.0, 2.0], [175.0, -30.0, 0.0], [190.0, 35.0, -4.0]])
    av = Avoider(AvoiderConfig(r0_guess_m=160.0, sigma_r_m=30.0, aim_search=aim_search), cam)
    pos, vel, acc = np.zeros(3), np.array([15.0, 0.0, 0.0]), np.zeros(3)
    wp = np.array([500.0, 0.0, 0.0])
    dt, out = 1.0 / 30.0, []
    for k in range(int(12.0 / dt)):
        X = obs - pos
        ahead = X[:, 0] > 1.0
        meas = []
        if ahead.any():
            uv = cam.project(X[ahead]) + rng.normal(0.0, 1.0, (int(ahead.sum()), 2))
            meas = [PixelMeasurement(float(u), float(v)) for u, v in uv if cam.pixel_in_image(u, v)]
        t0 = time.perf_counter_ns()
        step = av.step(OwnShipState(k * dt, pos, vel, acc, np.eye(3)), meas, wp)
        t1 = time.perf_counter_ns()
        if step.critical_track_id is not None:
            out.append((t1 - t0) / 1000.0)
        acc = step.accel_cmd_ned_m_s2
        pos, vel = pos + vel * dt + 0.5 * acc * dt * dt, vel + acc * dt
    return np.asarray(out)


def main(argv: list[str] | None = None) -> int:
    """Print median and p99 µs per Avoider.step for 0, 2, 10 tracks."""
    ap = argparse.ArgumentParser(prog="visavoid bench avoider", description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2000, help="timed steps per case (default 2000)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    print(
        "Avoider.step, µs per call (one frame: predict, z-test, assign, update, criteria, guidance)"
    )
    for n in (0, 2, 10):
        us = run_case(n, args.steps)
        print(
            f"  {n:2d} tracks: median {np.median(us):7.1f} µs   p99 {np.percentile(us, 99):7.1f} µs"
            f"   ({args.steps} steps)"
        )
    rounds = {True: [], False: []}
    for _ in range(3):  # interleaved, so that a busy spell hits both
        for on in (True, False):
            rounds[on].append(run_avoiding(on))
    med = {on: float(np.median(np.concatenate(r))) for on, r in rounds.items()}
    for on in (True, False):
        us = np.concatenate(rounds[on])
        print(
            f"  avoiding, aim_search {'on ' if on else 'off'}: median {med[on]:7.1f} µs"
            f"   p99 {np.percentile(us, 99):7.1f} µs   ({len(us)} critical steps)"
        )
    print(f"  aim_search on / off: {med[True] / med[False]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
