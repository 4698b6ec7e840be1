"""``visavoid-sim campaign``: many regression flights, one verdict.

    visavoid-sim campaign [SCENARIO ...] --out DIR [--seeds N | --seed-list 1,5,9]
                          [--jobs J] [--vehicle-model M] [--report] [--faults P[,P]]

With ``--faults`` every scenario and seed is flown once under each fault preset
(``sim/scenarios/faults``; ``a+b`` flies two together, ``all`` each built-in one), in
``DIR/SCENARIO/PRESET/seed_S``, and ``statistics.by_preset`` in campaign.json gives the
pass rate per preset with its 95 % Wilson interval (printed at the end too).

Flies every scenario (default: all built-in ones) with every seed, each flight
exactly as ``visavoid-sim fly SCENARIO --seed S`` does (its own run directory
``DIR/SCENARIO/seed_S``, lockstep over loopback UDP), ``J`` flights at a time
(default 1: a flight already keeps two cores busy). The seed drives the sensor
noise, so the seeds are a Monte Carlo over what the camera sees. A line per
flight shows progress. Afterwards DIR holds:

- ``campaign.json``: per flight the scenario, seed, verdict, the criteria that
  failed, the causes of a failure (``sim/campaign_stats.py`` CAUSES, decided from
  its logs), its run directory and its key figures (units in the key names); the
  totals; under ``statistics`` the pass rate with its 95 % Wilson interval, the
  distribution of the smallest separation and of the waypoint miss, and the
  failed flights grouped by cause; the command line;
- ``summary.csv``: the same figures, one row per flight;
- ``campaign.png``: every flight's smallest separation, flights sorted by it (no
  per-flight labels, so it reads at 1,000 flights), histograms of the separation
  against the required ``d`` and of the waypoint miss against its limit, and
  the failures per cause;
- ``campaign.html``: the statistics, the figure, the failures by cause (each
  failed flight links to its own ``report.html``: a campaign without
  ``--report`` still draws the report of every flight that failed) and the table.

Exit 0 iff every flight passed (1 otherwise; 2 for bad arguments).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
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
import numpy as np

from sim.campaign_stats import CAUSES, campaign_statistics, classify_failure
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
    metrics: its metrics.json ({} if none); run_dir: where its logs are; wall_s: s;
    source: the scenario as given (name or path; "" if unknown), for the classifier."""

    scenario: str
    seed: int
    passed: bool
    failed: tuple[str, ...]
    metrics: dict
    run_dir: Path
    wall_s: float
    source: str = ""
    #: the fault presets it was flown under (``--faults``; "" for none; "a+b" together)
    preset: str = ""

    def row(self) -> dict:
        """The summary row: scenario, seed, verdict and the SUMMARY_KEYS figures (lists
        of per-obstacle values reduced to the worst: min separation, max otherwise)."""
        out = {"scenario": self.scenario, "seed": self.seed, "passed": self.passed}
        if self.preset:
            out["preset"] = self.preset
        for k in SUMMARY_KEYS:
            v = self.metrics.get(k, math.nan)
            if isinstance(v, list):
                vals = [x for x in v if isinstance(x, int | float)]
                v = (min(vals) if k == "min_separation_m" else max(vals)) if vals else math.nan
            out[k] = v
        out["failed"] = ";".join(self.failed)
        return out

    def limit(self, criterion: str) -> float:
        """The limit of one of the flight's criteria (m for lengths; nan if none)."""
        v = self.metrics.get("criteria", {}).get(criterion, {}).get("limit")
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan

    def causes(self) -> tuple[str, ...]:
        """Why the flight failed (sim.campaign_stats CAUSES; () if it passed)."""
        if self.passed:
            return ()
        if not self.metrics:
            return ("not_flown",)
        if not self.source:
            return ("other",)
        try:
            return classify_failure(self.run_dir, self.source) or ("other",)
        except (OSError, ValueError, KeyError) as e:  # a log too broken to read
            print(f"visavoid-sim campaign: {self.run_dir}: not classified: {e}", file=sys.stderr)
            return ("other",)


