"""The world's bad days: wind and turbulence, and the faults a flight can be given.

Scenario tables (every key optional; a bad key or value is a :class:`ScenarioError`
naming it, before anything flies):

``[wind]``
    ``speed_ft_s`` or ``speed_m_s`` (steady wind, >= 0), ``from_deg`` (the direction it
    blows *from*, clockwise from north; 90 = from the east), ``turbulence`` =
    ``"none" | "light" | "moderate" | "severe"``: JSBSim's MIL-F-8785C Dryden model
    (``atmosphere/turb-type`` 3, ttMilspec). Below 1000 ft its intensity follows the
    wind speed at 20 ft, which MIL-F-8785C sets by severity: 15 / 30 / 45 kt for light /
    moderate / severe (probability-of-exceedance curves 3 / 4 / 6 above 2000 ft, the
    10^-2 / 10^-3 / 10^-5 curves).

``[faults]``
    camera: ``frame_drop_prob``, ``frame_drop_burst`` (frames lost in a row when a drop
    starts), ``frame_latency_jitter_s`` (extra capture-to-delivery delay, uniform 0..J,
    sim time; frames may arrive out of order), ``exposure_step`` (brightness gain the
    image steps to at ``exposure_step_at_s``), ``motion_blur`` (bool; blur by the
    angular rate over ``exposure_s``); scene: ``distractors`` (count of red boxes on the
    ground near the route); own-ship: ``position_noise_m``, ``position_bias_m`` (a
    constant offset of that length, in a seeded random horizontal direction),
    ``attitude_noise_deg`` on the telemetry the companion receives; calibration:
    ``mount_error_deg = [roll, pitch, yaw]`` (the true mount differs from the
    scenario's, which the companion's mission believes); link: ``telemetry_drop_prob``,
    ``offboard_outage_at_s`` with ``offboard_outage_s`` (the companion's packets
    dropped for that long), ``companion_kill_at_s`` (killed there, restarted
    ``COMPANION_RESTART_S`` later).

Presets (``sim/scenarios/faults/NAME.toml``) hold a ``[wind]`` and/or a ``[faults]``
table; :func:`merge_presets` lays them over a scenario's own, later presets winning key
by key. Every random draw comes from a Generator seeded with the flight's seed
(:func:`fault_rng`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge.toml_table import SPEED_UNITS
from mavlink_bridge.units import KT_TO_M_S

FAULT_PRESET_DIR = Path(__file__).parents[1] / "scenarios" / "faults"
#: the restarted companion comes back this long (sim s) after it was killed
COMPANION_RESTART_S = 2.0
#: written into the record directory when a killed companion is due to restart; fly.py
#: then starts it again and the simulator waits for its first packet
RESTART_REQUEST = "restart_companion.request"
TURBULENCE_LEVELS = ("none", "light", "moderate", "severe")
#: MIL-F-8785C low-altitude turbulence: wind speed at 20 ft (m/s) by severity
TURBULENCE_W20_M_S = {"none": 0.0, "light": 15 * KT_TO_M_S, "moderate": 30 * KT_TO_M_S,
                      "severe": 45 * KT_TO_M_S}  # fmt: skip
#: MIL-F-8785C probability-of-exceedance curve index (JSBSim's milspec/severity) by severity
TURBULENCE_POE_INDEX = {"none": 0, "light": 3, "moderate": 4, "severe": 6}
#: salt mixed into the flight's seed for the fault generator (independent of sensor noise)
FAULT_SEED_SALT = 0x0FA17


@dataclass(frozen=True)
class WindSpec:
    """Steady wind (speed_m_s >= 0, from_deg: direction it blows from, clockwise from north)
    plus JSBSim turbulence (one of TURBULENCE_LEVELS)."""

    speed_m_s: float = 0.0
    from_deg: float = 0.0
    turbulence: str = "none"

    @property
    def active(self) -> bool:
        """Any wind or turbulence at all."""
        return self.speed_m_s > 0.0 or self.turbulence != "none"

    def velocity_ned_m_s(self) -> tuple[float, float, float]:
        """The steady wind as the air's velocity over the ground, F_L NED, m/s (a wind from
        the east, from_deg 90, blows towards the west: east component < 0)."""
        a = math.radians(self.from_deg)
        return (-self.speed_m_s * math.cos(a), -self.speed_m_s * math.sin(a), 0.0)


@dataclass(frozen=True)
class FaultSpec:
    """The ``[faults]`` table, SI; every fault off by default (module docstring)."""

    frame_drop_prob: float = 0.0
    frame_drop_burst: int = 1
    frame_latency_jitter_s: float = 0.0
    exposure_step: float = 1.0
    exposure_step_at_s: float = 0.0
    motion_blur: bool = False
    exposure_s: float = 0.01
    distractors: int = 0
    position_noise_m: float = 0.0
    position_bias_m: float = 0.0
    attitude_noise_deg: float = 0.0
    mount_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    telemetry_drop_prob: float = 0.0
    offboard_outage_at_s: float | None = None
    offboard_outage_s: float = 0.0
    companion_kill_at_s: float | None = None

    @property
    def camera_faults(self) -> bool:
        """Any fault that changes what the camera sends."""
        return (
            self.frame_drop_prob > 0
            or self.frame_latency_jitter_s > 0
            or self.exposure_step != 1.0
            or self.motion_blur
        )

    @property
    def telemetry_faults(self) -> bool:
        """Any fault on the own-ship telemetry the companion receives."""
        return (
            self.position_noise_m > 0
            or self.position_bias_m > 0
            or self.attitude_noise_deg > 0
            or self.telemetry_drop_prob > 0
        )

    def active(self) -> list[str]:
        """Names of the faults that are on (for logs and reports)."""
        off = FaultSpec()
        return [k for k in self.__dataclass_fields__ if getattr(self, k) != getattr(off, k)]


def _prob(t, key: str) -> float:
    v = t.number(key, 0.0, nonneg=True)
    if v > 1.0:
        raise t.err(key, f"must be a probability in [0, 1], got {v!r}")
    return v


def parse_wind(t) -> WindSpec:
    """A scenario's ``[wind]`` table (a ``mavlink_bridge.toml_table.TomlTable``) -> WindSpec."""
    key, f = t.unit_key("speed", SPEED_UNITS, required=False)
    speed = 0.0 if key is None else t.number(key, nonneg=True) * f
    w = WindSpec(
        speed_m_s=speed,
        from_deg=t.number("from_deg", 0.0),
        turbulence=t.string("turbulence", "none", TURBULENCE_LEVELS),
    )
    t.finish()
    return w


