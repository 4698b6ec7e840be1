"""``visavoid bench estimators``: the hand-written EKF and filterpy's UKF on the same flights.

Flies the kinematic closed loop (:func:`visavoid.kinematic.fly_paper`: point mass, ideal
pinhole, seeded pixel noise) over the paper's scenario and a clutter set, each with
``--seeds`` seeds, once per estimator (``AvoiderConfig.estimator``), interleaved seed by
seed so that a busy spell of the machine hits both. Per scenario and estimator it prints:

* NEES of each obstacle's track (the one most of its measurements went to) against the
  truth, eᵀP⁻¹e, averaged over the seeds frame by frame (ANEES); the time average of
  that, and the fraction of frames inside the two-sided 95 % χ² bounds for an average
  of M runs, χ²(3M)/M (only frames where the track exists in all M runs);
* flights with a lost track: an obstacle whose track's median NEES over the flight is
  above χ²₃'s 99 % point (11.3), i.e. wrong for most of the flight, not for a few frames
  (in these flights: a track born at the range guess r0 far from the truth, whose
  measurements the birth gate then drops as its outliers; ANEES is dominated by them);
* the smallest separation from any obstacle (worst and mean over seeds; d = 100 ft) and
  the waypoint miss (worst);
* latency: median µs per frame of ``Tracker.step`` (predict, z-test, assignment,
  updates, births) and of the whole ``Avoider.step``, and the UKF / EKF ratios, all
  measured in this run.

The filter is given ``--sigma-px`` (default 3 px, the avoider's default, DESIGN errata 3)
while the detections carry ``--noise-px`` (default 1 px, paper-kinematic's): so flown,
the filter is conservative by design and its NEES sits below the bounds; ``--sigma-px
1`` matches the noise and tests consistency.

The clutter set: the first avoiding leg of the paper (same start, waypoint and speed)
with the layouts below, drawn by ``visavoid-sim layouts random --n 6 --seed 17`` and
copied here as plain data (visavoid does not import ``sim``); ``--layouts FILE ...``
reads other scenario files' ``[[obstacles]]`` centres (position_ft or position_m) on the
same route instead.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from mavlink_bridge.units import FT_TO_M
from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.tracker import ESTIMATORS
from visavoid.kinematic import PAPER_SCENARIO, fly_paper, load_kinematic_scenario, read_obstacles

#: ``visavoid-sim layouts random --n 6 --seed 17`` (paper route): sphere centres, ft, NED
CLUTTER_FT: dict[str, tuple[tuple[float, float, float], ...]] = {
    "layout_0000": (
        (970.4, 11.5, -400.2),
        (1011.0, 25.2, -444.3),
        (1186.9, 73.7, -382.7),
        (1306.9, -24.9, -411.2),
    ),
    "layout_0001": (
        (1144.3, -33.2, -353.6),
        (1033.8, 42.1, -402.4),
        (1483.0, -51.1, -422.4),
        (1382.3, 7.6, -308.2),
    ),
    "layout_0002": ((1094.0, -37.3, -439.7),),
    "layout_0003": ((716.4, 6.4, -388.1), (1472.4, -31.0, -353.1)),
    "layout_0004": ((1287.5, 38.4, -459.3),),
    "layout_0005": ((1084.3, 2.1, -385.1),),
}


#: a track whose median NEES over the flight is above this (χ²₃ 99 %) counts as lost
LOST_NEES = float(chi2.ppf(0.99, 3))


def read_layout(path: str | Path) -> tuple[str, tuple[tuple[float, float, float], ...]]:
    """A scenario file's name and its obstacles' centres (ft, NED): static ones only."""
    name, centres, velocities, _ = read_obstacles(path)
    if any(np.any(w != 0.0) for w in velocities):
        raise SystemExit(f"{path}: moving obstacles: this bench flies static ones")
    if not centres:
        raise SystemExit(f"{path}: no [[obstacles]]")
    return name, tuple(tuple(float(v) for v in c / FT_TO_M) for c in centres)


def fly(estimator: str, obstacles_ft, seed: int, sigma_px: float, noise_px: float) -> dict:
    """One flight: per-frame NEES (frames, obstacles; NaN where the obstacle's track is
    absent), separations, and the µs of every Tracker.step and Avoider.step."""
    tracker_us: list[float] = []
    avoider_us: list[float] = []

    def timed(fn, out):
        def call(*args, **kw):
            t0 = time.perf_counter_ns()
            r = fn(*args, **kw)
            out.append((time.perf_counter_ns() - t0) / 1000.0)
            return r

        return call

    def hook(av: Avoider) -> None:
        av.tracker.step = timed(av.tracker.step, tracker_us)  # type: ignore[method-assign]
        av.step = timed(av.step, avoider_us)  # type: ignore[method-assign]

    cfg = AvoiderConfig.paper(estimator=estimator, sigma_px=sigma_px)
    res = fly_paper(
        seed=seed,
        noise_px=noise_px,
        config=cfg,
        obstacles_ft=obstacles_ft,
        keep_steps=True,
        on_avoider=hook,
    )
    # the steps are the avoider's, in its leg frame: the truth there (NEES is the same)
    truth = [res.log.leg.point_to_leg(np.asarray(o, float) * FT_TO_M) for o in obstacles_ft]
    ids = [o["track_id"] for o in res.metrics["obstacles"]]
    nees = np.full((len(res.log.steps), len(truth)), np.nan)
    for f, step in enumerate(res.log.steps):
        by_id = {tr.track_id: tr for tr in step.tracks}
        for k, tid in enumerate(ids):
            tr = by_id.get(tid)
            if tr is None:
                continue
            e = tr.obstacle_position_ned_m - truth[k]
            nees[f, k] = float(e @ np.linalg.solve(tr.covariance_ned_m2, e))
    med = [np.nanmedian(nees[:, k]) for k in range(len(truth)) if np.isfinite(nees[:, k]).any()]
    seps = [o["min_separation_ft"] for o in res.metrics["obstacles"]]
    miss = res.metrics["waypoint_miss_ft"]
    return {
        "nees": nees,
        "min_sep_ft": min(seps),
        "wp_miss_ft": math.inf if miss is None else miss,
        "n_tracks": res.metrics["n_tracks"],
        "lost": any(m > LOST_NEES for m in med),
        "tracker_us": tracker_us,
        "avoider_us": avoider_us,
    }


def summarise(runs: list[dict]) -> dict:
    """ANEES and bounds over the runs (M seeds) of one scenario and estimator."""
    M = len(runs)
    n_f = max(r["nees"].shape[0] for r in runs)
    n_o = runs[0]["nees"].shape[1]
    stack = np.full((M, n_f, n_o), np.nan)
    for i, r in enumerate(runs):
        stack[i, : r["nees"].shape[0]] = r["nees"]
    full = np.isfinite(stack).all(axis=0)  # (frame, obstacle) seen in every run
    anees = stack.mean(axis=0)[full]
    lo, hi = chi2.ppf([0.025, 0.975], 3 * M) / M
    return {
        "anees": float(anees.mean()) if anees.size else math.nan,
        "anees_median": float(np.median(anees)) if anees.size else math.nan,
        "in_bounds": float(((anees > lo) & (anees < hi)).mean()) if anees.size else math.nan,
        "bounds": (float(lo), float(hi)),
        "min_sep_ft": min(r["min_sep_ft"] for r in runs),
        "mean_sep_ft": float(np.mean([r["min_sep_ft"] for r in runs])),
        "n_lost": sum(1 for r in runs if r["lost"]),
        "n_below_d": sum(1 for r in runs if r["min_sep_ft"] < 100.0),
        "wp_miss_ft": max(r["wp_miss_ft"] for r in runs),
        "n_tracks": float(np.mean([r["n_tracks"] for r in runs])),
        "tracker_us": np.concatenate([r["tracker_us"] for r in runs]),
        "avoider_us": np.concatenate([r["avoider_us"] for r in runs]),
    }


def main(argv: list[str] | None = None) -> int:
    """Fly every scenario x seed x estimator; print the table; 0."""
    ap = argparse.ArgumentParser(
        prog="visavoid bench estimators", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--seeds", type=int, default=10, help="seeds per scenario (default 10)")
    ap.add_argument("--sigma-px", type=float, default=3.0, help="filter's pixel σ (default 3)")
    ap.add_argument("--noise-px", type=float, default=1.0, help="detections' noise σ (default 1)")
    ap.add_argument("--layouts", nargs="*", help="scenario files for the clutter set")
    ap.add_argument("--no-clutter", action="store_true", help="the paper's scenario only")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    paper = load_kinematic_scenario(PAPER_SCENARIO)
    scenarios = {"paper": tuple(tuple(c / FT_TO_M) for c in paper.obstacle_centres_ned_m)}
    if not args.no_clutter:
        if args.layouts:
            scenarios.update(dict(read_layout(p) for p in args.layouts))
        else:
            scenarios.update(CLUTTER_FT)
    seeds = range(1, args.seeds + 1)
    print(
        f"EKF vs UKF: {len(scenarios)} scenarios x {args.seeds} seeds, filter σ "
        f"{args.sigma_px:g} px, noise {args.noise_px:g} px (kinematic closed loop)"
    )
    results: dict[str, dict[str, dict]] = {}
    lo = hi = math.nan
    for name, obstacles in scenarios.items():
        runs: dict[str, list[dict]] = {e: [] for e in ESTIMATORS}
        for seed in seeds:
            for est in ESTIMATORS:  # interleaved: a busy spell hits both
                runs[est].append(fly(est, obstacles, seed, args.sigma_px, args.noise_px))
        results[name] = {e: summarise(r) for e, r in runs.items()}
        lo, hi = results[name]["ekf"]["bounds"]
    hdr = (
        f"{'scenario':12s} {'est':3s} {'ANEES':>8s} {'median':>6s} {'in 95%':>6s} {'lost':>4s}"
        f" {'minsep ft':>9s} {'mean':>6s} {'<d':>3s} {'wp miss':>7s} {'tracks':>6s}"
        f" {'tracker us':>10s} {'avoider us':>10s}"
    )
    print(f"ANEES 95 % bounds for {args.seeds} runs: ({lo:.2f}, {hi:.2f}); 3 = consistent")
    print(hdr)
    agg: dict[str, dict[str, list]] = {e: {"tr": [], "av": [], "anees": []} for e in ESTIMATORS}
    for name, per in results.items():
        for est, s in per.items():
            tr, av = float(np.median(s["tracker_us"])), float(np.median(s["avoider_us"]))
            print(
                f"{name:12s} {est:3s} {s['anees']:8.2f} {s['anees_median']:6.2f}"
                f" {s['in_bounds']:6.0%} {s['n_lost']:4d} {s['min_sep_ft']:9.1f}"
                f" {s['mean_sep_ft']:6.1f} {s['n_below_d']:3d} {s['wp_miss_ft']:7.2f}"
                f" {s['n_tracks']:6.1f} {tr:10.1f} {av:10.1f}"
            )
            agg[est]["tr"].append(s["tracker_us"])
            agg[est]["av"].append(s["avoider_us"])
            agg[est]["anees"].append(s["anees"])
        tr_ratio = np.median(per["ukf"]["tracker_us"]) / np.median(per["ekf"]["tracker_us"])
        av_ratio = np.median(per["ukf"]["avoider_us"]) / np.median(per["ekf"]["avoider_us"])
        print(f"{'':12s} UKF/EKF: tracker {tr_ratio:.2f}x, avoider {av_ratio:.2f}x")
    med = {e: {k: float(np.median(np.concatenate(agg[e][k]))) for k in ("tr", "av")} for e in agg}
    print(
        f"all frames: tracker median EKF {med['ekf']['tr']:.1f} µs, UKF {med['ukf']['tr']:.1f} µs"
        f" ({med['ukf']['tr'] / med['ekf']['tr']:.2f}x); avoider EKF {med['ekf']['av']:.1f} µs,"
        f" UKF {med['ukf']['av']:.1f} µs ({med['ukf']['av'] / med['ekf']['av']:.2f}x)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
