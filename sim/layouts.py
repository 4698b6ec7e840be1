"""``visavoid-sim layouts random --n N --seed S --out DIR [--base SCENARIO] [--any-heading]
[--mission FILE]``

Random obstacle layouts on a scenario's route, as scenario files that ``fly`` and
``campaign`` take. The family (``LayoutFamily``; the README names the one measured):

* the route: the base scenario's first avoiding leg, from its start to the mission's
  first avoiding waypoint (the paper's 1600 ft north at 400 ft);
* 1-5 spheres (uniform), radius uniform in 10-30 ft;
* each centre uniform along 25-85 % of the leg, and uniform over the disc of radius
  80 ft + its radius around the route, across it;
* ``--any-heading``: each layout's route turned about the vertical by a uniform heading
  (``sim.turn``), everything else the same;
* only layouts in which a clean path exists, decided by :func:`clean_path_witness`.

A clean path, conservatively: a witness path is searched that keeps every sphere's
centre at least ``d + margin`` away (the avoider's own 110 ft, so a path exists with the
margin the avoider needs) and that a vehicle can fly: it leaves the route in one
direction across it (24 directions) from the leg's start, moves out by an offset A on a
cosine S-curve, holds A, and returns on an S-curve that is back on the route at the
waypoint (so the waypoint is reached, the paper's (3)); both S-curves within
``WITNESS_ACCEL_FRACTION`` of the mission's acceleration limit at the cruise speed, and
the whole path clear of every safety sphere. A
layout is kept only if such a path exists. The test is conservative: a layout it
rejects may still be flyable by a cleverer path, but a layout it keeps certainly is, so
a failed flight on a kept layout is the avoidance's fault. It decides from geometry
alone, not from how the current code flies.

Each layout is ``DIR/layout_NNNN.toml`` (its mission is the base's, referenced by an
absolute path, or a turned copy beside it) with the layout's seed, the base scenario's
pass criteria, and a comment naming the family and its witness.
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from sim.metrics import mission_waypoints
from sim.scenario import FT_TO_M, ScenarioError, load_scenario, resolve_scenario_path
from sim.turn import turn_scenario

#: the witness path's S-curves stay within this fraction of the mission's acceleration limit
WITNESS_ACCEL_FRACTION = 0.5
#: directions across the route the witness tries
WITNESS_DIRECTIONS = 24
#: offsets it tries (m)
WITNESS_OFFSETS_M = np.arange(0.0, 90.0, 1.0)
#: how finely the witness path is checked along the route (m)
WITNESS_STEP_M = 0.5


@dataclass(frozen=True)
class LayoutFamily:
    """The random layouts' family (module doc). Lengths in ft, as the scenario files."""

    n_min: int = 1
    n_max: int = 5
    radius_min_ft: float = 10.0
    radius_max_ft: float = 30.0
    along_min: float = 0.25
    along_max: float = 0.85
    off_route_ft: float = 80.0

    def describe(self) -> str:
        """One line naming the family."""
        return (
            f"{self.n_min}-{self.n_max} spheres, radius {self.radius_min_ft:g}-"
            f"{self.radius_max_ft:g} ft, centres at {self.along_min:.0%}-{self.along_max:.0%} "
            f"of the leg within {self.off_route_ft:g} ft + radius of the route"
        )


@dataclass(frozen=True)
class Route:
    """The leg the layouts are drawn on: start and waypoint (NED, m), and the mission's
    cruise speed (m/s), separation d + margin (m) and acceleration limit (m/s²)."""

    start_m: np.ndarray
    waypoint_m: np.ndarray
    cruise_m_s: float
    clearance_m: float
    accel_limit_m_s2: float

    @property
    def length_m(self) -> float:
        """Start -> waypoint (m)."""
        return float(np.linalg.norm(self.waypoint_m - self.start_m))

    def axes(self) -> np.ndarray:
        """(3,3) rows: along the route, and two unit vectors across it (right, below)."""
        x = (self.waypoint_m - self.start_m) / self.length_m
        y = np.cross([0.0, 0.0, 1.0], x)
        y /= np.linalg.norm(y)
        return np.stack([x, y, np.cross(x, y)])


