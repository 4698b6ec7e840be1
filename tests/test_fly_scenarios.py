"""The other scenarios, flown end to end like `paper` (about 5 s each, so in the default suite)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("scenario", ["dead_ahead", "three_obstacles", "two_in_view", "above_path"])
def test_scenario_passes_its_criteria(tmp_path, scenario):
    r = subprocess.run(
        [sys.executable, "-m", "sim.cli", "fly", scenario, "--out", str(tmp_path), "--no-report"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = [k for k, c in m["criteria"].items() if not c["ok"]]
    assert not failed, (failed, r.stdout)
    assert r.returncode == 0
    assert min(m["min_separation_m"]) >= m["criteria"]["min_separation_m"]["limit"]
