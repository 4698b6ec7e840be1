"""Moving obstacles in the full SITL (JSBSim, rendered camera, MAVLink lockstep).

* Default suite: issue 21's five scenarios (crossing_right, head_on, overtaking,
  descending_intruder, mixed) and a fixed set of ten random intruders
  (``visavoid-sim layouts intruders``, ``REGRESSION_SEED``), flown as one campaign: every
  flight must pass its criteria (>= d from every obstacle at every time, waypoint miss
  <= 5 ft) and match the checked-in reference (``sim/data/golden/moving_regression.json``)
  flight by flight, a moved figure named. Record new figures after an intended change:

      visavoid-sim layouts intruders --n 10 --seed 2026 --out I
      visavoid-sim campaign crossing_right head_on overtaking descending_intruder mixed \\
          I/*.toml --out C --seeds 1 --jobs 2
      visavoid-sim golden update-campaign C --reference sim/data/golden/moving_regression.json

* ``-m slow``: the acceptance campaign, 1,000 random intruders asked to pass >= 99 %
  (at `6acef94`: 990/1,000, exactly the target; closest 95.3 ft; docs/performance.md).
"""

from __future__ import annotations

import json

import pytest

from sim.flights.golden import campaign_flights, compare_campaign
from sim.scenarios.layouts import write_intruders
from tests.flights.test_layouts_regression import ROOT, _campaign

REFERENCE = ROOT / "sim" / "data" / "golden" / "moving_regression.json"
SCENARIOS = ("crossing_right", "head_on", "overtaking", "descending_intruder", "mixed")
REGRESSION_SEED, REGRESSION_N = 2026, 10
ACCEPT_RATE = 0.99


def test_the_moving_scenarios_and_ten_intruders_pass_and_fly_as_recorded(tmp_path):
    intruders = write_intruders("paper", REGRESSION_N, REGRESSION_SEED, tmp_path / "intruders")
    # warm flight workers (sim/flights/warm.py: the same figures as cold flights, tested in
    # test_campaign.py) save the interpreters' start-up, ~3 CPU-s a flight
    doc = _campaign(
        [*SCENARIOS, *intruders],  # type: ignore[list-item]
        tmp_path / "campaign",
        extra=("--warm",),
    )
    failed = {r["scenario"]: r["failed"] for r in doc["results"] if not r["passed"]}
    assert not failed, f"flights that failed their criteria: {failed}"
    lines = compare_campaign(
        campaign_flights(tmp_path / "campaign"), json.loads(REFERENCE.read_text())
    )
    assert not lines, "\n".join(lines)


@pytest.mark.slow
def test_1000_random_intruders(tmp_path):
    """990/1,000 at 6acef94 (Wilson 95 % 98.2-99.5 %): nine estimates off at closest
    approach after a long coast, three of them with a waypoint miss, one association error
    (docs/performance.md, session 10)."""
    intruders = write_intruders("paper", 1000, 21, tmp_path / "intruders")
    doc = _campaign(intruders, tmp_path / "campaign")
    rate = doc["flights_passed"] / doc["flights"]
    assert rate >= ACCEPT_RATE, f"{doc['flights_passed']}/{doc['flights']} passed ({rate:.1%})"