def route_of(scenario: str | Path) -> tuple[Route, Path]:
    """The base scenario's first avoiding leg and the mission it comes from."""
    sc = load_scenario(scenario)
    if sc.mission is None:
        raise ScenarioError(f"{sc.source}: no mission: the layouts need a route")
    data = tomllib.loads(Path(sc.mission).read_text())
    legs = mission_waypoints(sc.mission)
    start = np.array(sc.start.position_ned_m, dtype=float)
    prev = start
    for p, avoid in legs:
        if avoid:
            break
        prev = p
    else:
        raise ScenarioError(f"{sc.mission}: no avoiding leg to put obstacles on")
    av = data.get("avoidance", {})

    def length(key: str, default_m: float) -> float:
        if f"{key}_m" in av:
            return float(av[f"{key}_m"])
        if f"{key}_ft" in av:
            return float(av[f"{key}_ft"]) * FT_TO_M
        return default_m

    cruise = data.get("cruise_speed_m_s", data.get("cruise_speed_ft_s", 50.0) * FT_TO_M)
    route = Route(
        start_m=prev,
        waypoint_m=p,
        cruise_m_s=float(cruise),
        clearance_m=length("d", 100.0 * FT_TO_M) + length("margin", 10.0 * FT_TO_M),
        accel_limit_m_s2=float(av.get("accel_limit_m_s2", 4.0)),
    )
    return route, Path(sc.mission)


def _s_curve_length_m(offset_m: float, speed_m_s: float, accel_m_s2: float) -> float:
    """Along-track length (m) of a cosine S-curve that moves ``offset_m`` across the route
    at ``speed_m_s`` with its lateral acceleration peaking at ``accel_m_s2``:
    y = A(1 - cos(πs/L))/2 has peak y'' = π²A/(2L²)·U²."""
    return math.pi * speed_m_s * math.sqrt(offset_m / (2.0 * accel_m_s2)) if offset_m > 0 else 0.0


def clean_path_witness(
    route: Route, centres_m: np.ndarray, radii_m: np.ndarray
) -> tuple[float, float] | None:
    """A witness clean path (module doc) for spheres at centres_m (N, 3 NED, m): (direction
    across the route, rad from right towards below; offset m), or None if none exists."""
    R = route.axes()
    rel = (np.asarray(centres_m, dtype=float) - route.start_m) @ R.T  # along, right, below
    L, c = route.length_m, route.clearance_m
    a = WITNESS_ACCEL_FRACTION * route.accel_limit_m_s2
    s = np.arange(0.0, L + WITNESS_STEP_M, WITNESS_STEP_M)
    # sample only where a sphere's safety sphere reaches
    near = np.zeros_like(s, dtype=bool)
    for x in rel[:, 0]:
        near |= np.abs(s - x) <= c
    s = s[near]
    for A in WITNESS_OFFSETS_M:
        Ls = _s_curve_length_m(float(A), route.cruise_m_s, a)
        if 2.0 * Ls > L:
            break  # out and back no longer fit in the leg
        w = np.ones_like(s)
        rise, fall = s < Ls, s > L - Ls
        w[rise] = 0.5 * (1.0 - np.cos(np.pi * s[rise] / Ls)) if Ls > 0 else 1.0
        w[fall] = 0.5 * (1.0 - np.cos(np.pi * (L - s[fall]) / Ls)) if Ls > 0 else 1.0
        for k in range(WITNESS_DIRECTIONS):
            th = 2.0 * math.pi * k / WITNESS_DIRECTIONS
            path = np.stack([s, A * w * math.cos(th), A * w * math.sin(th)], axis=1)
            d = np.linalg.norm(path[:, None, :] - rel[None, :, :], axis=2)
            if len(s) == 0 or float(d.min()) >= c:
                return th, float(A)
    return None


