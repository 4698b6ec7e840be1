"""Golden regression flights: reference figures checked in, and a diff that says which
metric moved.

A reference (``sim/data/golden/<scenario>.json``) holds the figures of one flight of a
scenario at its seed. Flights are deterministic (same scenario and seed, same figures),
so a metric that moves beyond its tolerance means the behaviour changed: either a bug,
or an intended change whose new figures are then recorded with ``golden update``.

    visavoid-sim golden check RUN_DIR [--reference FILE]   # exit 1 if a metric moved
    visavoid-sim golden update RUN_DIR [--reference FILE]  # record RUN_DIR as reference
    visavoid-sim golden check-campaign CAMPAIGN_DIR --reference FILE   # every flight
    visavoid-sim golden update-campaign CAMPAIGN_DIR --reference FILE

A campaign reference holds, per flight (its campaign key: the scenario, the sweep's other
factors such as ``faults=P``, and the seed), the verdict and the same figures, a flight a
line: a regression set of generated layouts (``tests/flights/test_layouts_regression.py``)
then names the flight, and the metric, that moved, and a flight whose verdict changed.

Tolerances are sized to each quantity: lengths in m well below anything a change of
behaviour would give (5 cm for a flight whose figures are ~30 m), counts exact. Timing
figures (real-time factor, latency) depend on the machine and are not compared.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

GOLDEN_DIR = Path(__file__).parents[1] / "data" / "golden"

#: metric -> absolute tolerance in the metric's own unit (metrics.json's "units").
TOLERANCES: dict[str, float] = {
    "min_separation_m": 0.05,
    "closest_approach_time_s": 0.05,
    "waypoint_miss_m": 0.05,
    "final_position_error_m": 0.05,
    "estimation_error_at_closest_m": 0.05,
    "association_errors": 0.0,
    "false_measurements": 0.0,
    "duplicate_tracks": 0.0,
    "measurements": 0.0,
    "lockstep_stalls": 0.0,
}
#: compared only where the reference has them (references recorded before they existed
#: lack them): metric -> absolute tolerance
OPTIONAL_TOLERANCES: dict[str, float] = {
    "velocity_error_at_closest_m_s": 0.05,
}


class GoldenError(ValueError):
    """A reference or run that cannot be compared (missing file, missing key)."""


@dataclass(frozen=True)
class MetricDrift:
    """One compared figure. index: position in a per-obstacle list (None for a scalar)."""

    key: str
    index: int | None
    reference: float
    value: float
    tolerance: float

    @property
    def moved(self) -> bool:
        """True when |value - reference| exceeds the tolerance (or one side is NaN)."""
        d = abs(self.value - self.reference)
        return not (d <= self.tolerance)  # NaN compares False: counts as moved

    def describe(self) -> str:
        """One line: key[index]: reference -> value (delta, tolerance)."""
        name = self.key if self.index is None else f"{self.key}[{self.index}]"
        return (
            f"{name}: {self.reference:.6g} -> {self.value:.6g} "
            f"(delta {self.value - self.reference:+.3g}, tolerance {self.tolerance:g})"
        )


def _as_list(v: object, key: str, where: str) -> list[float]:
    if isinstance(v, list):
        return [float(x) for x in v]
    if isinstance(v, bool | int | float):
        return [float(v)]
    raise GoldenError(f"{where}: '{key}' is neither a number nor a list: {v!r}")


def compare(metrics: dict, reference: dict) -> list[MetricDrift]:
    """Compare a run's metrics.json dict with a reference dict, key by key.

    Returns one MetricDrift per compared number (per obstacle for list metrics), in
    TOLERANCES order, then OPTIONAL_TOLERANCES where the reference has them. A key
    missing from either side, or a list of another length, raises GoldenError naming it.
    """
    out: list[MetricDrift] = []
    optional = {k: t for k, t in OPTIONAL_TOLERANCES.items() if k in reference}
    for key, tol in (TOLERANCES | optional).items():
        if key not in reference:
            raise GoldenError(f"reference has no '{key}'")
        if key not in metrics:
            raise GoldenError(f"run has no '{key}'")
        ref = _as_list(reference[key], key, "reference")
        val = _as_list(metrics[key], key, "run")
        if len(ref) != len(val):
            raise GoldenError(f"'{key}': reference has {len(ref)} values, run has {len(val)}")
        scalar = not isinstance(reference[key], list)
        for i, (r, v) in enumerate(zip(ref, val, strict=True)):
            out.append(MetricDrift(key, None if scalar else i, r, v, tol))
    return out


def _figures(metrics: dict, where: str) -> dict:
    keep = {k: metrics[k] for k in TOLERANCES if k in metrics}
    missing = sorted(set(TOLERANCES) - set(keep))
    if missing:
        raise GoldenError(f"{where} has no {missing}")
    keep |= {k: metrics[k] for k in OPTIONAL_TOLERANCES if k in metrics}
    return keep | {k: metrics.get(k) for k in ("scenario", "seed", "passed", "fault_presets")}


def campaign_flights(campaign_dir: Path) -> dict[str, dict]:
    """A campaign directory's flights: its flight key ('scenario seed S', or with the
    sweep's other factors, 'scenario faults=P seed S') -> that flight's metrics.json."""
    doc = _load_json(Path(campaign_dir) / "campaign.json", "campaign")
    out = {}
    for r in doc.get("results", []):
        name = r.get("key") or f"{r['scenario']} seed {r['seed']}"
        if name in out:
            raise GoldenError(f"{campaign_dir}: two flights are both {name!r}")
        out[name] = _load_json(Path(r["run_dir"]) / "metrics.json", f"{name}'s metrics")
    return out


#: decimals a campaign reference keeps of a figure: 0.1 mm and 0.1 ms, far inside the
#: tolerances (TOLERANCES: 5 cm, 50 ms)
REFERENCE_DECIMALS = 4


def _rounded(x):
    """x with every float rounded to REFERENCE_DECIMALS (in lists and dicts too)."""
    if isinstance(x, float):
        return round(x, REFERENCE_DECIMALS)
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def write_campaign_reference(path: Path, figures: dict[str, dict]) -> None:
    """Write a campaign reference: a JSON object, one flight a line (sorted), so that a
    1,000-flight reference stays small and its diff names the flights that changed."""
    lines = [
        f"{json.dumps(k)}: {json.dumps(_rounded(v), sort_keys=True)}"
        for k, v in sorted(figures.items())
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n")


def compare_campaign(flights: dict[str, dict], reference: dict) -> list[str]:
    """Every flight against its reference -> one line per difference (empty: none): a
    flight missing on either side, a verdict that changed, a figure that moved."""
    lines = []
    for name in sorted(set(reference) | set(flights)):
        if name not in flights or name not in reference:
            side = "run" if name not in flights else "reference"
            lines.append(f"{name}: not in the {side}")
            continue
        m, ref = flights[name], reference[name]
        if bool(m.get("passed")) != bool(ref.get("passed")):
            lines.append(f"{name}: verdict {ref.get('passed')} -> {m.get('passed')}")
        lines += [f"{name}: {d.describe()}" for d in compare(m, ref) if d.moved]
    return lines


def reference_path(scenario: str) -> Path:
    """The checked-in reference for a scenario name."""
    return GOLDEN_DIR / f"{scenario}.json"


def _load_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise GoldenError(f"{what} not found: {path}") from None
    except json.JSONDecodeError as e:
        raise GoldenError(f"{what} {path} is not valid JSON: {e}") from None


def main(argv: list[str] | None = None) -> int:
    """``golden check|update RUN_DIR [--reference FILE]``; exit 0 ok, 1 moved, 2 error."""
    ap = argparse.ArgumentParser(prog="visavoid-sim golden", description=__doc__.split("\n")[0])
    ap.add_argument("action", choices=("check", "update", "check-campaign", "update-campaign"))
    ap.add_argument("run_dir", type=Path, help="a `fly` (or `campaign`) output directory")
    ap.add_argument("--reference", type=Path, help="default: sim/data/golden/<scenario>.json")
    args = ap.parse_args(argv)
    if args.action.endswith("campaign"):
        return _campaign_main(args)
    try:
        metrics = _load_json(args.run_dir / "metrics.json", "run metrics")
        ref_path = args.reference or reference_path(str(metrics.get("scenario", "")))
        if args.action == "update":
            keep = {k: metrics[k] for k in TOLERANCES if k in metrics}
            missing = sorted(set(TOLERANCES) - set(keep))
            if missing:
                raise GoldenError(f"run has no {missing}")
            keep |= {k: metrics.get(k) for k in ("scenario", "seed", "versions")}
            ref_path.parent.mkdir(parents=True, exist_ok=True)
            ref_path.write_text(json.dumps(keep, indent=2, sort_keys=True) + "\n")
            print(f"golden: recorded {args.run_dir} as {ref_path}")
            return 0
        reference = _load_json(ref_path, "reference")
        if reference.get("seed") != metrics.get("seed"):
            raise GoldenError(
                f"seed differs: reference {reference.get('seed')}, run {metrics.get('seed')}"
            )
        drifts = compare(metrics, reference)
    except GoldenError as e:
        print(f"golden: error: {e}")
        return 2
    moved = [d for d in drifts if d.moved]
    for d in drifts:
        print(("MOVED " if d.moved else "ok    ") + d.describe())
    print(
        f"golden: {len(moved)} of {len(drifts)} figures moved against {ref_path}"
        if moved
        else f"golden: all {len(drifts)} figures match {ref_path}"
    )
    return 1 if moved else 0


def _campaign_main(args) -> int:
    if args.reference is None:
        print("golden: error: a campaign needs --reference FILE")
        return 2
    try:
        flights = campaign_flights(args.run_dir)
        if args.action == "update-campaign":
            ref = {n: _figures(m, n) for n, m in flights.items()}
            write_campaign_reference(args.reference, ref)
            print(f"golden: recorded {len(ref)} flights of {args.run_dir} as {args.reference}")
            return 0
        lines = compare_campaign(flights, _load_json(args.reference, "reference"))
    except GoldenError as e:
        print(f"golden: error: {e}")
        return 2
    for line in lines:
        print("MOVED " + line)
    print(
        f"golden: {len(lines)} differences in {len(flights)} flights against {args.reference}"
        if lines
        else f"golden: all {len(flights)} flights match {args.reference}"
    )
    return 1 if lines else 0


if __name__ == "__main__":
    raise SystemExit(main())