def parse_faults(t) -> FaultSpec:
    """A scenario's ``[faults]`` table (a ``mavlink_bridge.toml_table.TomlTable``) -> FaultSpec."""
    burst = t.number("frame_drop_burst", 1, positive=True)
    if burst != int(burst):
        raise t.err("frame_drop_burst", f"must be a whole number of frames, got {burst!r}")
    n_dis = t.number("distractors", 0, nonneg=True)
    if n_dis != int(n_dis) or n_dis > 50:
        raise t.err("distractors", f"must be a whole count 0..50, got {n_dis!r}")
    gain = t.number("exposure_step", 1.0, positive=True)
    if gain > 10:
        raise t.err("exposure_step", f"must be a brightness gain in (0, 10], got {gain!r}")
    mount = t.vector("mount_error_deg", [0.0, 0.0, 0.0])
    if np.any(np.abs(mount) > 30):
        raise t.err("mount_error_deg", f"each angle must be within +-30 deg, got {mount.tolist()}")
    outage_at = t.number("offboard_outage_at_s", None) if t.has("offboard_outage_at_s") else None
    outage_s = t.number("offboard_outage_s", 0.0, nonneg=True)
    if (outage_at is None) != (outage_s == 0.0):
        raise t.err(
            "offboard_outage_s" if outage_at is not None else "offboard_outage_at_s",
            "offboard_outage_at_s and offboard_outage_s (> 0) go together",
        )
    kill = t.number("companion_kill_at_s", None) if t.has("companion_kill_at_s") else None
    for k, v in (("offboard_outage_at_s", outage_at), ("companion_kill_at_s", kill)):
        if v is not None and v <= 0:
            raise t.err(k, f"must be a sim time > 0 s, got {v!r}")
    fs = FaultSpec(
        frame_drop_prob=_prob(t, "frame_drop_prob"),
        frame_drop_burst=int(burst),
        frame_latency_jitter_s=t.number("frame_latency_jitter_s", 0.0, nonneg=True),
        exposure_step=gain,
        exposure_step_at_s=t.number("exposure_step_at_s", 0.0, nonneg=True),
        motion_blur=t.boolean("motion_blur", False),
        exposure_s=t.number("exposure_s", 0.01, positive=True),
        distractors=int(n_dis),
        position_noise_m=t.number("position_noise_m", 0.0, nonneg=True),
        position_bias_m=t.number("position_bias_m", 0.0, nonneg=True),
        attitude_noise_deg=t.number("attitude_noise_deg", 0.0, nonneg=True),
        mount_error_deg=tuple(float(x) for x in mount),  # type: ignore[arg-type]
        telemetry_drop_prob=_prob(t, "telemetry_drop_prob"),
        offboard_outage_at_s=outage_at,
        offboard_outage_s=outage_s,
        companion_kill_at_s=kill,
    )
    if fs.frame_drop_prob >= 1.0:
        raise t.err("frame_drop_prob", "must be < 1 (a camera that never delivers)")
    if fs.exposure_s > 0.5:
        raise t.err("exposure_s", f"must be <= 0.5 s, got {fs.exposure_s!r}")
    t.finish()
    return fs


