"""``visavoid-sim campaign``: many regression flights, one verdict.

    visavoid-sim campaign [SCENARIO ...] --out DIR [--seeds N | --seed-list 1,5,9]
                          [--jobs J] [--vehicle-model M] [--report]

Flies every scenario (default: all built-in ones) with every seed, each flight
exactly as ``visavoid-sim fly SCENARIO --seed S`` does (its own run directory
``DIR/SCENARIO/seed_S``, lockstep over loopback UDP), ``J`` flights at a time
(default 1: a flight already keeps two cores busy). The seed drives the sensor
noise, so the seeds are a Monte Carlo over what the camera sees. A line per
flight shows progress. Afterwards DIR holds:

- ``campaign.json``: per flight the scenario, seed, verdict, the criteria that
  failed, its run directory and its key figures (units in the key names); the
  totals; the command line;
- ``summary.csv``: the same figures, one row per flight;
- ``campaign.png``: each flight's smallest separation from any obstacle against
  the scenario's required ``d``, and its largest estimation error at closest
  approach, by scenario;
- ``campaign.html``: the table and the figure, to open in a browser.

Exit 0 iff every flight passed (1 otherwise; 2 for bad arguments).
"""

from __future__ import annotations

import argparse
import csv
import html
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from sim.scenario import SCENARIO_DIR, ScenarioError, load_scenario

M_PER_FT = 0.3048
#: the figures of each flight carried into the summary (metrics.json keys)
SUMMARY_KEYS = (
    "min_separation_m",
    "waypoint_miss_m",
    "final_position_error_m",
    "estimation_error_at_closest_m",
    "association_errors",
    "realtime_factor",
    "lockstep_stalls",
)


@dataclass(frozen=True)
class FlightResult:
    """One flight of the campaign. passed: the flight's own verdict (False if it did not
    run); failed: names of the criteria that failed (or why it did not run);
    metrics: its metrics.json ({} if none); run_dir: where its logs are; wall_s: s."""

    scenario: str
    seed: int
    passed: bool
    failed: tuple[str, ...]
    metrics: dict
    run_dir: Path
    wall_s: float

    def row(self) -> dict:
        """The summary row: scenario, seed, verdict and the SUMMARY_KEYS figures (lists
        of per-obstacle values reduced to the worst: min separation, max otherwise)."""
        out = {"scenario": self.scenario, "seed": self.seed, "passed": self.passed}
        for k in SUMMARY_KEYS:
            v = self.metrics.get(k, math.nan)
            if isinstance(v, list):
                vals = [x for x in v if isinstance(x, int | float)]
                v = (min(vals) if k == "min_separation_m" else max(vals)) if vals else math.nan
            out[k] = v
        out["failed"] = ";".join(self.failed)
        return out


def fly_one(
    scenario: str, seed: int, run_dir: Path, extra: list[str], name: str | None = None
) -> FlightResult:
    """Fly one scenario (built-in name or path) with one seed through ``visavoid-sim fly``
    (a subprocess, so flights share nothing) -> its result, read back from its
    metrics.json; ``name``: the scenario's name for the result (default: ``scenario``)."""
    cmd = [sys.executable, "-m", "sim.cli", "fly", scenario, "--out", str(run_dir)]
    cmd += ["--seed", str(seed), *extra]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    scenario = name or scenario
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "fly.out").write_text(r.stdout + r.stderr)
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        why = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        return FlightResult(scenario, seed, False, (f"no metrics: {why}",), {}, run_dir, wall)
    failed = tuple(k for k, c in m.get("criteria", {}).items() if not c.get("ok"))
    passed = bool(m.get("passed")) and r.returncode == 0
    if not passed and not failed:
        failed = (f"fly exit {r.returncode}",)
    return FlightResult(scenario, seed, passed, failed, m, run_dir, wall)


def summarize(results: list[FlightResult], out: Path, argv: list[str]) -> dict:
    """Write campaign.json, summary.csv, campaign.png and campaign.html into ``out``;
    returns the campaign.json content."""
    rows = [r.row() for r in results]
    doc = {
        "passed": all(r.passed for r in results) and bool(results),
        "flights": len(results),
        "flights_passed": sum(r.passed for r in results),
        "command": ["visavoid-sim", "campaign", *argv],
        "units": "lengths in m (the _m keys), real-time factor in simulated s per wall s",
        "results": [
            {**row, "failed": list(r.failed), "run_dir": str(r.run_dir), "wall_s": r.wall_s}
            for row, r in zip(rows, results, strict=True)
        ],
    }
    (out / "campaign.json").write_text(json.dumps(doc, indent=1))
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["scenario"])
        w.writeheader()
        w.writerows(rows)
    _plot(results, out / "campaign.png")
    _page(doc, rows, out / "campaign.html")
    return doc


