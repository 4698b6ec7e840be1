"""A campaign's plan: the sweep of its factors as a product, and its record for --resume.

A campaign flies every combination of its factors: the scenarios (named, paths, or
layouts from the generator), each further :class:`Factor` (a fault preset, ...), and
the seeds. A factor is a name and its values, and how a value reaches the flight (a
``visavoid-sim fly`` option); adding one to a campaign is adding a ``Factor`` to the
list :func:`plan_flights` takes, nothing else: run directories, flight keys, the
summary's pass rate per factor value and --resume all follow from it.

Run directories: ``OUT/SCENARIO[/FACTOR_VALUE...]/seed_S``. Keys: ``SCENARIO seed S``,
with `` FACTOR=VALUE`` before the seed for each further factor.

``OUT/plan.json`` records the plan (the flights in order, and the command line); a
campaign continued with ``--resume`` flies exactly what it says, skipping flights whose
run directory holds a result (:class:`sim.campaign.executors.FlightLedger`).
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path

from sim.campaign.executors import FlightLedger, FlightSpec

PLAN_FILE = "plan.json"
PLAN_VERSION = 1


class PlanError(ValueError):
    """A campaign directory's plan is missing, unreadable, or not what was asked."""


@dataclass(frozen=True)
class Factor:
    """One axis of a campaign's sweep besides scenario and seed. name: as in the
    summary ("faults"); values: in sweep order; fly_option: the ``visavoid-sim fly``
    option that takes a value (``--faults``), or None if the factor needs none."""

    name: str
    values: tuple[str, ...]
    fly_option: str | None = None

    def fly_args(self, value: str) -> tuple[str, ...]:
        """The fly arguments of one value."""
        return (self.fly_option, value) if self.fly_option else ()

    def dir_part(self, value: str) -> str:
        """The run-directory level of one value (``faults_wind``)."""
        return f"{self.name}_{re.sub(r'[^A-Za-z0-9._-]+', '-', value)}"


def plan_flights(
    scenarios: dict[str, str],
    seeds: list[int],
    out: Path,
    factors: list[Factor] = (),
    fly_args: tuple[str, ...] = (),
) -> list[FlightSpec]:
    """The product scenario x factors x seed -> the flights, in that nesting order.
    scenarios: as given (name or path) -> scenario name; out: the campaign directory
    (made absolute: workers may run elsewhere); fly_args: for every flight."""
    out = Path(out).resolve()
    specs = []
    axes = [[(f, v) for v in f.values] for f in factors]
    for given, name in scenarios.items():
        for combo in itertools.product(*axes):
            for s in seeds:
                parts = [f.dir_part(v) for f, v in combo]
                key = " ".join([name, *(f"{f.name}={v}" for f, v in combo), f"seed {s}"])
                args = [a for f, v in combo for a in f.fly_args(v)]
                specs.append(
                    FlightSpec(
                        key=key,
                        source=str(Path(given).resolve()) if Path(given).is_file() else given,
                        name=name,
                        seed=int(s),
                        factors=(
                            ("scenario", name),
                            *((f.name, v) for f, v in combo),
                            ("seed", str(s)),
                        ),
                        run_dir=str(out.joinpath(name, *parts, f"seed_{s}")),
                        fly_args=(*fly_args, *args),
                    )
                )
    return specs


def write_plan(out: Path, specs: list[FlightSpec], command: list[str]) -> Path:
    """Record the plan in ``out/plan.json``; returns its path."""
    path = Path(out) / PLAN_FILE
    doc = {
        "version": PLAN_VERSION,
        "command": command,
        "flights": [s.to_json() for s in specs],
    }
    path.write_text(json.dumps(doc, indent=1))
    return path


def read_plan(out: Path) -> tuple[list[FlightSpec], list[str]]:
    """The plan recorded in ``out`` -> (flights, the command line that made it)."""
    path = Path(out) / PLAN_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"--resume: no campaign to resume in {out} (no {PLAN_FILE})") from None
    except ValueError as e:
        raise PlanError(f"--resume: {path} is not valid JSON: {e}") from None
    if doc.get("version") != PLAN_VERSION:
        raise PlanError(f"--resume: {path}: plan version {doc.get('version')!r} unknown")
    try:
        return [FlightSpec.from_json(d) for d in doc["flights"]], list(doc.get("command", []))
    except (KeyError, TypeError, ValueError) as e:
        raise PlanError(f"--resume: {path}: bad flight entry: {e}") from None


def split_done(specs: list[FlightSpec]) -> tuple[dict[str, dict], list[FlightSpec]]:
    """The flights with a recorded result (key -> outcome) and those still to fly."""
    done, todo = {}, []
    for s in specs:
        r = FlightLedger(Path(s.run_dir)).result()
        if r is not None and r.get("key") == s.key:
            done[s.key] = r
        else:
            todo.append(s)
    return done, todo
