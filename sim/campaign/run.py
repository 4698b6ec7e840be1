"""``visavoid-sim campaign``: many regression flights, one verdict.

    visavoid-sim campaign [SCENARIO ...] --out DIR [--seeds N | --seed-list 1,5,9]
                          [--layouts N [--layout-seed S]] [--jobs J] [--report]
                          [--executor local | --executor dask [--scheduler tcp://HOST:PORT]]
                          [--vehicle-model M] [--faults P[,P]] [--resume]

With ``--faults`` every scenario and seed is flown once under each fault preset
(``sim/scenarios/faults``; ``a+b`` flies two together, ``all`` each built-in one), in
``DIR/SCENARIO/faults_PRESET/seed_S``, and ``statistics.by_factor.faults`` in
campaign.json gives the pass rate per preset with its 95 % Wilson interval.

Flies the product of its factors (``sim/campaign/plan.py``): every scenario (default:
all built-in ones; ``--layouts N``: also N random layouts of the generator) with every
seed (and every value of any further factor), each flight exactly as ``visavoid-sim fly
SCENARIO --seed S`` does (its own run directory ``DIR/SCENARIO/seed_S``, lockstep over
loopback UDP). Where the flights run is the executor (``sim/campaign/executors.py``): ``local``,
``J`` at a time on this machine (default 1: a flight already keeps two cores busy), or
``dask``, one task per flight on a dask.distributed cluster whose workers write the
run directories under DIR. The seed drives the sensor noise, so the seeds are a Monte
Carlo over what the camera sees. A progress bar (plain lines when stdout is not a
terminal) shows the flights done, the running pass rate and an ETA. ``DIR/plan.json``
records the flights; ``--resume`` continues an interrupted campaign without losing
or repeating a flight. Afterwards DIR holds:

- ``campaign.json``: per flight the scenario, seed, verdict, the criteria that
  failed, the causes of a failure (``sim/campaign/stats.py`` CAUSES, decided from
  its logs), its run directory and its key figures (units in the key names); the
  totals; under ``statistics`` the pass rate with its 95 % Wilson interval, the
  distribution of the smallest separation and of the waypoint miss, the failed
  flights grouped by cause, the pass rate by each factor's value (``by_factor``)
  and the infrastructure failures (apart: no verdict); per flight also its host,
  attempt, wall and CPU seconds; the command line;
- ``summary.csv``: the same figures, one row per flight;
- ``campaign.png``: every flight's smallest separation, flights sorted by it (no
  per-flight labels, so it reads at 1,000 flights), histograms of the separation
  against the required ``d`` and of the waypoint miss against its limit, and
  the failures per cause;
- ``campaign.html``: the statistics, the figure, the failures by cause (each
  failed flight links to its own ``report.html``: a campaign without
  ``--report`` still draws the report of every flight that failed) and the table.

Exit 0 iff every flight passed (1 otherwise; 2 for bad arguments; 3 incomplete).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavlink_bridge.units import FT_TO_M
from sim.campaign.executors import (
    FlightSpec,
    OutNotWritableError,
    SchedulerLostError,
    fly_flight,
    make_executor,
    strict_json,
)
from sim.campaign.page import plot_campaign, write_page
from sim.campaign.plan import (
    PLAN_FILE,
    Factor,
    PlanError,
    plan_flights,
    read_plan,
    split_done,
    write_plan,
)
from sim.campaign.progress import Progress
from sim.campaign.stats import (
    campaign_statistics,
    classify_failure,
    pass_rates_by_factor,
)
from sim.flights.fly import spin_ms_error
from sim.scenarios.scenario import SCENARIO_DIR, ScenarioError, load_scenario

#: a campaign flight's simulator blocks at once for its setpoint (serve's default polls for
#: 3 ms first): with a flight per core, the poll burns CPU another flight's processes
#: want. Same figures; 0.3-0.6 CPU-s less a paper flight (docs/performance.md, session 14)
CAMPAIGN_LOCKSTEP_SPIN_MS = 0.0

#: the figures of each flight carried into the summary (metrics.json keys)
SUMMARY_KEYS = (
    "min_separation_m",
    "waypoint_miss_m",
    "final_position_error_m",
    "estimation_error_at_closest_m",
    "velocity_error_at_closest_m_s",  # moving obstacles: NaN for logs without obs_vel_*
    "association_errors",
    "realtime_factor",
    "lockstep_stalls",
)


@dataclass(frozen=True)
class FlightResult:
    """One flight of the campaign. passed: the flight's own verdict (False if it did not
    run); failed: names of the criteria that failed (or why it did not run);
    metrics: its metrics.json ({} if none); run_dir: where its logs are; wall_s, cpu_s:
    the flight's wall and CPU seconds (fly and both its processes); source: the scenario
    as given (name or path; "" if unknown), for the classifier; key: its key in the plan;
    factors: the sweep's (factor, value) pairs; host, attempt: where it flew and which
    attempt it was (sim/campaign/executors.py); infrastructure_failure: it could not be flown
    (its worker died on every attempt), no verdict of its own."""

    scenario: str
    seed: int
    passed: bool
    failed: tuple[str, ...]
    metrics: dict
    run_dir: Path
    wall_s: float
    source: str = ""
    key: str = ""
    factors: tuple[tuple[str, str], ...] = ()
    host: str = ""
    attempt: int = 1
    infrastructure_failure: bool = False
    cpu_s: float = math.nan

    @classmethod
    def from_outcome(cls, d: dict) -> FlightResult:
        """A flight's outcome (``sim.campaign.executors.fly_flight``; its result.json) -> result."""

        def num(x) -> float:
            return float(x) if isinstance(x, int | float) else math.nan

        return cls(
            scenario=d["scenario"],
            seed=int(d["seed"]),
            passed=bool(d["passed"]),
            failed=tuple(d.get("failed", ())),
            metrics=d.get("metrics") or {},
            run_dir=Path(d["run_dir"]),
            wall_s=num(d.get("wall_s")),
            source=d.get("source", ""),
            key=d.get("key", ""),
            factors=tuple((str(k), str(v)) for k, v in (d.get("factors") or {}).items()),
            host=str(d.get("host", "")),
            attempt=int(d.get("attempt") or 0),
            infrastructure_failure=bool(d.get("infrastructure_failure")),
            cpu_s=num(d.get("cpu_s")),
        )

    def row(self) -> dict:
        """The summary row: scenario, any further sweep factor, seed, verdict and the
        SUMMARY_KEYS figures (lists of per-obstacle values reduced to the worst: min
        separation, max otherwise), the failed criteria, host and attempt."""
        out = {"scenario": self.scenario}
        out.update((k, v) for k, v in self.factors if k not in ("scenario", "seed"))
        out.update(seed=self.seed, passed=self.passed)
        for k in SUMMARY_KEYS:
            v = self.metrics.get(k, math.nan)
            if isinstance(v, list):
                vals = [x for x in v if isinstance(x, int | float)]
                v = (min(vals) if k == "min_separation_m" else max(vals)) if vals else math.nan
            out[k] = v
        out["failed"] = ";".join(self.failed)
        out.update(
            host=self.host, attempt=self.attempt, infrastructure_failure=self.infrastructure_failure
        )
        return out

    def limit(self, criterion: str) -> float:
        """The limit of one of the flight's criteria (m for lengths; nan if none)."""
        v = self.metrics.get("criteria", {}).get(criterion, {}).get("limit")
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan

    def causes(self) -> tuple[str, ...]:
        """Why the flight failed (sim.campaign.stats CAUSES; () if it passed, and for an
        infrastructure failure, which is not a failure of the flight)."""
        if self.passed or self.infrastructure_failure:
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
    here, exactly as a campaign flight (``sim.campaign.executors.fly_flight``: a subprocess, so
    flights share nothing) -> its result; ``name``: the scenario's name for the result
    (default: ``scenario``)."""
    name = name or scenario
    spec = FlightSpec(
        key=f"{name} seed {seed}",
        source=scenario,
        name=name,
        seed=int(seed),
        factors=(("scenario", name), ("seed", str(seed))),
        run_dir=str(Path(run_dir).resolve()),
        fly_args=tuple(extra),
    )
    return FlightResult.from_outcome(fly_flight(spec))


def throughput(flown: list[FlightResult], wall_s: float, where: str) -> dict:
    """This session's throughput: the flights flown (not taken from an earlier session),
    the wall s from the first submission to the last result, flights per minute, and per
    flight the mean CPU s (fly and the two processes it waited for) and wall s."""
    cpu = [r.cpu_s for r in flown if math.isfinite(r.cpu_s)]
    wall = [r.wall_s for r in flown if math.isfinite(r.wall_s)]
    return {
        "executor": where,
        "flights": len(flown),
        "wall_s": wall_s,
        "flights_per_min": 60.0 * len(flown) / wall_s if flown and wall_s > 0 else math.nan,
        "cpu_s_per_flight": float(np.mean(cpu)) if cpu else math.nan,
        "wall_s_per_flight": float(np.mean(wall)) if wall else math.nan,
    }


def summarize(
    results: list[FlightResult],
    out: Path,
    argv: list[str],
    complete: bool = True,
    throughput: dict | None = None,
) -> dict:
    """Write campaign.json, summary.csv, campaign.png and campaign.html into ``out``;
    returns the campaign.json content. The statistics are over the flights that flew to
    a verdict; infrastructure failures are listed apart. ``complete``: every planned
    flight is in ``results`` (False: an interrupted campaign, to be resumed)."""
    rows = [r.row() for r in results]
    entries = [
        {
            **row,
            "key": r.key,
            "factors": dict(r.factors),
            "failed": list(r.failed),
            "causes": list(r.causes()),
            "separation_limit_m": r.limit("min_separation_m"),
            "waypoint_limit_m": r.limit("waypoint_miss_m"),
            "run_dir": str(r.run_dir),
            "wall_s": r.wall_s,
            "cpu_s": r.cpu_s,
        }
        for row, r in zip(rows, results, strict=True)
    ]
    for row, e in zip(rows, entries, strict=True):
        row["causes"] = ";".join(e["causes"])
    judged = [e for e in entries if not e["infrastructure_failure"]]
    infra = [e for e in entries if e["infrastructure_failure"]]
    stats = campaign_statistics(judged)
    stats["by_factor"] = pass_rates_by_factor(entries)
    stats["infrastructure_failures"] = {
        "count": len(infra),
        "definition": "the flight's worker died on every attempt (sim/campaign/executors.py): "
        "no verdict of the flight, not counted in the pass rate",
        "flights": [{"key": e["key"], "host": e["host"], "attempts": e["attempt"]} for e in infra],
    }
    doc = {
        "passed": complete and bool(results) and all(r.passed for r in results),
        "complete": complete,
        "flights": len(results),
        "flights_passed": sum(r.passed for r in results),
        "flights_infrastructure_failed": len(infra),
        "command": ["visavoid-sim", "campaign", *argv],
        "throughput": throughput or {},
        "units": "lengths in m (the _m keys), real-time factor in simulated s per wall s, "
        "wall_s and cpu_s in s",
        "statistics": stats,
        "results": entries,
    }
    (out / "campaign.json").write_text(json.dumps(strict_json(doc), indent=1))
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["scenario"])
        w.writeheader()
        w.writerows(rows)
    plot_campaign(doc, out / "campaign.png")
    write_page(doc, rows, out / "campaign.html")
    return doc


def build_parser() -> argparse.ArgumentParser:
    """The ``campaign`` command line."""
    ap = argparse.ArgumentParser(
        prog="visavoid-sim campaign",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EPILOG,
    )
    ap.add_argument("scenarios", nargs="*", help="built-in names or .toml paths (default: all)")
    ap.add_argument(
        "--out",
        required=True,
        help="campaign directory (created); each flight's run directory goes under it, "
        "written by the worker that flies it: with --executor dask it must be on storage "
        "every worker reaches at the same path (checked before anything flies)",
    )
    seeds = ap.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, help="seeds 1..N (default 3)")
    seeds.add_argument("--seed-list", help="comma-separated seeds, e.g. 1,5,9")
    ap.add_argument(
        "--layouts",
        type=int,
        metavar="N",
        help="also fly N random layouts of the generator (visavoid-sim layouts random; "
        "written to OUT/layouts), each with every seed",
    )
    ap.add_argument("--layout-seed", type=int, default=1, help="seed of the layouts' draws")
    ap.add_argument("--layout-base", default="paper", help="scenario the layouts are drawn on")
    ap.add_argument("--layout-mission", help="mission the layouts fly (default: the base's)")
    ap.add_argument(
        "--executor",
        choices=("local", "dask"),
        default="local",
        help="local (default): flights on this machine, --jobs at a time; dask: each "
        "flight a task on a dask.distributed cluster (--scheduler, or a LocalCluster of "
        "--jobs one-thread workers)",
    )
    ap.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="with --executor dask: the running scheduler to submit to",
    )
    ap.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="local: flights at a time (default 1: a flight already keeps two cores "
        "busy); dask without --scheduler: LocalCluster workers",
    )
    ap.add_argument(
        "--warm",
        action="store_true",
        help="warm flight workers (sim/flights/warm.py): each worker keeps its interpreters and "
        "loaded modules across flights, starting every flight afresh inside them",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue the campaign in --out (its plan.json): fly only the flights "
        "without a result; takes no scenarios, seeds or flight options, and runs with the "
        "campaign's own --executor, --scheduler, --jobs and --warm unless given again",
    )
    ap.add_argument("--vehicle-model", choices=("jsbsim", "point_mass"))
    ap.add_argument(
        "--lockstep-spin-ms",
        type=float,
        metavar="MS",
        default=CAMPAIGN_LOCKSTEP_SPIN_MS,
        help="each flight's simulator polls this long for a setpoint before it blocks "
        f"(fly --lockstep-spin-ms; default {CAMPAIGN_LOCKSTEP_SPIN_MS:g}: flights share the "
        "cores, and a poll takes CPU from the others)",
    )
    ap.add_argument("--report", action="store_true", help="also draw each flight's report")
    ap.add_argument(
        "--faults",
        metavar="P[,P]",
        help="fly every scenario and seed under each fault preset (sim/scenarios/faults; "
        "a+b: two together; all: each built-in one); the pass rate per preset is in "
        "statistics.by_factor.faults",
    )
    return ap


EPILOG = """\
executors:
  --executor local            flights here, --jobs at a time (the default)
  --executor dask             a dask LocalCluster of --jobs workers on this machine
  --executor dask --scheduler tcp://HOST:PORT
                              a running dask.distributed cluster: every flight is one
                              task; the simulator and the companion run on the worker,
                              over its loopback. Workers need this project installed
                              and must reach --out at the same path.

