"""``visavoid-sim bench companion``: the companion's per-frame latency and the lockstep
real-time factor of the paper flight.

    visavoid-sim bench companion [--scenario paper] [--vehicle-model M] [--keep DIR]

Flies the scenario once with ``visavoid-sim fly`` (lockstep, two processes over
loopback UDP, no report) and reads the flight's own logs:

- per-frame latency, frame received -> setpoint sent (wall clock in the
  companion process), median and p99, and its parts: receive + JPEG decode,
  detection, ``Avoider.step`` (the remainder is own-ship interpolation, the
  setpoint's encode and send);
- the lockstep real-time factor: simulated seconds over the flight's wall-clock
  seconds (the simulator's physics, rendering and encoding plus the companion's
  processing, which alternate in lockstep);
- the lockstep cycle (frame to frame) split into the companion's CPU and its wait for
  the simulator, over the flight and in five phases of it (which side sets the pace).

Targets (the flight issue): <= 2 ms median latency; >= 20x real time.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TARGET_MEDIAN_MS = 2.0
TARGET_RTF = 20.0
#: the flight is split into this many equal runs of frames for the by-phase cycle figures
PHASES = 5


def _col(rows: list[dict], name: str) -> np.ndarray:
    v = np.array([float(r.get(name, "nan") or "nan") for r in rows])
    return v[np.isfinite(v)]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; returns 0 (1 if the flight did not run)."""
    ap = argparse.ArgumentParser(prog="visavoid-sim bench companion", description=__doc__)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--vehicle-model", choices=("jsbsim", "point_mass"))
    ap.add_argument("--keep", help="keep the run directory here")
    args = ap.parse_args(argv)
    tmp = None
    if args.keep:
        out = Path(args.keep)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bench_companion_")
        out = Path(tmp.name)
    cmd = [sys.executable, "-m", "sim.cli", "fly", args.scenario, "--out", str(out), "--no-report"]
    if args.vehicle_model:
        cmd += ["--vehicle-model", args.vehicle_model]
    r = subprocess.run(cmd, capture_output=True, text=True)
    try:
        m = json.loads((out / "metrics.json").read_text())
        with open(out / "companion" / "frames.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError):
        print(r.stdout + r.stderr)
        return 1
    lat = _col(rows, "latency_ms")
    parts = {k: _col(rows, k) for k in ("decode_ms", "detect_ms", "avoid_ms")}

    def q(a: np.ndarray, p: float) -> float:
        return float(np.percentile(a, p)) if len(a) else math.nan

    med, p99 = q(lat, 50), q(lat, 99)
    rtf = float(m["realtime_factor"])
    print(f"companion bench: {args.scenario} ({m.get('vehicle_model')}), {len(lat)} frames")
    met = "met" if med <= TARGET_MEDIAN_MS else "NOT met"
    print(
        f"  latency frame received -> setpoint sent: median {med:.3f} ms, p99 {p99:.3f} ms "
        f"(target <= {TARGET_MEDIAN_MS:g} ms median: {met})"
    )
    for k, a in parts.items():
        print(f"    {k[:-3]:7s} median {q(a, 50):.3f} ms, p99 {q(a, 99):.3f} ms")
    print(
        f"  lockstep real-time factor: {rtf:.2f}x ({m['sim_duration_s']:.1f} s simulated in "
        f"{m['wall_time_s']:.2f} s; target >= {TARGET_RTF:g}x: "
        f"{'met' if rtf >= TARGET_RTF else 'NOT met'})"
    )
    wait = m.get("lockstep_wait_s")
    if wait is not None:
        print(
            f"    of which the simulator waited for the companion {wait:.2f} s and worked "
            f"{m['wall_time_s'] - wait:.2f} s (physics, rendering, encoding, streams)"
        )
    # CPU per frame of each process: what 2 cores must hold for a real-time factor
    # (at 1/frame_period frames per simulated second)
    cpu = _col(rows, "cpu_s")
    try:
        st = json.loads((out / "serve_stats.json").read_text())
        n_frames = max(int(st["frames"]), 1)
        sim_cpu_ms = 1e3 * float(st["cpu_s"]) / n_frames
        spin_ms = 1e3 * float(st.get("lockstep_spin_s", 0.0)) / n_frames
    except (OSError, ValueError, KeyError):
        sim_cpu_ms = spin_ms = math.nan
    comp_cpu_ms = 1e3 * float(cpu[-1] - cpu[0]) / (len(cpu) - 1) if len(cpu) > 1 else math.nan
    print(
        f"  CPU per frame: simulator {sim_cpu_ms:.2f} ms (of which polling for the setpoint "
        f"{spin_ms:.2f} ms), companion {comp_cpu_ms:.2f} ms (sum {sim_cpu_ms + comp_cpu_ms:.2f} "
        f"ms on {os.cpu_count()} cores)"
    )
    # the lockstep cycle, seen from the companion: wall time from one frame's arrival to
    # the next, split into its own CPU time and the time it waited for the simulator
    rx = _col(rows, "received_s")
    if len(rx) > 1 and len(rx) == len(cpu):
        cycle = 1e3 * np.diff(rx)
        busy = 1e3 * np.diff(cpu)
        print(
            f"  lockstep cycle (frame to frame, wall): median {q(cycle, 50):.2f} ms, mean "
            f"{float(cycle.mean()):.2f} ms = companion busy {float(busy.mean()):.2f} + waiting "
            f"for the simulator {float((cycle - busy).mean()):.2f} ms"
        )
        # by flight phase: which side sets the pace changes along the flight (in the paper
        # flight the companion does while the spheres are in view)
        n_meas = np.array([float(r.get("n_meas") or "nan") for r in rows])
        print("    by phase (mean ms a frame; spheres: measured per frame):")
        for a, b in itertools.pairwise(np.linspace(0, len(cycle), PHASES + 1).astype(int)):
            if b <= a:
                continue
            c, u = cycle[a:b], busy[a:b]
            print(
                f"      frames {a:4d}-{b - 1:4d}: cycle {c.mean():.2f} = companion busy "
                f"{u.mean():.2f} + waiting {(c - u).mean():.2f}; spheres "
                f"{np.nanmean(n_meas[a + 1 : b + 1]):.1f}"
            )
    print(f"  flight passed: {m['passed']}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
