"""The paper's flight on the world's bad days (issue 20's acceptance), end to end (JSBSim,
rendered camera, MAVLink lockstep):

* default suite: ``paper_wind``, 20 kt from the east with moderate turbulence, holds every
  criterion of the flight (min separation >= 100 ft, waypoint miss and final stop <= 5 ft,
  estimate and association), and its truth log carries that wind;
* ``-m slow``: the family around it. The same wind from each of eight directions (head,
  tail and quartering winds on the northbound legs, not only the crosswind), and the
  paper's flight under each fault preset of ``sim/scenarios/faults`` by itself.

The real-time factor is a criterion of the machine, not of the flight: a busy machine
may miss it, so these tests leave it to the benchmarks.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from mavlink_bridge.units import KT_TO_M_S

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "sim" / "scenarios"
FAULT_PRESETS = sorted(p.stem for p in (SCENARIOS / "faults").glob("*.toml"))
#: criteria of the machine, not of the flight
TIMING = {"min_realtime_factor"}
WIND_KT = 20.0
#: the truth log's wind over a flight, averaged, against the steady wind set: the moderate
#: turbulence is in the log too, and its gusts at 400 ft (sigma 1-2 m/s a component,
#: correlated over many seconds) leave a 30-40 s mean metres a second off. Seen: 1.9 m/s
#: (0.19 of the speed) in paper_wind; 0.6-4.2 m/s (up to 0.41) for the vehicle alone over
#: 30 s, seeds 1-3, from N, E, S and W. Half the speed still fails a wind that is
#: missing, reversed or turned 90 deg.
WIND_MEAN_TOL_FRACTION = 0.5


def _wind_variant(from_deg: float, out: Path) -> Path:
    """``paper_wind.toml`` with its wind blowing from ``from_deg`` (deg, clockwise from
    north), written to ``out`` with its relative paths made absolute."""
    src = SCENARIOS / "paper_wind.toml"
    data = tomllib.loads(src.read_text())
    data["name"] = f"paper_wind_from_{from_deg:g}"
    data["wind"]["from_deg"] = from_deg
    data["mission"] = str((src.parent / data["mission"]).resolve())
    cam = data["camera"]
    cam["calibration"] = str((src.parent / cam["calibration"]).resolve())
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{data['name']}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _campaign(scenarios: list[str], out: Path, *extra: str) -> dict:
    cmd = [sys.executable, "-m", "sim.cli", "campaign", *scenarios, "--out", str(out)]
    cmd += ["--seeds", "1", "--jobs", "2", "--warm", *extra]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert (out / "campaign.json").is_file(), r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads((out / "campaign.json").read_text())


def _assert_flights_passed(doc: dict, n: int) -> None:
    assert doc["flights"] == n, f"{doc['flights']} flights, expected {n}"
    for res in doc["results"]:
        failed = set(res["failed"]) - TIMING
        assert not failed and not res["infrastructure_failure"], (
            f"{res['key']}: failed {sorted(failed)} (min separation "
            f"{res['min_separation_m'] / 0.3048:.1f} ft, waypoint miss "
            f"{res['waypoint_miss_m'] / 0.3048:.2f} ft, final "
            f"{res['final_position_error_m'] / 0.3048:.2f} ft)"
        )


def _mean_wind_ned_m_s(run_dir: Path) -> np.ndarray:
    with (run_dir / "truth.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    return np.array([[float(r[f"wind_{ax}_m_s"]) for ax in ("n", "e", "d")] for r in rows]).mean(
        axis=0
    )


def _assert_wind_logged(run_dir: Path, from_deg: float) -> None:
    """The truth log's mean wind is the set wind, along its direction and across it, to
    WIND_MEAN_TOL_FRACTION of its speed."""
    speed = WIND_KT * KT_TO_M_S
    a = np.radians(from_deg)
    towards = -np.array([np.cos(a), np.sin(a)])  # where it blows to, horizontal NE
    mean = _mean_wind_ned_m_s(run_dir)
    along = float(mean[:2] @ towards)
    across = float(towards[0] * mean[1] - towards[1] * mean[0])  # z of towards x mean
    assert abs(along - speed) <= WIND_MEAN_TOL_FRACTION * speed, (
        f"from {from_deg:g} deg: mean wind {along:.2f} m/s along its direction, set {speed:.2f}"
    )
    assert abs(across) <= WIND_MEAN_TOL_FRACTION * speed, (
        f"from {from_deg:g} deg: mean wind {across:.2f} m/s across its direction"
    )


def test_the_papers_flight_holds_its_criteria_in_a_20_kt_wind_from_the_east(tmp_path, run_cli):
    r = run_cli("visavoid-sim", "fly", "paper_wind", "--out", tmp_path, "--no-report")
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = {k for k, c in m["criteria"].items() if not c["ok"]} - TIMING
    assert not failed, (sorted(failed), r.stdout[-2000:], r.stderr[-2000:])
    limits = {k: m["criteria"][k]["limit"] / 0.3048 for k in
              ("min_separation_m", "waypoint_miss_m", "final_position_error_m")}  # fmt: skip
    assert limits == pytest.approx(
        {"min_separation_m": 100.0, "waypoint_miss_m": 5.0, "final_position_error_m": 5.0}
    ), limits
    _assert_wind_logged(tmp_path, 90.0)


@pytest.mark.slow
def test_the_papers_flight_holds_its_criteria_in_a_20_kt_wind_from_any_direction(tmp_path):
    """Eight directions, seed 1, about 2 min two at a time. Seen: 16/16 over seeds 1-2,
    closest 109.4 ft, waypoint misses <= 0.10 ft, final stops <= 0.27 ft."""
    directions = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]
    paths = [_wind_variant(d, tmp_path / "scenarios") for d in directions]
    doc = _campaign([str(p) for p in paths], tmp_path / "campaign")
    _assert_flights_passed(doc, len(directions))
    by_name = {res["scenario"]: res for res in doc["results"]}
    for d, p in zip(directions, paths, strict=True):
        _assert_wind_logged(Path(by_name[p.stem]["run_dir"]), d)


@pytest.mark.slow
def test_the_papers_flight_holds_its_criteria_under_each_fault_preset(tmp_path):
    """The seven presets by themselves, seed 1, about 2 min two at a time."""
    doc = _campaign(["paper"], tmp_path / "campaign", "--faults", ",".join(FAULT_PRESETS))
    _assert_flights_passed(doc, len(FAULT_PRESETS))
    seen = {res["factors"]["faults"] for res in doc["results"]}
    assert seen == set(FAULT_PRESETS), sorted(seen)
