"""``visavoid-sim layouts random --n N --seed S --out DIR [--base SCENARIO] [--any-heading]
[--mission FILE]`` and ``visavoid-sim layouts intruders --n N --seed S --out DIR [--base
SCENARIO] [--mission FILE]``

Random obstacle layouts on a scenario's route, as scenario files that ``fly`` and
``campaign`` take. The family (``LayoutFamily``; the README names the one measured):

* the route: the base scenario's first avoiding leg, from its start to the mission's
  first avoiding waypoint (the paper's 1600 ft north at 400 ft);
* 1-5 spheres (uniform), radius uniform in 10-30 ft;
* each centre uniform along 25-85 % of the leg, and uniform over the disc of radius
  80 ft + its radius around the route, across it;
* ``--any-heading``: each layout's route turned about the vertical by a uniform heading
  (``sim.scenarios.turn``), everything else the same;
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

Random intruders (``layouts intruders``, :class:`IntruderFamily`, issue 21): one sphere of
20 ft at constant velocity, heading uniform in 0-360 deg relative to the leg, climbing or
descending within 10 deg, speed uniform up to 60 ft/s, placed so that the unavoided path
(the route flown at the cruise speed from t = 0) passes its centre at a distance uniform in
0-60 ft at a time uniform in 30-80 % of the leg; plus 0-2 static spheres of the family
above. Kept only if (1) the intruder's whole disc is in the camera's image, seen from the
unavoided path, from 8 s to 2 s before that closest approach (so the avoidance has it in
view for 6 s); (2) a clean path exists by the same witness as above with every sphere
where it is when the witness passes (:func:`clean_path_witness_moving`: along-track speed
constant, the paper's a_x = 0, so the time at each point of the path is known); (3) the
intruder keeps d + margin from the vehicle flying on without avoidance after the leg
(to the mission's last waypoint, then holding until the scenario's duration). The files
are ``DIR/intruder_NNNN.toml``. The visibility rule shapes the kept family: a fast
intruder crossing at a right angle is outside a 60 deg camera's view on a collision course
(its bearing atan(v / 50 ft/s) exceeds 30 deg above 29 ft/s), and one overtaking from
behind is never seen, so the kept intruders come mostly from ahead and are slower than the
draws (200 kept, seed 11: median speed 18 ft/s, 44 above 40 ft/s; 152 of 200 with headings
90-270 deg, against the vehicle's direction).

Each layout is ``DIR/layout_NNNN.toml`` (its mission is the base's, referenced by an
absolute path, or a turned copy beside it) with the layout's seed, the base scenario's
pass criteria, and a comment naming the family and its witness.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from mavlink_bridge.units import FT_TO_M
from sim.flights.metrics import mission_waypoints
from sim.scenarios.scenario import ScenarioError, load_scenario, resolve_scenario_path
from sim.scenarios.turn import turn_scenario

#: the mission the intruder scenarios fly by default (velocity-estimating tracks, wide camera)
INTRUDER_MISSION = Path(__file__).resolve().parent / "missions" / "moving.toml"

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
    return _witness_search(s[near], rel[None, :, :], L, c, route.cruise_m_s, a)


def _witness_search(
    s: np.ndarray, rel: np.ndarray, L: float, c: float, U: float, a: float
) -> tuple[float, float] | None:
    """The first witness path (offsets WITNESS_OFFSETS_M in turn, WITNESS_DIRECTIONS each)
    that keeps c (m) from every centre: s (S,) along-route samples (m), rel (S, N, 3) or
    (1, N, 3) the centres there in the route's axes (along, right, below; m); L the leg
    length (m), U the cruise speed (m/s), a the S-curves' lateral acceleration (m/s²).
    With no samples (nothing near the route) the first offset that fits is a witness.
    Returns (direction, offset) or None."""
    for A in WITNESS_OFFSETS_M:
        Ls = _s_curve_length_m(float(A), U, a)
        if 2.0 * Ls > L:
            break  # out and back no longer fit in the leg
        w = np.ones_like(s)
        rise, fall = s < Ls, s > L - Ls
        w[rise] = 0.5 * (1.0 - np.cos(np.pi * s[rise] / Ls)) if Ls > 0 else 1.0
        w[fall] = 0.5 * (1.0 - np.cos(np.pi * (L - s[fall]) / Ls)) if Ls > 0 else 1.0
        for k in range(WITNESS_DIRECTIONS):
            th = 2.0 * math.pi * k / WITNESS_DIRECTIONS
            path = np.stack([s, A * w * math.cos(th), A * w * math.sin(th)], axis=1)
            if len(s) == 0 or float(np.linalg.norm(path[:, None, :] - rel, axis=2).min()) >= c:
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
        data["obstacles"] = _sphere_entries(centres, radii)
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


# ---- moving obstacles: the random-intruder family (issue 21) ---------------------------


def clean_path_witness_moving(
    route: Route,
    centres_m: np.ndarray,
    radii_m: np.ndarray,
    velocities_m_s: np.ndarray,
    t0_s: float = 0.0,
) -> tuple[float, float] | None:
    """:func:`clean_path_witness` for spheres that may move: centres_m (N, 3 NED, m) at
    t = 0 of the vehicle clock, velocities_m_s (N, 3 NED, m/s; zeros for a static one).
    The witness path is flown at the route's cruise speed along the route (the paper's
    a_x = 0: the along-track speed is constant), so it is at along-distance s at time
    t0_s + s / cruise, and each sphere's centre is taken where it is then. Returns
    (direction, offset) as the static witness, or None."""
    R = route.axes()
    c0 = np.asarray(centres_m, dtype=float).reshape(-1, 3)
    vel = np.asarray(velocities_m_s, dtype=float).reshape(-1, 3)
    L, c, U = route.length_m, route.clearance_m, route.cruise_m_s
    a = WITNESS_ACCEL_FRACTION * route.accel_limit_m_s2
    s_all = np.arange(0.0, L + WITNESS_STEP_M, WITNESS_STEP_M)
    t = t0_s + s_all / U
    # (S, N, 3): each sphere's centre at the time the witness is at s, along/right/below
    rel_all = (c0[None, :, :] + t[:, None, None] * vel[None, :, :] - route.start_m) @ R.T
    near = np.any(np.abs(s_all[:, None] - rel_all[:, :, 0]) <= c, axis=1)
    if not near.any():
        return 0.0, 0.0
    return _witness_search(s_all[near], rel_all[near], L, c, U, a)


@dataclass(frozen=True)
class IntruderFamily:
    """The random-intruder family (``visavoid-sim layouts intruders``; lengths in ft and
    speeds in ft/s, as the scenario files). One intruder of radius ``radius_ft``: heading
    uniform in 0-360 deg relative to the leg (0: the vehicle's direction, 90: moving to
    its right), flight-path angle uniform within ±``gamma_max_deg``, speed uniform in
    0-``speed_max_ft_s``; its closest approach to the unavoided path (the route flown at
    the cruise speed) at a time uniform in ``cpa_min``-``cpa_max`` of the leg's duration,
    at a distance uniform in 0-``cpa_offset_max_ft`` in a direction uniform across the
    relative velocity. Plus ``n_static_min``-``n_static_max`` static spheres (uniform
    count) of the static family's radii and placement (:class:`LayoutFamily`)."""

    radius_ft: float = 20.0
    speed_max_ft_s: float = 60.0
    gamma_max_deg: float = 10.0
    cpa_offset_max_ft: float = 60.0
    cpa_min: float = 0.30
    cpa_max: float = 0.80
    #: the intruder's whole disc in view on the unavoided path over [t_cpa - see, t_cpa - late]
    see_before_s: float = 8.0
    late_s: float = 2.0
    n_static_min: int = 0
    n_static_max: int = 2
    static: LayoutFamily = LayoutFamily()

    def describe(self) -> str:
        """One line naming the family."""
        return (
            f"1 intruder (radius {self.radius_ft:g} ft, any heading, climb/descent within "
            f"{self.gamma_max_deg:g} deg, 0-{self.speed_max_ft_s:g} ft/s, unavoided CPA "
            f"0-{self.cpa_offset_max_ft:g} ft at {self.cpa_min:.0%}-{self.cpa_max:.0%} of the "
            f"leg, in view from {self.see_before_s:g} to {self.late_s:g} s before it) + "
            f"{self.n_static_min}-{self.n_static_max} static spheres ({self.static.radius_min_ft:g}"
            f"-{self.static.radius_max_ft:g} ft)"
        )


