"""Scenario files: one TOML schema shared by ``serve``, ``render`` and ``fly``.

A scenario names the vehicle model, the home point, the start state, the
camera, the obstacles (for the renderer only: the shim never tells a client
about them), simulation settings and pass criteria. Lengths and speeds take a
unit suffix: ``_m`` / ``_ft`` and ``_m_s`` / ``_ft_s``; everything is converted
to SI here, once. Unknown keys, missing keys, both units given, and bad values
raise :class:`ScenarioError` naming the file and the key, before anything flies.

Weather and faults: the optional ``[wind]`` and ``[faults]`` tables (:mod:`sim.flights.faults`
documents their keys); fault presets (``sim/scenarios/faults/*.toml``) can be laid over
them (``load_scenario(..., faults=("gusty",))``).

Obstacles (``[[obstacles]]``): ``name``, ``position_ft`` / ``position_m`` (NED), ``radius_ft``
/ ``radius_m``, ``color``, and optionally ``velocity_ft_s`` / ``velocity_m_s`` = [vn, ve, vd]:
a constant velocity in NED. The position is then the centre at t = 0 of the vehicle clock
(``time_boot``, the simulated time): a flight starts at sim time 0, so it is where the sphere
is when the scenario starts, and at time t it is at position + t * velocity. Without a
velocity a sphere is static. Distractors (``[[distractors]]``) take the same keys except the
velocity: they are static.

Names: ``paper`` (or any stem in ``sim/scenarios``) or a path to a ``.toml``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge.toml_table import TomlTable
from sim.flights.faults import (
    FaultSpec,
    PresetError,
    WindSpec,
    merge_presets,
    parse_faults,
    parse_wind,
)

SCENARIO_DIR = Path(__file__).parent
DATA_DIR = Path(__file__).parents[1] / "data"


class ScenarioError(ValueError):
    """A scenario file that cannot be flown; the message names file and key."""


@dataclass(frozen=True)
class Obstacle:
    """A sphere in F_L (NED, SI). position_ned_m: (3,) its centre at t = 0 of the vehicle
    clock (the scenario's start: the flight begins at sim time 0), m; velocity_ned_m_s: (3,)
    its constant velocity, m/s (zeros: static, the centre is exactly position_ned_m at every
    time); radius_m > 0; color_bgr: 0-255."""

    name: str
    position_ned_m: np.ndarray
    radius_m: float
    color_bgr: tuple[int, int, int] = (30, 30, 220)
    velocity_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def moving(self) -> bool:
        """True if the sphere has a non-zero velocity."""
        return bool(np.any(np.asarray(self.velocity_ned_m_s) != 0.0))

    def position_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Centre (NED, m) at vehicle-clock time t_s (s): (3,) for a scalar time, (N, 3) for
        an (N,) array of times. A static sphere gives position_ned_m itself, bit for bit."""
        p0 = np.asarray(self.position_ned_m, dtype=float)
        t = np.asarray(t_s, dtype=float)
        if not self.moving:
            return p0.copy() if t.ndim == 0 else np.broadcast_to(p0, (*t.shape, 3)).copy()
        return p0 + t[..., None] * np.asarray(self.velocity_ned_m_s, dtype=float)


@dataclass(frozen=True)
class HomePoint:
    """Geodetic origin of F_L: latitude/longitude in deg (geodetic), altitude in m MSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float


#: PX4 SITL's default home (PX4_HOME_LAT / _LON / _ALT: Zurich, 488 m AMSL), the one
#: the MAVSDK and QGroundControl examples are written for
PX4_SITL_HOME = HomePoint(47.397742, 8.545594, 488.0)


def check_home(home: HomePoint) -> HomePoint:
    """``home`` if its latitude/longitude (deg) and altitude (m AMSL) are usable, else
    ValueError naming the bad one."""
    if not (math.isfinite(home.lat_deg) and -90 <= home.lat_deg <= 90):
        raise ValueError(f"lat_deg must be within [-90, 90], got {home.lat_deg}")
    if not (math.isfinite(home.lon_deg) and -180 <= home.lon_deg <= 180):
        raise ValueError(f"lon_deg must be within [-180, 180], got {home.lon_deg}")
    if not (math.isfinite(home.alt_m) and -500 <= home.alt_m <= 9000):
        raise ValueError(f"alt_m must be within [-500, 9000] m, got {home.alt_m}")
    return home


@dataclass(frozen=True)
class StartState:
    """Initial state in F_L (NED, SI); attitude (roll, pitch, yaw) in rad."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    attitude_rad: np.ndarray
    airborne: bool


@dataclass(frozen=True)
class CameraSpec:
    """Camera as the simulator renders it.

    calibration: path to an OpenCV FileStorage calibration (YAML/JSON) with
    image_width, image_height, camera_matrix, distortion_coefficients.
    mount_rpy_deg: camera mount as roll/pitch/yaw of F_C relative to body FRD
    (zero = looking along body x); R_BC = euler(mount) maps F_C vectors to body.
    """

    calibration: Path
    mount_rpy_deg: tuple[float, float, float]
    rate_hz: float
    noise_px: float
    blur_px: float
    jpeg_quality: int


@dataclass(frozen=True)
class SimSettings:
    """physics_hz: physics rate; lockstep: wait for the companion after each frame;
    latency_s: modelled processing latency before a setpoint takes effect (sim time);
    lockstep_timeout_s: wall-clock wait before a lockstep stall is logged;
    duration_s: simulated time after which a flight is ended."""

    physics_hz: float
    lockstep: bool
    latency_s: float
    lockstep_timeout_s: float
    duration_s: float


@dataclass(frozen=True)
class Scenario:
    """A whole scenario, SI throughout. ``source`` is the file it came from."""

    name: str
    description: str
    source: Path
    seed: int
    vehicle_model: str  # "jsbsim" | "point_mass"
    mav_type: str  # "helicopter" | "quadrotor"
    home: HomePoint
    start: StartState
    camera: CameraSpec
    obstacles: tuple[Obstacle, ...]
    distractors: tuple[Obstacle, ...]
    sim: SimSettings
    mission: Path | None
    pass_criteria: dict[str, float] = field(default_factory=dict)
    #: steady wind + turbulence ([wind], sim.flights.faults.WindSpec) and injected faults
    #: ([faults], sim.flights.faults.FaultSpec); the defaults are still air and no faults
    wind: WindSpec = field(default_factory=WindSpec)
    faults: FaultSpec = field(default_factory=FaultSpec)
    #: the fault presets laid over this scenario's [wind]/[faults] (sim.flights.faults)
    fault_presets: tuple[str, ...] = ()


VEHICLE_MODELS = ("jsbsim", "point_mass")
MAV_TYPES = ("helicopter", "quadrotor")
COLORS_BGR = {
    "red": (30, 30, 220),
    "green": (40, 180, 40),
    "blue": (200, 80, 30),
    "yellow": (30, 210, 230),
    "white": (235, 235, 235),
}
# Pass criteria a scenario may name. Lengths take _m or _ft like every other key.
PASS_KEYS = {
    "min_separation": "length",
    "waypoint_miss": "length",
    "final_position_error": "length",
    "estimation_error_at_closest": "length",
    "max_association_errors": "count",
    "min_realtime_factor": "number",
}


class _Table(TomlTable):
    """A scenario file's table: the shared unit-suffix reader, raising ScenarioError."""

    error = ScenarioError


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A built-in scenario name (``paper``) or a path -> an existing file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        return p
    builtin = SCENARIO_DIR / f"{name_or_path}.toml"
    if builtin.is_file():
        return builtin
    names = sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))
    raise ScenarioError(f"unknown scenario {str(name_or_path)!r}; built-in: {names}")


