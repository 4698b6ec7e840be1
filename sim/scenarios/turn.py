"""``visavoid-sim turn SCENARIO --deg PSI --out DIR``: a scenario turned about the vertical.

Writes ``DIR/NAME_turnPSI.toml`` and its mission beside it: the scenario and mission
rotated by PSI degrees (clockwise seen from above, so 90 turns north into east) about the
vertical through home. Every position and velocity (the start, obstacles, distractors,
waypoints) is rotated, and the start's yaw and the wind's ``from_deg`` are increased by
PSI (the wind is the world's, and turns with it); everything else is copied.
Relative paths (the mission, calibrations) become absolute, so the copy flies from
anywhere. The avoidance must not care which way a route points: a turned flight keeps
the original's separations (``tests/flights/test_fly_any_leg.py``).
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from sim.scenarios.scenario import ScenarioError, load_scenario, resolve_scenario_path

#: keys of NED 3-vectors, in any of their units, that turn with the route
VECTOR_BASES = ("position", "velocity")
VECTOR_UNITS = ("m", "ft", "m_s", "ft_s")


def R_turn(psi_deg: float) -> np.ndarray:
    """(3,3) rotation of NED vectors about down by psi (deg, clockwise from above)."""
    c, s = math.cos(math.radians(psi_deg)), math.sin(math.radians(psi_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _turn_vectors(table: dict[str, Any], R: np.ndarray) -> None:
    for base in VECTOR_BASES:
        for unit in VECTOR_UNITS:
            key = f"{base}_{unit}"
            if key in table:
                v = R @ np.asarray(table[key], dtype=float)
                table[key] = [round(float(x), 9) + 0.0 for x in v]


def _absolute(table: dict[str, Any], key: str, base: Path) -> None:
    if isinstance(table.get(key), str) and not Path(table[key]).is_absolute():
        table[key] = str((base / table[key]).resolve())


def turn_mission(src: Path, psi_deg: float, out: Path) -> Path:
    """Write the mission ``src`` turned by psi_deg to ``out``; returns ``out``."""
    data = tomllib.loads(src.read_text())
    R = R_turn(psi_deg)
    _absolute(data, "calibration", src.parent)
    for wp in data.get("waypoints", []):
        _turn_vectors(wp, R)
    out.write_text(tomli_w.dumps(data))
    return out


def turn_scenario(scenario: str | Path, psi_deg: float, out_dir: str | Path) -> Path:
    """Write the scenario (a built-in name or a path) turned by psi_deg, and its mission,
    into out_dir; returns the new scenario's path. Raises ScenarioError on a bad source."""
    src = resolve_scenario_path(scenario)
    load_scenario(src)  # a scenario that does not load is not turned
    data = tomllib.loads(src.read_text())
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = f"turn{psi_deg:g}".replace("-", "m").replace(".", "p")
    name = f"{data.get('name', src.stem)}_{tag}"
    R = R_turn(psi_deg)
    data["name"] = name
    start = data.get("start", {})
    _turn_vectors(start, R)
    att = list(start.get("attitude_deg", [0.0, 0.0, 0.0]))
    att[2] = math.remainder(float(att[2]) + psi_deg, 360.0)
    start["attitude_deg"] = att
    data["start"] = start
    for key in ("obstacles", "distractors"):
        for ob in data.get(key, []):
            _turn_vectors(ob, R)
    wind = data.get("wind", {})
    if "from_deg" in wind:
        wind["from_deg"] = (float(wind["from_deg"]) + psi_deg) % 360.0
    _absolute(data.get("camera", {}), "calibration", src.parent)
    if isinstance(data.get("mission"), str):
        mission_src = (src.parent / data["mission"]).resolve()
        mission_out = turn_mission(mission_src, psi_deg, out_dir / f"{name}_mission.toml")
        data["mission"] = str(mission_out.resolve())
    path = out_dir / f"{name}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim turn`` entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="visavoid-sim turn", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="a built-in scenario name or a scenario file")
    ap.add_argument("--deg", type=float, required=True, help="turn, deg clockwise from above")
    ap.add_argument("--out", required=True, help="directory for the turned scenario + mission")
    args = ap.parse_args(argv)
    if not math.isfinite(args.deg):
        print("visavoid-sim turn: --deg must be finite", file=sys.stderr)
        return 2
    try:
        path = turn_scenario(args.scenario, args.deg, args.out)
    except ScenarioError as e:
        print(f"visavoid-sim turn: {e}", file=sys.stderr)
        return 2
    print(f"visavoid-sim turn: {path}")
    return 0


__all__ = ["R_turn", "turn_mission", "turn_scenario"]
