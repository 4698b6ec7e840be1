"""Avoidance on any leg, end to end (JSBSim, rendered camera, MAVLink lockstep):

* rotation invariance: the paper's scenario turned about the vertical (every position,
  velocity, attitude and waypoint; the same seed) passes, each obstacle passed within
  2 ft of the unturned flight's separation;
* ``square`` (four avoiding legs N, E, S, W, camera 10 deg down) and ``climb`` (a leg
  climbing 10 deg) pass their criteria, and the vehicle faces each avoiding leg within
  3 deg from the leg's first frame and at its first detection.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.turn import turn_scenario

ROOT = Path(__file__).resolve().parents[2]

SEPARATION_TOL_M = 2.0 * FT_TO_M
HEADING_TOL_DEG = 3.0
PHASE_AVOID = 2  # visavoid.companion.complog.PHASES["avoid"]


def _fly(scenario: str | Path, out: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-m", "sim.cli", "fly", str(scenario), "--out", str(out), "--no-report"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert (out / "metrics.json").is_file(), r.stdout + r.stderr
    m = json.loads((out / "metrics.json").read_text())
    m["_returncode"], m["_stdout"] = r.returncode, r.stdout
    return m


#: a figure of the machine, not of the flight: a busy machine may miss it (benchmarks
#: measure it, tests do not)
TIMING = {"min_realtime_factor"}


def _assert_passed(m: dict) -> None:
    failed = {k: c for k, c in m["criteria"].items() if not c["ok"]}
    assert not (set(failed) - TIMING), (failed, m["_stdout"])
    assert m["_returncode"] == (0 if not failed else 1), m["_stdout"]


@pytest.fixture(scope="module")
def unturned(tmp_path_factory) -> dict:
    return _fly("paper", tmp_path_factory.mktemp("paper"))


@pytest.mark.parametrize(
    "psi_deg",
    [
        90.0,
        333.0,
        # the other quadrants under -m slow (the default suite keeps under ten minutes)
        pytest.param(45.0, marks=pytest.mark.slow),
        pytest.param(180.0, marks=pytest.mark.slow),
        pytest.param(270.0, marks=pytest.mark.slow),
    ],
)
def test_the_paper_flight_turned_about_the_vertical_is_the_same_flight(tmp_path, unturned, psi_deg):
    path = turn_scenario("paper", psi_deg, tmp_path / "scenario")
    m = _fly(path, tmp_path / "run")
    _assert_passed(m)
    for i, (a, b) in enumerate(
        zip(m["min_separation_m"], unturned["min_separation_m"], strict=True)
    ):
        assert abs(a - b) <= SEPARATION_TOL_M, (
            f"obstacle {i}: min separation {a:.3f} m turned {psi_deg} deg, {b:.3f} m unturned"
        )


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _heading_errors(run: Path) -> dict[int, tuple[float, float]]:
    """Per avoiding leg: |yaw - leg heading| (deg) at its first AVOID frame and at its
    first detection in AVOID (NaN if none)."""
    comp = run / "companion"
    legs = _rows(comp / "legs.csv")
    frames = _rows(comp / "frames.csv")
    seq_with_meas = {int(r["seq"]) for r in _rows(comp / "measurements.csv")}
    out = {}
    for leg in sorted({int(r["leg"]) for r in legs}):
        rows = [r for r in frames if int(r["leg"]) == leg and int(r["phase"]) == PHASE_AVOID]
        assert rows, f"leg {leg} never flown"

        def err(row, leg=leg) -> float:
            t = float(row["t_s"])
            frame = [g for g in legs if int(g["leg"]) == leg and float(g["t_s"]) <= t + 1e-9][-1]
            d = math.degrees(float(row["yaw_rad"])) - float(frame["heading_deg"])
            return abs((d + 180.0) % 360.0 - 180.0)

        seen = [r for r in rows if int(r["seq"]) in seq_with_meas]
        out[leg] = (err(rows[0]), err(seen[0]) if seen else math.nan)
    return out


@pytest.mark.parametrize("scenario, n_legs", [("square", 4), ("climb", 1)])
def test_multi_leg_and_climbing_missions_pass_facing_each_leg(tmp_path, scenario, n_legs):
    m = _fly(scenario, tmp_path)
    _assert_passed(m)
    limit = m["criteria"]["min_separation_m"]["limit"]
    assert min(m["min_separation_m"]) >= limit
    errs = _heading_errors(tmp_path)
    assert len(errs) == n_legs, errs
    for leg, (at_start, at_detection) in errs.items():
        assert at_start <= HEADING_TOL_DEG, f"leg {leg}: began {at_start:.2f} deg off its heading"
        assert not np.isnan(at_detection), f"leg {leg}: its sphere was never seen"
        assert at_detection <= HEADING_TOL_DEG, (
            f"leg {leg}: first detection {at_detection:.2f} deg off the heading"
        )
    if scenario == "climb":
        legs = _rows(tmp_path / "companion" / "legs.csv")
        assert float(legs[0]["climb_deg"]) == pytest.approx(10.0, abs=0.05)