@dataclass(frozen=True)
class Intruder:
    """One drawn intruder: centre at t = 0 (NED, m), velocity (NED, m/s), radius (m), and
    its unavoided closest approach: distance (m) and time (s, vehicle clock)."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    radius_m: float
    cpa_m: float
    t_cpa_s: float


def draw_intruder(route: Route, family: IntruderFamily, rng: np.random.Generator) -> Intruder:
    """One intruder of the family on the route (the leg flown from t = 0 at the cruise
    speed); its CPA with the unavoided path is exactly the drawn one."""
    R = route.axes()
    U = route.cruise_m_s
    T_leg = route.length_m / U
    while True:
        psi = math.radians(float(rng.uniform(0.0, 360.0)))
        gam = math.radians(float(rng.uniform(-family.gamma_max_deg, family.gamma_max_deg)))
        speed = float(rng.uniform(0.0, family.speed_max_ft_s)) * FT_TO_M
        t_cpa = float(rng.uniform(family.cpa_min, family.cpa_max)) * T_leg
        rho = float(rng.uniform(0.0, family.cpa_offset_max_ft)) * FT_TO_M
        phi = float(rng.uniform(0.0, 2.0 * math.pi))
        # in the leg's axes (along, right, below): heading from along towards right
        v_leg = speed * np.array([math.cos(gam) * math.cos(psi), math.cos(gam) * math.sin(psi),
                                  -math.sin(gam)])  # fmt: skip
        v_rel = v_leg - np.array([U, 0.0, 0.0])
        n = float(np.linalg.norm(v_rel))
        if n < 0.3:  # moving with the vehicle: no closest approach to speak of
            continue
        e = v_rel / n
        ref = np.array([0.0, 0.0, 1.0]) if abs(e[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(e, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(e, e1)
        at_cpa = np.array([U * t_cpa, 0.0, 0.0]) + rho * (math.cos(phi) * e1 + math.sin(phi) * e2)
        p0_leg = at_cpa - t_cpa * v_leg
        return Intruder(
            position_ned_m=route.start_m + p0_leg @ R,
            velocity_ned_m_s=v_leg @ R,
            radius_m=family.radius_ft * FT_TO_M,
            cpa_m=rho,
            t_cpa_s=t_cpa,
        )


def intruder_in_view(
    route: Route,
    cal,
    R_BC: np.ndarray,
    intruder: Intruder,
    t_from_s: float,
    t_to_s: float,
    step_s: float = 0.1,
) -> bool:
    """Whether the intruder's whole disc is in the image at every time in [t_from_s,
    t_to_s] (vehicle clock, s) seen from the unavoided path: the route at the cruise speed
    from t = 0, the vehicle level and facing along the leg's heading, the camera mounted
    with R_BC (F_C -> body), projected with the calibration (``sim.camera.render``'s optics)."""
    from mavlink_bridge.rotations import euler_to_quat, quat_to_R
    from sim.camera.render import project_camera_points

    x = (route.waypoint_m - route.start_m) / route.length_m
    R_LB = quat_to_R(euler_to_quat(0.0, 0.0, math.atan2(x[1], x[0])))
    R_CL = (R_LB @ R_BC).T
    t = np.arange(t_from_s, t_to_s + 1e-9, step_s)
    veh = route.start_m + np.outer(t, x * route.cruise_m_s)
    pc = (intruder.position_ned_m + np.outer(t, intruder.velocity_ned_m_s) - veh) @ R_CL.T
    rng_m = np.linalg.norm(pc, axis=1)
    if np.any(rng_m <= intruder.radius_m) or np.any(pc[:, 0] <= 0.0):
        return False
    uv = project_camera_points(pc, cal)
    r_px = np.tan(np.arcsin(intruder.radius_m / rng_m)) * float(cal.camera_matrix[0, 0])
    inside = (uv[:, 0] - r_px >= 0.0) & (uv[:, 0] + r_px <= cal.width_px - 1)
    inside &= (uv[:, 1] - r_px >= 0.0) & (uv[:, 1] + r_px <= cal.height_px - 1)
    return bool(np.all(inside))


def _after_leg_clear(
    route: Route,
    later_m: list[np.ndarray],
    intruder: Intruder,
    duration_s: float,
) -> bool:
    """After the avoiding leg the vehicle flies on without avoidance: along the mission's
    later waypoints at the cruise speed, then holds at the last until ``duration_s``. True
    if the intruder keeps d + margin (the route's clearance) from that path."""
    t = route.length_m / route.cruise_m_s
    pts, times = [route.waypoint_m], [t]
    for p in later_m:
        t += float(np.linalg.norm(p - pts[-1])) / route.cruise_m_s
        pts.append(p)
        times.append(t)
    if times[-1] < duration_s:
        pts.append(pts[-1])
        times.append(duration_s)
    tq = np.arange(times[0], max(times[-1], times[0]) + 1e-9, 0.1)
    P = np.stack([np.interp(tq, times, [p[k] for p in pts]) for k in range(3)], axis=1)
    d = np.linalg.norm(
        intruder.position_ned_m + np.outer(tq, intruder.velocity_ned_m_s) - P, axis=1
    )
    return bool(d.min() >= route.clearance_m)


def _sphere_entries(centres: np.ndarray, radii: np.ndarray) -> list[dict[str, Any]]:
    """Static spheres (centres (K, 3) m NED, radii (K,) m) as [[obstacles]] entries named
    sphere1, sphere2, ...; metres rounded to 0.1 mm."""
    return [
        {
            "name": f"sphere{i + 1}",
            "position_m": [round(float(x), 4) for x in c],
            "radius_m": round(float(r), 4),
        }
        for i, (c, r) in enumerate(zip(centres, radii, strict=True))
    ]


def write_intruders(
    base: str | Path,
    n: int,
    seed: int,
    out_dir: str | Path,
    family: IntruderFamily = IntruderFamily(),
    progress=None,
    mission: str | Path | None = INTRUDER_MISSION,
) -> list[Path]:
    """Write n scenarios of the random-intruder family (module doc, :class:`IntruderFamily`)
    on the base scenario's route into out_dir as ``intruder_NNNN.toml``; the draws come from
    ``numpy.random.default_rng(seed)``. The base's first avoiding leg must start at its
    start (an airborne start: the leg is flown from t = 0, so the intruder's timing is
    known). Kept only if (1) the intruder's whole disc is in view on the unavoided path
    from ``see_before_s`` to ``late_s`` before its CPA (seen with the mission's camera, which
    the scenario is then rendered with), (2) a clean path exists through
    every sphere, moving or not (:func:`clean_path_witness_moving`), and (3) the intruder
    keeps d + margin from the vehicle flying on, unavoided, after the leg
    (:func:`_after_leg_clear`). Returns their paths."""
    from sim.camera.in_loop import mount_R_BC
    from sim.camera.render import Calibration

    src = resolve_scenario_path(base)
    sc = load_scenario(src)
    route, base_mission = route_of(src)
    if not np.allclose(route.start_m, sc.start.position_ned_m) or not sc.start.airborne:
        raise ScenarioError(
            f"{src}: the intruders need an airborne start whose first waypoint is avoiding "
            "(the leg flown from t = 0)"
        )
    mission = Path(mission) if mission is not None else base_mission
    if not mission.is_file():
        raise ScenarioError(f"--mission: file not found: {mission}")
    wps = mission_waypoints(mission)
    k_leg = next(i for i, (_, avoid) in enumerate(wps) if avoid)
    later = [p for p, _ in wps[k_leg + 1 :]]
    # rendered with the mission's camera, so that what the companion believes is true
    cal_path = Path(sc.camera.calibration)
    mission_cal = tomllib.loads(mission.read_text()).get("calibration")
    if isinstance(mission_cal, str):
        cal_path = (mission.parent / mission_cal).resolve()
    cal = Calibration.from_file(cal_path)
    R_BC = mount_R_BC(sc.camera)
    data0 = tomllib.loads(src.read_text())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths, rejected = [], 0
    while len(paths) < n:
        it = draw_intruder(route, family, rng)
        n_static = int(rng.integers(family.n_static_min, family.n_static_max + 1))
        if n_static:
            statics, radii = draw_layout(
                route, dataclasses.replace(family.static, n_min=n_static, n_max=n_static), rng
            )
        else:
            statics, radii = np.zeros((0, 3)), np.zeros(0)
        seen = intruder_in_view(
            route, cal, R_BC, it, it.t_cpa_s - family.see_before_s, it.t_cpa_s - family.late_s
        )
        centres = np.vstack([it.position_ned_m[None], statics])
        vels = np.vstack([it.velocity_ned_m_s[None], np.zeros_like(statics)])
        witness = (
            clean_path_witness_moving(route, centres, np.r_[it.radius_m, radii], vels)
            if seen and _after_leg_clear(route, later, it, sc.sim.duration_s)
            else None
        )
        if witness is None:
            rejected += 1
            continue
        k = len(paths)
        name = f"intruder_{k:04d}"
        data: dict[str, Any] = {kk: v for kk, v in data0.items() if kk != "obstacles"}
        data["name"] = name
        speed_ft = float(np.linalg.norm(it.velocity_ned_m_s)) / FT_TO_M
        data["description"] = (
            f"random intruder {k} (seed {seed}): {family.describe()}; this one "
            f"{speed_ft:.0f} ft/s, unavoided CPA {it.cpa_m / FT_TO_M:.0f} ft at "
            f"t = {it.t_cpa_s:.1f} s; clean-path witness offset {witness[1] / FT_TO_M:.0f} ft "
            f"at {math.degrees(witness[0]):.0f} deg"
        )
        data["seed"] = int(rng.integers(1, 2**31 - 1))
        data["pass"] = {k: v for k, v in data.get("pass", {}).items() if k != "min_realtime_factor"}
        data["mission"] = str(mission.resolve())
        data["camera"] = {**data.get("camera", {}), "calibration": str(cal_path)}
        intruder = {
            "name": "intruder",
            "position_m": [round(float(x), 4) for x in it.position_ned_m],
            "velocity_m_s": [round(float(x), 4) for x in it.velocity_ned_m_s],
            "radius_m": round(float(it.radius_m), 4),
        }
        data["obstacles"] = [intruder, *_sphere_entries(statics, radii)]
        path = out / f"{name}.toml"
        path.write_text(tomli_w.dumps(data))
        paths.append(path)
        if progress is not None:
            progress(f"{len(paths)}/{n} intruders ({rejected} draws rejected)")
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
    i = sub.add_parser(
        "intruders", help="random moving intruders (plus 0-2 static spheres) on a route"
    )
    i.add_argument("--n", type=int, required=True, help="how many scenarios")
    i.add_argument("--seed", type=int, required=True, help="seed of the draws")
    i.add_argument("--out", required=True, help="directory for the scenario files")
    i.add_argument("--base", default="paper", help="scenario whose route and mission to use")
    i.add_argument(
        "--mission",
        default=str(INTRUDER_MISSION),
        help="the mission they fly, whose camera they are rendered with "
        "(default: missions/moving.toml: velocity-estimating tracks, 90 deg camera)",
    )
    args = ap.parse_args(argv)
    if args.n < 1 or args.seed < 0:
        print("visavoid-sim layouts: --n must be >= 1 and --seed >= 0", file=sys.stderr)
        return 2
    try:
        if args.kind == "intruders":
            paths = write_intruders(
                args.base,
                args.n,
                args.seed,
                args.out,
                progress=_progress_printer(args.n),
                mission=args.mission,
            )
        else:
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
    what = "intruder scenarios" if args.kind == "intruders" else "layouts"
    print(f"visavoid-sim layouts: {len(paths)} {what} in {args.out}")
    return 0


__all__ = [
    "Intruder",
    "IntruderFamily",
    "LayoutFamily",
    "Route",
    "clean_path_witness",
    "clean_path_witness_moving",
    "draw_intruder",
    "draw_layout",
    "intruder_in_view",
    "write_intruders",
    "write_layouts",
]