class PresetError(ValueError):
    """An unknown or unreadable fault preset; the message names it."""


def preset_names() -> list[str]:
    """The built-in fault presets (stems of ``sim/scenarios/faults/*.toml``)."""
    return sorted(p.stem for p in FAULT_PRESET_DIR.glob("*.toml"))


def parse_preset_list(text: str) -> tuple[str, ...]:
    """``"gusty,lossy_camera"`` -> ("gusty", "lossy_camera"); PresetError naming an unknown
    one (with the known names). A path to a .toml file is taken as a preset too."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise PresetError("--faults: give one or more preset names, comma-separated")
    for n in names:
        preset_path(n)
    return names


def preset_path(name: str) -> Path:
    """A preset name or .toml path -> its file; PresetError if there is none."""
    p = Path(name)
    if p.suffix == ".toml":
        if not p.is_file():
            raise PresetError(f"fault preset file not found: {p}")
        return p
    q = FAULT_PRESET_DIR / f"{name}.toml"
    if not q.is_file():
        import difflib

        close = difflib.get_close_matches(name, preset_names(), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise PresetError(f"unknown fault preset {name!r}{hint}; built-in: {preset_names()}")
    return q


_UNIT_SUFFIXES = ("_m_s", "_ft_s", "_m", "_ft")


def _unit_base(key: str) -> str:
    for s in _UNIT_SUFFIXES:
        if key.endswith(s):
            return key[: -len(s)]
    return key


def merge_presets(data: dict[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    """A scenario's parsed TOML ``data`` with the presets' ``[wind]`` / ``[faults]`` laid
    over it, key by key (a preset's ``speed_m_s`` replaces the scenario's ``speed_ft_s``).
    A preset with other tables or keys is a PresetError naming them."""
    out = dict(data)
    for name in names:
        path = preset_path(name)
        try:
            pre = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise PresetError(f"{path}: not valid TOML: {e}") from None
        extra = sorted(set(pre) - {"wind", "faults", "description"})
        if extra:
            raise PresetError(
                f"{path}: a fault preset holds only [wind], [faults] and description; got {extra}"
            )
        for table in ("wind", "faults"):
            if table not in pre:
                continue
            if not isinstance(pre[table], dict):
                raise PresetError(f"{path}: [{table}] must be a table")
            merged = dict(out.get(table, {}))
            for k, v in pre[table].items():
                base = _unit_base(k)
                for old in [o for o in merged if _unit_base(o) == base]:
                    del merged[old]
                merged[k] = v
            out[table] = merged
    return out


def fault_rng(seed: int, stream: int) -> np.random.Generator:
    """The seeded Generator of one fault stream (camera 1, telemetry 2, scene 3, link 4)
    of a flight with ``seed``: independent of each other and of the sensor noise."""
    return np.random.default_rng([int(seed), FAULT_SEED_SALT, int(stream)])
