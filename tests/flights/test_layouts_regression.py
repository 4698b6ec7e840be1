"""Random layouts in the full SITL (JSBSim, rendered camera, MAVLink lockstep).

* Default suite: a fixed regression set of ten generated layouts (``REGRESSION_SEED``)
  flown as a campaign and compared flight by flight with the checked-in reference
  (``sim/data/golden/layouts_regression.json``): a verdict that changes or a figure that
  moves names the flight and the metric. Record new figures after an intended change:

      visavoid-sim layouts random --n 10 --seed 2026 --out L \\
          --mission sim/scenarios/missions/paper_unknown_range.toml
      visavoid-sim campaign L/*.toml --out C --seeds 1 --jobs 2
      visavoid-sim golden update-campaign C --reference sim/data/golden/layouts_regression.json

* ``-m slow``: the acceptance campaigns, 1,000 layouts on the paper's route and 200 on
  turned routes, each asked to pass >= 99.5 % of its layouts and never to come closer
  than 95 ft (at `45e647a`: 999/1,000, closest 106.4 ft; at `78eb11b`: 997/1,000 and
  200/200, closest 106.9 ft; docs/performance.md).
* ``-m slow``: issue 20's fault campaigns, the same 1,000 layouts under each fault preset
  of ``sim/scenarios/faults`` by itself, asked to pass >= 99 % under each. Not flown in
  full yet (7,000 flights, about seven hours on a 2-core machine); the ten regression
  layouts under every preset are a golden set of their own
  (``sim/data/golden/faults_regression.json``, also ``-m slow``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.flights.golden import campaign_flights, compare_campaign
from sim.scenarios.layouts import write_layouts

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "sim" / "data" / "golden" / "layouts_regression.json"
#: the ten regression layouts under every fault preset (70/70), recorded at 76b14a3; its
#: link_outage and companion_restart flights at 31ccc62 (a resumed leg keeps its velocity)
FAULTS_REFERENCE = ROOT / "sim" / "data" / "golden" / "faults_regression.json"
#: the paper's mission without its range guesses, which encode where its spheres are
MISSION = ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml"
REGRESSION_SEED, REGRESSION_N = 2026, 10
ACCEPT_RATE, ACCEPT_MIN_SEP_FT = 0.995, 95.0
FAULTS_ACCEPT_RATE = 0.99
FAULT_PRESETS = sorted(p.stem for p in (ROOT / "sim" / "scenarios" / "faults").glob("*.toml"))
FT = 0.3048


def _campaign(layouts: list[Path], out: Path, jobs: int = 2, extra: tuple = ()) -> dict:
    cmd = [sys.executable, "-m", "sim.cli", "campaign", *map(str, layouts), "--out", str(out)]
    cmd += ["--seeds", "1", "--jobs", str(jobs), *extra]
    # 1,000 flights take 85-100 min two at a time here: 4 h leave room for a busier machine
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=4 * 3600)
    assert (out / "campaign.json").is_file(), r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads((out / "campaign.json").read_text())


def test_the_regression_layouts_fly_as_recorded(tmp_path):
    layouts = write_layouts(
        "paper", REGRESSION_N, REGRESSION_SEED, tmp_path / "layouts", mission=MISSION
    )
    _campaign(layouts, tmp_path / "campaign", extra=("--warm",))  # as cold, ~3 CPU-s less
    lines = compare_campaign(
        campaign_flights(tmp_path / "campaign"), json.loads(REFERENCE.read_text())
    )
    assert not lines, "\n".join(lines)


@pytest.mark.slow
def test_the_regression_layouts_under_every_fault_preset_fly_as_recorded(tmp_path):
    """70 flights, about 8 minutes two at a time: the faults' golden set. Record anew with
    ``campaign L/*.toml --faults all --seeds 1 --jobs 2 --warm --out C`` and ``golden
    update-campaign C --reference sim/data/golden/faults_regression.json``."""
    layouts = write_layouts(
        "paper", REGRESSION_N, REGRESSION_SEED, tmp_path / "layouts", mission=MISSION
    )
    out = tmp_path / "campaign"
    doc = _campaign(layouts, out, extra=("--warm", "--faults", "all"))
    assert doc["flights"] == REGRESSION_N * len(FAULT_PRESETS), doc["flights"]
    lines = compare_campaign(campaign_flights(out), json.loads(FAULTS_REFERENCE.read_text()))
    assert not lines, "\n".join(lines)


def _accept(doc: dict) -> None:
    n = doc["flights"]
    rate = doc["flights_passed"] / n
    seps = [r["min_separation_m"] for r in doc["results"]]
    assert rate >= ACCEPT_RATE, f"{doc['flights_passed']}/{n} passed ({rate:.1%})"
    assert min(seps) >= ACCEPT_MIN_SEP_FT * FT, f"closest {min(seps) / FT:.1f} ft"


@pytest.mark.slow
def test_1000_layouts_on_the_papers_route(tmp_path):
    """997/1,000 at 78eb11b, closest 106.4 ft (docs/performance.md, session 9)."""
    layouts = write_layouts("paper", 1000, 16, tmp_path / "layouts", mission=MISSION)
    _accept(_campaign(layouts, tmp_path / "campaign"))


@pytest.mark.slow
def test_200_layouts_on_turned_routes(tmp_path):
    """200/200 at c8f0b5c and at 78eb11b, closest 106.9 ft (docs/performance.md)."""
    layouts = write_layouts(
        "paper", 200, 17, tmp_path / "layouts", any_heading=True, mission=MISSION
    )
    _accept(_campaign(layouts, tmp_path / "campaign"))


@pytest.mark.slow
@pytest.mark.parametrize("preset", FAULT_PRESETS)
def test_1000_layouts_under_each_fault_preset(tmp_path, preset):
    layouts = write_layouts("paper", 1000, 16, tmp_path / "layouts", mission=MISSION)
    doc = _campaign(layouts, tmp_path / "campaign", extra=("--warm", "--faults", preset))
    n = doc["flights"]
    assert n == 1000, f"{preset}: {n} flights"
    rate = doc["flights_passed"] / n
    assert rate >= FAULTS_ACCEPT_RATE, f"{preset}: {doc['flights_passed']}/{n} ({rate:.1%})"
