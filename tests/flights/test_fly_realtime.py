"""The paper flight in real time: the simulator paced to the wall clock, the companion
unchanged, no lockstep. This is how the pair runs as a SITL for any MAVLink client."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

FT = 0.3048
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_paper_in_real_time_reaches_the_waypoint_with_separation(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim.cli",
            "fly",
            "paper",
            "--realtime",
            "--no-report",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["lockstep"] is False
    assert min(m["min_separation_ft"]) >= 100.0, (m["min_separation_ft"], r.stdout)
    assert m["waypoint_miss_ft"] <= 5.0, m["waypoint_miss_ft"]
    assert m["mission_completed"] is True, r.stdout
    # paced to the wall clock within 5 %
    assert m["realtime_factor"] == pytest.approx(1.0, rel=0.05)