def _plot(results: list[FlightResult], path: Path) -> None:
    names = sorted({r.scenario for r in results})
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, name in enumerate(names):
        rs = [r for r in results if r.scenario == name]
        sep = [r.row()["min_separation_m"] / M_PER_FT for r in rs]
        est = [r.row()["estimation_error_at_closest_m"] / M_PER_FT for r in rs]
        colours = ["tab:green" if r.passed else "tab:red" for r in rs]
        x = [i + 0.08 * (k - (len(rs) - 1) / 2) for k in range(len(rs))]
        ax1.scatter(x, sep, c=colours, zorder=3)
        ax2.scatter(x, est, c=colours, zorder=3)
        limit = rs[0].metrics.get("criteria", {}).get("min_separation_m", {}).get("limit")
        if isinstance(limit, int | float):
            ax1.hlines(limit / M_PER_FT, i - 0.4, i + 0.4, colors="k", linestyles="--")
    for ax, title in (
        (ax1, "smallest separation from any obstacle (ft); dashed: required d"),
        (ax2, "largest estimation error at closest approach (ft)"),
    ):
        ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"campaign: {sum(r.passed for r in results)}/{len(results)} flights passed "
        "(green passed, red failed)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _page(doc: dict, rows: list[dict], path: Path) -> None:
    cols = list(rows[0]) if rows else []

    def cell(v) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.3f}"
        return html.escape(str(v))

    def link(res: dict) -> str:  # the flight's report if drawn, else its metrics
        run = Path(res["run_dir"])
        page = "report.html" if (run / "report.html").is_file() else "metrics.json"
        try:
            href = (run / page).relative_to(path.parent)
        except ValueError:
            href = (run / page).resolve()
        return f"<td><a href='{html.escape(str(href))}'>{page}</a></td>"

    body = "".join(
        "<tr>" + "".join(f"<td>{cell(row[c])}</td>" for c in cols) + link(res) + "</tr>"
        for row, res in zip(rows, doc["results"], strict=True)
    )
    verdict = "PASSED" if doc["passed"] else "FAILED"
    path.write_text(
        "<!doctype html><meta charset='utf-8'><title>visavoid campaign</title>"
        "<style>body{font-family:sans-serif}td,th{padding:2px 8px;border-bottom:1px solid #ddd}"
        "</style>"
        f"<h1>Campaign {verdict}: {doc['flights_passed']}/{doc['flights']} flights</h1>"
        f"<p><code>{html.escape(' '.join(doc['command']))}</code></p>"
        "<img src='campaign.png' alt='separation and estimation error per flight'>"
        "<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "<th>run</th></tr>"
        f"{body}</table>"
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``campaign`` command line."""
    ap = argparse.ArgumentParser(prog="visavoid-sim campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="*", help="built-in names or .toml paths (default: all)")
    ap.add_argument("--out", required=True, help="campaign directory (created)")
    seeds = ap.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, default=3, help="seeds 1..N (default 3)")
    seeds.add_argument("--seed-list", help="comma-separated seeds, e.g. 1,5,9")
    ap.add_argument("--jobs", type=int, default=1, help="flights at a time (default 1)")
    ap.add_argument("--vehicle-model", choices=("jsbsim", "point_mass"))
    ap.add_argument("--report", action="store_true", help="also draw each flight's report")
    return ap


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim campaign``; returns 0 iff every flight passed."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    given = args.scenarios or sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    try:
        seeds = (
            [int(s) for s in args.seed_list.split(",")]
            if args.seed_list
            else list(range(1, args.seeds + 1))
        )
    except ValueError:
        print(
            f"visavoid-sim campaign: --seed-list: not integers: {args.seed_list!r}", file=sys.stderr
        )
        return 2
    if not seeds or args.jobs < 1:
        print("visavoid-sim campaign: need at least one seed and --jobs >= 1", file=sys.stderr)
        return 2
    names: dict[str, str] = {}  # as given -> scenario name; every one loads before a flight
    for g in dict.fromkeys(given):
        try:
            names[g] = load_scenario(g).name
        except ScenarioError as e:
            print(f"visavoid-sim campaign: {e}", file=sys.stderr)
            return 2
    if len(set(names.values())) < len(names):
        print("visavoid-sim campaign: two scenarios share a name", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = [] if args.report else ["--no-report"]
    if args.vehicle_model:
        extra += ["--vehicle-model", args.vehicle_model]
    plan = [(g, s, out / n / f"seed_{s}", n) for g, n in names.items() for s in seeds]
    print(
        f"visavoid-sim campaign: {len(plan)} flights "
        f"({len(names)} scenarios x {len(seeds)} seeds) -> {out}"
    )
    results: list[FlightResult] = []

    def run(item):
        g, s, run_dir, n = item
        return fly_one(g, s, run_dir, extra, name=n)

    with ThreadPoolExecutor(args.jobs) as pool:
        for k, r in enumerate(pool.map(run, plan), start=1):
            results.append(r)
            row = r.row()
            print(
                f"  [{k}/{len(plan)}] {r.scenario} seed {r.seed}: "
                f"{'PASSED' if r.passed else 'FAILED ' + ','.join(r.failed)}  "
                f"min sep {row['min_separation_m'] / M_PER_FT:.1f} ft, "
                f"est. error {row['estimation_error_at_closest_m'] / M_PER_FT:.2f} ft "
                f"({r.wall_s:.1f} s)",
                flush=True,
            )
    doc = summarize(results, out, argv)
    print(
        f"visavoid-sim campaign: {doc['flights_passed']}/{doc['flights']} passed; "
        f"summary {out / 'campaign.html'}"
    )
    return 0 if doc["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
