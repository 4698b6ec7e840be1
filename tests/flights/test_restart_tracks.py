"""A companion restarted mid-manoeuvre takes its tracks back (``visavoid run --state``).

Regression layout 3 (seed 2026) under ``companion_restart``: killed at 12 s while
passing sphere1, the companion came back 2 s later with no tracks; sphere1 was then 49 m
away, 38 deg to the left and out of the camera's view, and the leg it rejoined from where
the vehicle held passed it at 94.9 ft (d = 100 ft). With the checkpoint the restarted
companion restores the five tracks of 0.4 s before the kill and passes every sphere at
107 ft or more. It goes on in the leg frame it flew before (the checkpoint's), from the
speed the vehicle kept in Hold.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from sim.scenarios.layouts import write_layouts

ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml"
D_FT = 100.0


def test_a_restarted_companion_takes_its_tracks_back_and_keeps_d(tmp_path):
    layout = write_layouts("paper", 4, 2026, tmp_path / "L", mission=MISSION)[3]
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "sim.cli", "fly", str(layout), "--faults", "companion_restart"]
    r = subprocess.run([*cmd, "--no-report", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    assert m["companion_restarted"] is True, r.stdout[-2000:] + r.stderr[-2000:]
    text = (out / "companion_restart" / "events.csv").read_text()
    events = list(csv.DictReader(text.splitlines()))
    restored = [e for e in events if e["kind"] == "tracks_restored"]
    assert restored, [(e["kind"], e["text"]) for e in events]
    assert restored[0]["text"].startswith("5 tracks"), restored[0]["text"]
    # the leg goes on in the frame it was flown in, from the speed the vehicle kept in
    # Hold (no stop to align, no start from rest)
    first = (out / "companion" / "events.csv").read_text()
    legs = [e["text"] for e in csv.DictReader(first.splitlines()) if e["kind"] == "leg"]
    resumed_legs = [e["text"] for e in events if e["kind"] == "leg"]
    assert resumed_legs[-1].split(" m,")[0] == legs[0].split(" m,")[0], (legs, resumed_legs)
    phases = [e["text"] for e in events if e["kind"] == "phase"]
    assert phases and "resumed at" in phases[0], phases
    closest = min(m["min_separation_ft"])
    assert closest >= D_FT, f"min separation {closest:.1f} ft after the restart"
    assert m["passed"], {k: c for k, c in m["criteria"].items() if not c["ok"]}