def fly_one(
    scenario: str, seed: int, run_dir: Path, extra: list[str], name: str | None = None
) -> FlightResult:
    """Fly one scenario (built-in name or path) with one seed through ``visavoid-sim fly``
    (a subprocess, so flights share nothing) -> its result, read back from its
    metrics.json; ``name``: the scenario's name for the result (default: ``scenario``)."""
    source = scenario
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
        return FlightResult(
            scenario, seed, False, (f"no metrics: {why}",), {}, run_dir, wall, source
        )
    failed = tuple(k for k, c in m.get("criteria", {}).items() if not c.get("ok"))
    passed = bool(m.get("passed")) and r.returncode == 0
    if not passed and not failed:
        failed = (f"fly exit {r.returncode}",)
    return FlightResult(scenario, seed, passed, failed, m, run_dir, wall, source)


def summarize(results: list[FlightResult], out: Path, argv: list[str]) -> dict:
    """Write campaign.json, summary.csv, campaign.png and campaign.html into ``out``;
    returns the campaign.json content."""
    rows = [r.row() for r in results]
    entries = [
        {
            **row,
            "failed": list(r.failed),
            "causes": list(r.causes()),
            "separation_limit_m": r.limit("min_separation_m"),
            "waypoint_limit_m": r.limit("waypoint_miss_m"),
            "run_dir": str(r.run_dir),
            "wall_s": r.wall_s,
        }
        for row, r in zip(rows, results, strict=True)
    ]
    for row, e in zip(rows, entries, strict=True):
        row["causes"] = ";".join(e["causes"])
    doc = {
        "passed": all(r.passed for r in results) and bool(results),
        "flights": len(results),
        "flights_passed": sum(r.passed for r in results),
        "command": ["visavoid-sim", "campaign", *argv],
        "units": "lengths in m (the _m keys), real-time factor in simulated s per wall s",
        "statistics": campaign_statistics(entries),
        "results": entries,
    }
    if any(r.preset for r in results):
        doc["statistics"]["by_preset"] = preset_breakdown(results)
    (out / "campaign.json").write_text(json.dumps(_strict(doc), indent=1))
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["scenario"])
        w.writeheader()
        w.writerows(rows)
    plot_campaign(doc, out / "campaign.png")
    _page(doc, rows, out / "campaign.html")
    return doc


def preset_breakdown(results: list[FlightResult]) -> dict:
    """Pass rate per fault preset (``--faults``): {preset: {flights, passed, pass_rate,
    wilson_95: [lo, hi], failed: [scenario/seed, ...]}}, presets in campaign order."""
    from sim.campaign_stats import wilson_interval

    out: dict[str, dict] = {}
    for r in results:
        d = out.setdefault(r.preset, {"flights": 0, "passed": 0, "failed": []})
        d["flights"] += 1
        d["passed"] += int(r.passed)
        if not r.passed:
            d["failed"].append(f"{r.scenario}/seed_{r.seed}")
    for d in out.values():
        d["pass_rate"] = d["passed"] / d["flights"]
        d["wilson_95"] = list(wilson_interval(d["passed"], d["flights"]))
    return out


def parse_fault_arms(text: str) -> list[str]:
    """``--faults`` -> the campaign's arms: comma-separated, each a preset or several
    joined by '+' (flown together); ``all`` = every built-in preset, one arm each.
    ValueError naming an unknown preset."""
    from sim.faults import parse_preset_list, preset_names

    arms = []
    for arm in (a.strip() for a in text.split(",") if a.strip()):
        if arm == "all":
            arms += preset_names()
            continue
        parse_preset_list(arm.replace("+", ","))
        arms.append(arm)
    if not arms:
        raise ValueError("--faults: give one or more preset names")
    return list(dict.fromkeys(arms))