resume: visavoid-sim campaign --out DIR --resume [--executor ...] continues an
interrupted campaign (Ctrl-C, a killed worker, a lost scheduler): a flight with a
result is never flown again; one whose worker died is retried once, then reported as
an infrastructure failure (no verdict, apart from the criteria failures); one stopped
by Ctrl-C or SIGTERM (here, or on the campaign's own LocalCluster) is interrupted and
flown again without using up that retry; a --scheduler's workers fly on and record
their results. It runs with the --executor, --scheduler, --jobs and --warm it was
started with, unless given.

exit: 0 every flight passed; 1 a flight failed (or an infrastructure failure);
2 bad arguments; 3 incomplete (interrupted, scheduler lost): --resume continues it.
"""

#: exit codes
EXIT_PASS, EXIT_FAIL, EXIT_USAGE, EXIT_INCOMPLETE = 0, 1, 2, 3


def sweep_factors(args: argparse.Namespace) -> list[Factor]:
    """The sweep's factors besides scenario and seed (sim/campaign/plan.py), from the
    command line: a new factor is one more entry here (and its option)."""
    factors: list[Factor] = []
    faults = getattr(args, "faults", None)  # --faults PRESET[,PRESET] (fault injection)
    if faults:
        factors.append(Factor("faults", tuple(parse_fault_arms(faults)), "--faults"))
    return factors


def parse_fault_arms(text: str) -> list[str]:
    """``--faults`` -> the campaign's arms: comma-separated, each a preset or several
    joined by '+' (flown together); ``all`` = every built-in preset, one arm each.
    ValueError naming an unknown preset."""
    from sim.flights.faults import parse_preset_list, preset_names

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


def _err(text: str) -> int:
    print(f"visavoid-sim campaign: {text}", file=sys.stderr)
    return EXIT_USAGE


def _new_plan(args: argparse.Namespace, argv: list[str], out: Path) -> list[FlightSpec] | int:
    """The flights of a new campaign (every scenario loaded first), or an exit code."""
    try:
        seeds = (
            [int(s) for s in args.seed_list.split(",")]
            if args.seed_list
            else list(range(1, (3 if args.seeds is None else args.seeds) + 1))
        )
    except ValueError:
        return _err(f"--seed-list: not integers: {args.seed_list!r}")
    if not seeds:
        return _err("need at least one seed")
    given = list(args.scenarios)
    if args.layouts is not None and args.layouts < 1:
        return _err("--layouts must be >= 1")
    if not given and not args.layouts:
        given = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    names: dict[str, str] = {}  # as given -> scenario name; every one loads before a flight
    for g in dict.fromkeys(given):
        try:
            names[g] = load_scenario(g).name
        except ScenarioError as e:
            return _err(str(e))
    if (out / PLAN_FILE).exists():
        return _err(
            f"{out} holds a campaign already ({PLAN_FILE}): --resume continues it; "
            "or choose a new --out"
        )
    if args.layouts:
        from sim.scenarios.layouts import write_layouts

        try:
            paths = write_layouts(
                args.layout_base, args.layouts, args.layout_seed, out / "layouts",
                mission=args.layout_mission,
            )  # fmt: skip
        except ScenarioError as e:
            return _err(f"--layouts: {e}")
        for p in paths:
            names[str(p)] = load_scenario(p).name
    if len(set(names.values())) < len(names):
        return _err("two scenarios share a name")
    extra = [] if args.report else ["--report-if-failed"]
    if args.vehicle_model:
        extra += ["--vehicle-model", args.vehicle_model]
    if (bad := spin_ms_error(args.lockstep_spin_ms)) is not None:
        return _err(bad)
    extra += ["--lockstep-spin-ms", repr(args.lockstep_spin_ms)]
    try:
        factors = sweep_factors(args)
    except ValueError as e:  # an unknown fault preset, named
        return _err(str(e))
    return plan_flights(names, seeds, out, factors, tuple(extra))


def _describe(specs: list[FlightSpec]) -> str:
    """'N flights (3 scenarios x 2 seeds)' from the factors of the plan."""
    values: dict[str, set] = {}
    for s in specs:
        for f, v in s.factors:
            values.setdefault(f, set()).add(v)
    axes = " x ".join(f"{len(v)} {f if f.endswith('s') else f + 's'}" for f, v in values.items())
    return f"{len(specs)} flights ({axes})"


def _line(r: FlightResult) -> str:
    """One flight's progress line."""
    row = r.row()
    where = f" on {r.host}" + (f", attempt {r.attempt}" if r.attempt > 1 else "")
    if r.infrastructure_failure:
        return f"{r.key}: INFRASTRUCTURE FAILURE {'; '.join(r.failed)}{where}"
    return (
        f"{r.key}: {'PASSED' if r.passed else 'FAILED ' + ','.join(r.failed)}  "
        f"min sep {row['min_separation_m'] / FT_TO_M:.1f} ft, "
        f"est. error {row['estimation_error_at_closest_m'] / FT_TO_M:.2f} ft "
        f"({r.wall_s:.1f} s{where})"
    )


#: how a campaign runs (not what it flies): --resume takes them from the plan's command
#: unless given again, so that a resumed campaign goes on as it was started
RESUMED_OPTIONS = ("executor", "scheduler", "jobs", "warm")


def _given(argv: list[str], option: str) -> bool:
    """Whether the command line ``argv`` names ``option`` ("--jobs", as "--jobs N" or
    "--jobs=N")."""
    return any(a == option or a.startswith(option + "=") for a in argv)


def resumed_options(args: argparse.Namespace, argv: list[str], command: list[str]) -> list[str]:
    """Lay the executor options (RESUMED_OPTIONS) of the campaign's recorded ``command``
    (plan.json's: "visavoid-sim campaign ...") over ``args`` where ``argv`` does not give
    them again; returns the options so taken, as "--jobs 2" etc. Options the command does
    not know (an older plan's) are passed over."""
    try:
        recorded, _ = build_parser().parse_known_args(command[2:])
    except SystemExit:  # a value that does not parse (argparse has said so on stderr)
        return []
    taken = []
    for name in RESUMED_OPTIONS:
        opt = "--" + name.replace("_", "-")
        value = getattr(recorded, name)
        if _given(argv, opt) or value == getattr(args, name):
            continue
        setattr(args, name, value)
        taken.append(opt if value is True else f"{opt} {value}")
    return taken


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim campaign``; returns 0 iff every flight passed (EPILOG)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if args.resume:  # the plan first: it gives the executor options not given again
        given = [
            f"--{k.replace('_', '-')}" if k != "scenarios" else "SCENARIO"
            for k in ("scenarios", "seeds", "seed_list", "layouts", "vehicle_model", "report")
            if getattr(args, k)
        ]
        if given:
            return _err(f"--resume takes the plan from {out / PLAN_FILE}; drop {', '.join(given)}")
        try:
            specs, command = read_plan(out)
        except PlanError as e:
            return _err(str(e))
        if taken := resumed_options(args, argv, command):
            print(f"visavoid-sim campaign: resumed as started: {' '.join(taken)}", flush=True)
    if args.jobs < 1:
        return _err("--jobs must be >= 1")
    if args.scheduler and args.executor != "dask":
        return _err("--scheduler needs --executor dask")
    if not args.resume:
        plan = _new_plan(args, argv, out)
        if isinstance(plan, int):
            return plan
        specs = plan
        out.mkdir(parents=True, exist_ok=True)
        write_plan(out, specs, ["visavoid-sim", "campaign", *argv])
    done, todo = split_done(specs)
    if args.warm:
        todo = [dataclasses.replace(s, warm=True) for s in todo]
    try:
        executor = make_executor(args.executor, args.jobs, args.scheduler, out.resolve())
    except OutNotWritableError as e:
        return _err(str(e))
    except (OSError, TimeoutError, ValueError) as e:
        return _err(f"--executor {args.executor}: {type(e).__name__}: {e}")
    print(
        f"visavoid-sim campaign: {_describe(specs)} -> {out}; {executor.describe()}"
        + (f"; {len(done)} flown before, {len(todo)} to fly" if done else ""),
        flush=True,
    )
    results = {k: FlightResult.from_outcome(d) for k, d in done.items()}
    flown: list[FlightResult] = []  # in this session
    t_start = time.monotonic()
    judged = [r for r in results.values() if not r.infrastructure_failure]
    progress = Progress(len(specs), len(results), sum(r.passed for r in judged), len(judged))
    stopped = ""

    def on_term(signum, _frame):  # a batch system's SIGTERM stops like Ctrl-C
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_term)
    try:
        for outcome in executor.run(todo):
            r = FlightResult.from_outcome(outcome)
            results[r.key] = r
            flown.append(r)
            progress.flight(r.passed, not r.infrastructure_failure, _line(r))
    except KeyboardInterrupt:
        stopped = "interrupted"
    except SchedulerLostError as e:
        stopped = str(e)
    except OutNotWritableError as e:
        stopped = str(e)
    finally:
        signal.signal(signal.SIGTERM, old_term)
        progress.close()
        try:
            executor.close()
        except Exception as e:  # a cluster already gone: nothing left to release
            print(f"visavoid-sim campaign: closing the executor: {e}", file=sys.stderr)
    ordered = [results[s.key] for s in specs if s.key in results]
    rate = throughput(flown, time.monotonic() - t_start, executor.describe_text)
    doc = summarize(ordered, out, argv, complete=len(ordered) == len(specs), throughput=rate)
    if stopped:
        print(
            f"visavoid-sim campaign: {stopped}: {len(ordered)} of {len(specs)} flights "
            f"done; continue with: visavoid-sim campaign --out {out} --resume",
            file=sys.stderr,
        )
        return EXIT_INCOMPLETE
    infra = doc["flights_infrastructure_failed"]
    print(
        f"visavoid-sim campaign: {doc['flights_passed']}/{doc['flights']} passed"
        + (f", {infra} infrastructure failures" if infra else "")
        + f"; summary {out / 'campaign.html'}"
    )
    if rate["flights"]:
        print(
            f"  throughput: {rate['flights']} flights in {rate['wall_s']:.1f} s = "
            f"{rate['flights_per_min']:.1f} flights/min; CPU {rate['cpu_s_per_flight']:.2f} s "
            f"a flight (fly + simulator + companion), wall {rate['wall_s_per_flight']:.2f} s"
        )
    return EXIT_PASS if doc["passed"] else EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