def _relpath(t: _Table, key: str, base: Path, default: Any = ...) -> Path | None:
    s = t.raw(key, default)
    if s is None:
        return None
    if not isinstance(s, str):
        raise t.err(key, f"must be a path string, got {s!r}")
    p = Path(s)
    if not p.is_absolute():
        p = base / p
    if not p.is_file():
        raise t.err(key, f"file not found: {p}")
    return p.resolve()


def _obstacle(t: _Table, i: int, default_name: str, may_move: bool = True) -> Obstacle:
    color = t.raw("color", "red")
    if isinstance(color, str):
        if color not in COLORS_BGR:
            raise t.err("color", f"must be one of {sorted(COLORS_BGR)} or [b, g, r]")
        bgr = COLORS_BGR[color]
    else:
        ok = (
            isinstance(color, list)
            and len(color) == 3
            and all(isinstance(c, int) and 0 <= c <= 255 for c in color)
        )
        if not ok:
            raise t.err("color", f"must be a colour name or [b, g, r] in 0..255, got {color!r}")
        bgr = tuple(color)
    if not may_move:
        for k in ("velocity_m_s", "velocity_ft_s"):
            if k in t.data:
                raise t.err(k, "distractors are static: only [[obstacles]] take a velocity")
    ob = Obstacle(
        name=t.string("name", f"{default_name}{i + 1}"),
        position_ned_m=t.length_vec("position"),
        radius_m=t.length("radius", positive=True),
        color_bgr=bgr,  # type: ignore[arg-type]
        velocity_ned_m_s=t.speed_vec("velocity", (0.0, 0.0, 0.0)) if may_move else np.zeros(3),
    )
    t.finish()
    return ob