def _strict(x):
    """NaN/inf -> None, so campaign.json is strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_strict(v) for v in x]
    return x


#: histogram bins per panel (enough for 1,000 flights, few enough for 10)
HIST_BINS = 40
#: marker size of the sorted per-flight plot: large for a few flights, small for many
POINT_SIZE_PT2 = (30.0, 4.0)


def _ft(rows: list[dict], key: str) -> np.ndarray:
    return np.array(
        [r[key] / M_PER_FT if isinstance(r.get(key), int | float) else np.nan for r in rows]
    )


def _histogram(ax, values: np.ndarray, passed: np.ndarray, limits, name: str) -> None:
    """A histogram of one figure per flight (ft), passed and failed stacked, its limits
    marked (``name = value ft``)."""
    fin = np.isfinite(values)
    if fin.any():
        bins = np.histogram_bin_edges(values[fin], bins=HIST_BINS)
        ax.hist(
            [values[fin & passed], values[fin & ~passed]],
            bins=bins, stacked=True, color=["tab:green", "tab:red"], label=["passed", "failed"],
        )  # fmt: skip
    for v in limits:
        ax.axvline(v, color="k", ls="--", lw=1, label=f"{name} = {v:g} ft")
    ax.set_ylabel("flights")
    ax.legend(fontsize=8)


def plot_campaign(doc: dict, path: Path) -> None:
    """The campaign figure from campaign.json content ``doc`` (results need passed,
    min_separation_m, waypoint_miss_m, separation_limit_m, waypoint_limit_m, causes):
    every flight's smallest separation (ft) with flights sorted by it, histograms of the
    separation against the required d and of the waypoint miss against its limit, and
    the failed flights per cause. No per-flight labels: it reads alike at 10 and 1,000."""
    rows = doc["results"]
    st = doc.get("statistics") or {}
    passed = np.array([bool(r.get("passed")) for r in rows], bool)
    sep, miss = _ft(rows, "min_separation_m"), _ft(rows, "waypoint_miss_m")
    d_ft = np.unique(_ft(rows, "separation_limit_m")[np.isfinite(_ft(rows, "separation_limit_m"))])
    w_ft = np.unique(_ft(rows, "waypoint_limit_m")[np.isfinite(_ft(rows, "waypoint_limit_m"))])
    fig, axs = plt.subplots(2, 2, figsize=(12, 8))
    (ax_sorted, ax_sep), (ax_miss, ax_cause) = axs
    # 1. per flight, sorted by separation: x is the flight's rank, not its name
    order = np.argsort(np.where(np.isfinite(sep), sep, np.inf), kind="stable")
    rank = np.arange(1, len(rows) + 1)
    size = POINT_SIZE_PT2[0] if len(rows) <= 100 else POINT_SIZE_PT2[1]
    for ok, colour, label in ((True, "tab:green", "passed"), (False, "tab:red", "failed")):
        sel = passed[order] == ok
        ax_sorted.scatter(rank[sel], sep[order][sel], s=size, c=colour, label=label, zorder=3)
    for d in d_ft:
        ax_sorted.axhline(d, color="k", ls="--", lw=1, label=f"required d = {d:g} ft")
    ax_sorted.set_xlabel("flights, sorted by their smallest separation")
    ax_sorted.set_ylabel("smallest separation from any obstacle (ft)")
    ax_sorted.legend(fontsize=8, loc="lower right")
    # 2. histogram of the smallest separation against d
    below = st.get("flights_below_d", 0)
    _histogram(ax_sep, sep, passed, d_ft, "d")
    ax_sep.set_title(f"smallest separation: {below} of {len(rows)} flights below d", fontsize=9)
    ax_sep.set_xlabel("smallest separation from any obstacle (ft)")
    # 3. histogram of the waypoint miss against its limit
    over = st.get("flights_over_waypoint_limit", 0)
    _histogram(ax_miss, miss, passed, w_ft, "limit")
    ax_miss.set_title(f"waypoint miss: {over} of {len(rows)} flights over the limit", fontsize=9)
    ax_miss.set_xlabel("waypoint miss (ft)")
    # 4. failures per cause (a flight may have several)
    by = st.get("failures_by_cause", {})
    names = [c for c in by if by[c]["count"]]
    counts = [by[c]["count"] for c in names]
    ax_cause.barh(range(len(names)), counts, color="tab:red")
    ax_cause.set_yticks(range(len(names)), [c.replace("_", " ") for c in names], fontsize=8)
    ax_cause.invert_yaxis()
    for i, n in enumerate(counts):
        ax_cause.text(n, i, f" {n}", va="center", fontsize=8)
    ax_cause.set_xlabel("failed flights with this cause (a flight may have several)")
    ax_cause.set_title(f"{int(np.sum(~passed))} failed flights by cause", fontsize=9)
    if not names:
        ax_cause.text(0.5, 0.5, "no failures", ha="center", transform=ax_cause.transAxes)
    for ax in axs.flat:
        ax.grid(alpha=0.3)
    lo, hi = st.get("pass_rate_interval", [math.nan, math.nan])
    lo, hi = (math.nan if v is None else v for v in (lo, hi))
    fig.suptitle(
        f"campaign: {int(passed.sum())}/{len(rows)} flights passed "
        f"({100 * passed.mean() if len(rows) else math.nan:.1f} %, "
        f"95 % Wilson interval {100 * lo:.1f}-{100 * hi:.1f} %)",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _href(run_dir: str, base: Path) -> tuple[str, str]:
    """(link, label) of a flight's page: its report.html if drawn, else its metrics.json;
    relative to the campaign directory where it can be."""
    run = Path(run_dir)
    page = "report.html" if (run / "report.html").is_file() else "metrics.json"
    try:
        href = (run / page).relative_to(base)
    except ValueError:
        href = (run / page).resolve()
    return html.escape(str(href)), page


def _page(doc: dict, rows: list[dict], path: Path) -> None:
    cols = list(rows[0]) if rows else []
    st = doc.get("statistics") or {}

    def cell(v) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.3f}"
        return html.escape(str(v))

    def link(res: dict) -> str:  # the flight's report if drawn, else its metrics
        href, page = _href(res["run_dir"], path.parent)
        return f"<td><a href='{href}'>{page}</a></td>"

    body = "".join(
        "<tr>" + "".join(f"<td>{cell(row[c])}</td>" for c in cols) + link(res) + "</tr>"
        for row, res in zip(rows, doc["results"], strict=True)
    )
    lo, hi = (math.nan if v is None else v for v in st.get("pass_rate_interval", [None, None]))
    sep = st.get("min_separation_m") or {}
    miss = st.get("waypoint_miss_m") or {}
    stats = (
        f"<p><b>Pass rate {doc['flights_passed']}/{doc['flights']}"
        f" = {100 * (st.get('pass_rate') or 0):.1f} %</b>, 95 % Wilson score interval "
        f"<b>{100 * lo:.1f} % – {100 * hi:.1f} %</b>. "
        f"Smallest separation: worst {sep.get('min', math.nan) / M_PER_FT:.1f} ft, "
        f"median {sep.get('median', math.nan) / M_PER_FT:.1f} ft; "
        f"{st.get('flights_below_d', 0)} flights below d. Waypoint miss: median "
        f"{miss.get('median', math.nan) / M_PER_FT:.1f} ft, worst "
        f"{miss.get('max', math.nan) / M_PER_FT:.1f} ft; "
        f"{st.get('flights_over_waypoint_limit', 0)} flights over the limit.</p>"
    )
    by_flight = {f"{r['scenario']} seed {r['seed']}": r for r in doc["results"]}
    causes = []
    for c, g in st.get("failures_by_cause", {}).items():
        links = ", ".join(
            f"<a href='{_href(by_flight[f]['run_dir'], path.parent)[0]}'>{html.escape(f)}</a>"
            if f in by_flight
            else html.escape(f)
            for f in g["flights"]
        )
        causes.append(
            f"<tr><th id='cause-{html.escape(c)}'>{html.escape(c)}</th><td>{g['count']}</td>"
            f"<td>{html.escape(g['definition'] or CAUSES.get(c, ''))}</td><td>{links}</td></tr>"
        )
    failures = (
        "<h2>Failures by cause</h2><p>Decided from each failed flight's logs by "
        "<code>sim/campaign_stats.py</code>; a flight may have several causes. Each flight "
        "links to its own report.</p><table><tr><th>cause</th><th>flights</th>"
        "<th>definition</th><th>failed flights</th></tr>" + "".join(causes) + "</table>"
        if causes
        else "<h2>Failures by cause</h2><p>No flight failed.</p>"
    )
    verdict = "PASSED" if doc["passed"] else "FAILED"
    path.write_text(
        "<!doctype html><meta charset='utf-8'><title>visavoid campaign</title>"
        "<style>body{font-family:sans-serif}td,th{padding:2px 8px;border-bottom:1px solid #ddd;"
        "vertical-align:top;text-align:left}</style>"
        f"<h1>Campaign {verdict}: {doc['flights_passed']}/{doc['flights']} flights</h1>"
        f"<p><code>{html.escape(' '.join(doc['command']))}</code></p>{stats}"
        "<img src='campaign.png' alt='separation, waypoint miss and failure causes'>"
        f"{failures}<h2>Flights</h2>"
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
    ap.add_argument(
        "--faults",
        help="fault presets (sim/scenarios/faults): every flight is flown under each, "
        "PRESET[,PRESET] ('a+b' together; 'all' every one); the summary breaks the pass "
        "rate down by preset",
    )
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
    try:
        arms = parse_fault_arms(args.faults) if args.faults else [""]
    except ValueError as e:
        print(f"visavoid-sim campaign: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = [] if args.report else ["--report-if-failed"]
    if args.vehicle_model:
        extra += ["--vehicle-model", args.vehicle_model]
    plan = [
        (g, s, out / n / a / f"seed_{s}" if a else out / n / f"seed_{s}", n, a)
        for g, n in names.items()
        for a in arms
        for s in seeds
    ]
    print(
        f"visavoid-sim campaign: {len(plan)} flights "
        f"({len(names)} scenarios x {len(seeds)} seeds"
        + (f" x {len(arms)} fault presets" if args.faults else "")
        + f") -> {out}"
    )
    results: list[FlightResult] = []

    def run(item):
        g, s, run_dir, n, a = item
        faults = ["--faults", a.replace("+", ",")] if a else []
        r = fly_one(g, s, run_dir, extra + faults, name=n)
        return dataclasses.replace(r, preset=a) if a else r

    with ThreadPoolExecutor(args.jobs) as pool:
        for k, r in enumerate(pool.map(run, plan), start=1):
            results.append(r)
            row = r.row()
            print(
                f"  [{k}/{len(plan)}] {r.scenario}{' [' + r.preset + ']' if r.preset else ''} "
                f"seed {r.seed}: "
                f"{'PASSED' if r.passed else 'FAILED ' + ','.join(r.failed)}  "
                f"min sep {row['min_separation_m'] / M_PER_FT:.1f} ft, "
                f"est. error {row['estimation_error_at_closest_m'] / M_PER_FT:.2f} ft "
                f"({r.wall_s:.1f} s)",
                flush=True,
            )
    doc = summarize(results, out, argv)
    for a, d in doc["statistics"].get("by_preset", {}).items():
        lo, hi = d["wilson_95"]
        print(
            f"  preset {a}: {d['passed']}/{d['flights']} passed "
            f"({100 * d['pass_rate']:.1f} %, 95 % Wilson {100 * lo:.1f}-{100 * hi:.1f} %)"
        )
    print(
        f"visavoid-sim campaign: {doc['flights_passed']}/{doc['flights']} passed; "
        f"summary {out / 'campaign.html'}"
    )
    return 0 if doc["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