def draw_layout(
    route: Route, family: LayoutFamily, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One draw of the family on the route: (centres (N, 3) NED m, radii (N,) m)."""
    n = int(rng.integers(family.n_min, family.n_max + 1))
    R = route.axes()
    radii = rng.uniform(family.radius_min_ft, family.radius_max_ft, n) * FT_TO_M
    along = rng.uniform(family.along_min, family.along_max, n) * route.length_m
    rho = np.sqrt(rng.uniform(0.0, 1.0, n)) * (family.off_route_ft * FT_TO_M + radii)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    rel = np.stack([along, rho * np.cos(phi), rho * np.sin(phi)], axis=1)
    return route.start_m + rel @ R, radii


def write_layouts(
    base: str | Path,
    n: int,
    seed: int,
    out_dir: str | Path,
    family: LayoutFamily = LayoutFamily(),
    any_heading: bool = False,
    progress=None,
    mission: str | Path | None = None,
) -> list[Path]:
    """Write n layouts of the family on the base scenario's route into out_dir (module
    doc); the draws come from ``numpy.random.default_rng(seed)``. ``mission``: the
    mission file the layouts fly (default: the base scenario's; its first avoiding leg
    must be the base's). Returns their paths."""
    src = resolve_scenario_path(base)
    route, base_mission = route_of(src)
    mission = Path(mission) if mission is not None else base_mission
    if not mission.is_file():
        raise ScenarioError(f"--mission: file not found: {mission}")
    data0 = tomllib.loads(src.read_text())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths, rejected = [], 0
    while len(paths) < n:
        centres, radii = draw_layout(route, family, rng)
        heading = float(rng.uniform(0.0, 360.0)) if any_heading else 0.0
        witness = clean_path_witness(route, centres, radii)
        if witness is None:
            rejected += 1
            continue
        k = len(paths)
        name = f"layout_{k:04d}"
        data: dict[str, Any] = {kk: v for kk, v in data0.items() if kk != "obstacles"}
        data["name"] = name
        data["description"] = (
            f"random layout {k} (seed {seed}): {family.describe()}; clean-path witness "
            f"offset {witness[1] / FT_TO_M:.0f} ft at {math.degrees(witness[0]):.0f} deg"
        )
        data["seed"] = int(rng.integers(1, 2**31 - 1))
        # a timing figure of the machine, not of the avoidance: campaigns fly side by side
        data["pass"] = {k: v for k, v in data.get("pass", {}).items() if k != "min_realtime_factor"}
        data["mission"] = str(mission.resolve())
        cam = dict(data.get("camera", {}))
        if "calibration" in cam and not Path(cam["calibration"]).is_absolute():
            cam["calibration"] = str((src.parent / cam["calibration"]).resolve())
        data["camera"] = cam
        data["obstacles"] = [
            {
                "name": f"sphere{i + 1}",
                "position_m": [round(float(x), 4) for x in c],
                "radius_m": round(float(r), 4),
            }
            for i, (c, r) in enumerate(zip(centres, radii, strict=True))
        ]
        path = out / f"{name}.toml"
        path.write_text(tomli_w.dumps(data))
        if any_heading:
            # the turned mission goes to DIR/missions, so that DIR/*.toml are the layouts
            turned = turn_scenario(path, heading, out / "missions")
            path.unlink()
            path = turned.rename(out / f"{name}.toml")
            data = tomllib.loads(path.read_text())
            data["name"] = name
            data["description"] += f"; route turned {heading:.1f} deg"
            path.write_text(tomli_w.dumps(data))
        paths.append(path)
        if progress is not None:
            progress(f"{len(paths)}/{n} layouts ({rejected} draws without a clean path)")
    return paths


def _progress_printer(n: int):
    """A progress callback: one line rewritten on a terminal, else every tenth."""
    tty = sys.stderr.isatty()
    count = [0]

    def show(text: str) -> None:
        count[0] += 1
        if tty:
            print(f"\r{text}", end="", file=sys.stderr, flush=True)
        elif count[0] % max(1, n // 10) == 0 or count[0] == n:
            print(text, file=sys.stderr, flush=True)

    return show


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim layouts`` entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="visavoid-sim layouts", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="kind", required=True)
    r = sub.add_parser("random", help="random layouts of the family on a scenario's route")
    r.add_argument("--n", type=int, required=True, help="how many layouts")
    r.add_argument("--seed", type=int, required=True, help="seed of the draws")
    r.add_argument("--out", required=True, help="directory for the scenario files")
    r.add_argument("--base", default="paper", help="scenario whose route and mission to use")
    r.add_argument("--any-heading", action="store_true", help="turn each route at random")
    r.add_argument("--mission", help="the mission the layouts fly (default: the base's)")
    args = ap.parse_args(argv)
    if args.n < 1 or args.seed < 0:
        print("visavoid-sim layouts: --n must be >= 1 and --seed >= 0", file=sys.stderr)
        return 2
    try:
        paths = write_layouts(
            args.base,
            args.n,
            args.seed,
            args.out,
            any_heading=args.any_heading,
            progress=_progress_printer(args.n),
            mission=args.mission,
        )
    except ScenarioError as e:
        print(f"visavoid-sim layouts: {e}", file=sys.stderr)
        return 2
    print(file=sys.stderr)
    print(f"visavoid-sim layouts: {len(paths)} layouts in {args.out}")
    return 0


__all__ = ["LayoutFamily", "Route", "clean_path_witness", "draw_layout", "write_layouts"]
