"""``visavoid-sim bench campaign``: campaign throughput, paper-length flights.

Flies the paper's scenario with seeds 1..N as one campaign (``visavoid-sim campaign``,
warm flight workers unless ``--cold``) and prints flights per minute, CPU seconds a
flight, and where they went: per program (``cpu_parts_s`` of a warm flight) and the two
loops (the simulator's ``serve_stats.json`` ``cpu_s``; the companion's CPU from its first
to its last frame). The scenario is copied without ``min_realtime_factor``: that criterion
is the machine's, and a flight that misses it draws its report (~3 CPU-s more), so a
loaded machine would measure the report instead of the flight.

    visavoid-sim bench campaign [--flights 8] [--jobs 2] [--cold] [--lockstep-spin-ms MS]

Wall-clock figures are the machine's: compare configurations interleaved in one session.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import tomli_w

from sim.scenarios.scenario import resolve_scenario_path

#: the pass criterion that measures the machine, not the flight
MACHINE_CRITERION = "min_realtime_factor"


def write_flight_only_copy(scenario: str, out_dir: Path) -> Path:
    """Write ``scenario`` (a built-in name or a path) to out_dir without its machine
    criterion, its relative paths (mission, calibration) made absolute -> the copy's path."""
    src = resolve_scenario_path(scenario)
    data = tomllib.loads(src.read_text())
    data.get("pass", {}).pop(MACHINE_CRITERION, None)
    for table, key in ((data, "mission"), (data.get("camera", {}), "calibration")):
        if isinstance(table.get(key), str) and not Path(table[key]).is_absolute():
            table[key] = str((src.parent / table[key]).resolve())
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{src.stem}_bench.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def loop_cpu_s(run_dir: Path) -> tuple[float, float]:
    """(simulator loop, companion loop) CPU seconds of one flown run directory."""
    sim = float(json.loads((run_dir / "serve_stats.json").read_text())["cpu_s"])
    with open(run_dir / "companion" / "frames.csv", newline="") as f:
        cpu = [float(r["cpu_s"]) for r in csv.DictReader(f) if r["cpu_s"] not in ("", "nan")]
    return sim, (cpu[-1] - cpu[0]) if cpu else float("nan")


def summarize(campaign_dir: Path) -> dict:
    """The throughput of a finished bench campaign, and medians of its per-flight CPU."""
    doc = json.loads((campaign_dir / "campaign.json").read_text())
    parts: dict[str, list[float]] = {}
    loops = []
    for r in doc["results"]:
        run = Path(r["run_dir"])
        res = json.loads((run / "result.json").read_text())
        for k, v in (res.get("cpu_parts_s") or {}).items():
            parts.setdefault(k, []).append(float(v))
        loops.append(loop_cpu_s(run))
    return {
        "flights": doc["flights"],
        "flights_passed": doc["flights_passed"],
        "throughput": doc["throughput"],
        "cpu_parts_median_s": {k: statistics.median(v) for k, v in parts.items()},
        "simulator_loop_median_s": statistics.median(s for s, _ in loops),
        "companion_loop_median_s": statistics.median(c for _, c in loops),
    }


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim bench campaign``; returns 0 iff every flight passed."""
    ap = argparse.ArgumentParser(
        prog="visavoid-sim bench campaign", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--scenario", default="paper", help="built-in name or .toml (default paper)")
    ap.add_argument("--flights", type=int, default=8, help="seeds 1..N (default 8)")
    ap.add_argument("--jobs", type=int, default=2, help="flights at a time (default 2)")
    ap.add_argument("--cold", action="store_true", help="fresh processes a flight (no --warm)")
    ap.add_argument("--lockstep-spin-ms", type=float, help="campaign --lockstep-spin-ms")
    ap.add_argument("--out", help="campaign directory (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    if args.flights < 1 or args.jobs < 1:
        ap.error("--flights and --jobs must be >= 1")
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        work = Path(tmp)
        out = Path(args.out) if args.out else work / "campaign"
        scenario = write_flight_only_copy(args.scenario, work)
        cmd = [sys.executable, "-m", "sim.cli", "campaign", str(scenario), "--out", str(out)]
        cmd += ["--seeds", str(args.flights), "--jobs", str(args.jobs)]
        cmd += [] if args.cold else ["--warm"]
        if args.lockstep_spin_ms is not None:
            cmd += ["--lockstep-spin-ms", repr(args.lockstep_spin_ms)]
        rc = subprocess.run(cmd).returncode
        if not (out / "campaign.json").is_file():
            print(f"visavoid-sim bench campaign: the campaign left no result (exit {rc})")
            return 1
        s = summarize(out)
    t = s["throughput"]
    mode = "cold" if args.cold else "warm"
    print(
        f"bench campaign: {s['flights']} flights of {args.scenario}, {mode}, --jobs {args.jobs}: "
        f"{t['flights_per_min']:.1f} flights/min, {t['cpu_s_per_flight']:.2f} CPU-s a flight "
        f"({s['flights_passed']} passed)"
    )
    parts = ", ".join(f"{k} {v:.2f}" for k, v in s["cpu_parts_median_s"].items())
    if parts:
        print(f"  per program (median CPU-s): {parts}")
    print(
        f"  loops (median CPU-s): simulator {s['simulator_loop_median_s']:.2f}, "
        f"companion {s['companion_loop_median_s']:.2f}"
    )
    return 0 if rc == 0 else 1
