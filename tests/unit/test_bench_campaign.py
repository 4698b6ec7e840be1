"""``visavoid-sim bench campaign``'s scenario copy: the paper's flight without the
machine's criterion, flyable from anywhere."""

from __future__ import annotations

import tomllib

from sim.bench.campaign import MACHINE_CRITERION, write_flight_only_copy
from sim.scenarios.scenario import load_scenario, resolve_scenario_path


def test_the_copy_drops_only_the_machine_criterion(tmp_path):
    src = tomllib.loads(resolve_scenario_path("paper").read_text())
    assert MACHINE_CRITERION in src["pass"], "the paper scenario no longer has the criterion"
    path = write_flight_only_copy("paper", tmp_path / "elsewhere")
    copy = tomllib.loads(path.read_text())
    assert MACHINE_CRITERION not in copy["pass"]
    assert {k: v for k, v in src["pass"].items() if k != MACHINE_CRITERION} == copy["pass"]
    assert copy["obstacles"] == src["obstacles"] and copy["start"] == src["start"]
    # it loads from its new place: the mission and the calibration are absolute now
    sc = load_scenario(path)
    assert sc.mission is not None and sc.mission.is_file()