def load_scenario(name_or_path: str | Path, faults: tuple[str, ...] = ()) -> Scenario:
    """Read and validate a scenario; see the module docstring for the schema. faults:
    fault preset names (``sim/scenarios/faults``) laid over its [wind] and [faults]."""
    path = resolve_scenario_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    if faults:
        try:
            data = merge_presets(data, tuple(faults))
        except PresetError as e:
            raise ScenarioError(str(e)) from None
    base = path.parent
    top = _Table(data, "", path)

    veh = top.sub("vehicle")
    vehicle_model = veh.string("model", "jsbsim", VEHICLE_MODELS)
    mav_type = veh.string("mav_type", "helicopter", MAV_TYPES)
    veh.finish()

    if "home" in data:
        h = top.sub("home")
        home = HomePoint(h.number("lat_deg"), h.number("lon_deg"), h.number("alt_m"))
        h.finish()
    else:  # no [home]: where PX4 SITL starts, so the ecosystem's examples fly unmodified
        home = PX4_SITL_HOME
    try:
        check_home(home)
    except ValueError as e:
        raise ScenarioError(f"{path}: [home] {e}") from None

    s = top.sub("start")
    start = StartState(
        position_ned_m=s.length_vec("position"),
        velocity_ned_m_s=s.speed_vec("velocity", (0.0, 0.0, 0.0)),
        attitude_rad=np.radians(s.vector("attitude_deg", [0.0, 0.0, 0.0])),
        airborne=s.boolean("airborne", True),
    )
    s.finish()

    c = top.sub("camera", required=False)
    cam = CameraSpec(
        calibration=_relpath(
            c, "calibration", base, str(DATA_DIR / "cameras" / "default_640x480.yaml")
        ),  # type: ignore[arg-type]
        mount_rpy_deg=tuple(c.vector("mount_rpy_deg", [0.0, 0.0, 0.0])),  # type: ignore[arg-type]
        rate_hz=c.number("rate_hz", 30.0, positive=True),
        noise_px=c.number("noise_px", 1.0, nonneg=True),
        blur_px=c.number("blur_px", 0.0, nonneg=True),
        jpeg_quality=int(c.number("jpeg_quality", 90, positive=True)),
    )
    if cam.jpeg_quality > 100:
        raise c.err("jpeg_quality", "must be within 1..100")
    c.finish()

    obs_raw = top.raw("obstacles", [])
    if not isinstance(obs_raw, list):
        raise top.err("obstacles", "must be an array of tables [[obstacles]]")
    obstacles = tuple(
        _obstacle(_Table(o, f"obstacles[{i}]", path), i, "obstacle") for i, o in enumerate(obs_raw)
    )
    dis_raw = top.raw("distractors", [])
    if not isinstance(dis_raw, list):
        raise top.err("distractors", "must be an array of tables [[distractors]]")
    distractors = tuple(
        _obstacle(_Table(o, f"distractors[{i}]", path), i, "distractor", may_move=False)
        for i, o in enumerate(dis_raw)
    )

    sm = top.sub("sim", required=False)
    sim = SimSettings(
        physics_hz=sm.number("physics_hz", 120.0, positive=True),
        lockstep=sm.boolean("lockstep", True),
        latency_s=sm.number("latency_s", 0.0, nonneg=True),
        lockstep_timeout_s=sm.number("lockstep_timeout_s", 2.0, positive=True),
        duration_s=sm.number("duration_s", 60.0, positive=True),
    )
    sm.finish()

    mission = _relpath(top, "mission", base, None)

    pc = top.sub("pass", required=False)
    criteria: dict[str, float] = {}
    for k, kind in PASS_KEYS.items():
        if kind == "length":
            v = pc.length(k, None)
        else:
            v = pc.number(k, None) if pc.has(k) else None
        if v is not None:
            criteria[k if kind != "length" else f"{k}_m"] = float(v)
    pc.finish()

    wind = parse_wind(top.sub("wind")) if "wind" in data else WindSpec()
    fault_spec = parse_faults(top.sub("faults")) if "faults" in data else FaultSpec()

    sc = Scenario(
        name=top.string("name", path.stem),
        description=top.string("description", ""),
        source=path.resolve(),
        seed=int(top.number("seed", 0, nonneg=True)),
        vehicle_model=vehicle_model,
        mav_type=mav_type,
        home=home,
        start=start,
        camera=cam,
        obstacles=obstacles,
        distractors=distractors,
        sim=sim,
        mission=mission,
        pass_criteria=criteria,
        wind=wind,
        faults=fault_spec,
        fault_presets=tuple(faults),
    )
    top.finish()
    return sc
