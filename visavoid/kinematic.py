"""``visavoid paper-kinematic``: the paper's flight as a closed loop in one process.

Point mass (eqs. 1-2, integrated exactly for a command held over each frame), an ideal
pinhole camera (640x480, 60° horizontal FOV, looking along body x, body level, facing
the start heading), detections = true projections of the obstacle centres + seeded
Gaussian pixel noise, the avoider with :meth:`AvoiderConfig.paper` (d = 100 ft, T = 4 s,
z-test 3, r0 = 300/800 ft, σ_r = 50 ft). The geometry comes from a scenario file, the
simulator's own (``--scenario``, default ``sim/scenarios/paper.toml``: start (200, 0,
-400) ft at (50, 0, 0) ft/s, obstacles at (600, 50, -420) and (1200, 0, -400) ft): its
``[start]``, ``[[obstacles]]``, ``[camera] noise_px``, ``[pass] min_separation`` and its
mission's waypoints (fly to the first avoiding waypoint with the avoider, then on to the
next with a simple stop-at-point law, and stop). Only those keys are read here; the
simulator's reader checks the rest.

Writes DIR/metrics.json and PNG plots; exit code 0 iff the paper's criteria hold:
min separation >= 100 ft from both obstacles, waypoint miss < 1 ft, estimation error
< 10 ft for each obstacle at its closest approach.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavlink_bridge.rotations import euler_to_R
from mavlink_bridge.toml_table import LENGTH_UNITS, TomlTable
from mavlink_bridge.units import FT_TO_M
from visavoid.companion.mission import MissionError, load_mission
from visavoid.core.avoider import Avoider, AvoiderConfig, AvoiderStep
from visavoid.core.camera import CameraModel
from visavoid.core.legs import LegFrame
from visavoid.core.types import OwnShipState, PixelMeasurement

#: the paper's scenario file, installed beside this package (the simulator's data)
PAPER_SCENARIO = Path(__file__).resolve().parents[1] / "sim" / "scenarios" / "paper.toml"
# pass criteria beyond the scenario's min separation (tighter than the SITL's: no
# vehicle dynamics, an ideal camera)
WAYPOINT_MISS_FT = 1.0
ESTIMATION_ERROR_FT = 10.0

FRAME_RATE_HZ = 30.0
SUBSTEPS = 10  # separation is sampled this many times per frame (exact parabola)
STOP_OMEGA_RAD_S = 0.5  # basic stop-at-point law: a = ω²e - 2ωv (critically damped)
STOP_TIMEOUT_S = 60.0


def ft(v: object) -> np.ndarray:
    """Feet -> metres, as a float array."""
    return np.asarray(v, dtype=float) * FT_TO_M


class KinematicScenarioError(ValueError):
    """A scenario file the kinematic flight cannot read; names the file and the key."""


class _Table(TomlTable):
    error = KinematicScenarioError


@dataclass(frozen=True)
class KinematicScenario:
    """The geometry of one kinematic flight (SI, F_L NED). Arrays are (3,)."""

    name: str
    start_position_ned_m: np.ndarray
    start_velocity_ned_m_s: np.ndarray
    R_LB: np.ndarray  # (3, 3) the body attitude held through the flight
    waypoint_ned_m: np.ndarray  # end of the avoiding leg
    terminal_ned_m: np.ndarray  # where the flight stops
    obstacle_centres_ned_m: tuple[np.ndarray, ...]  # at t = 0
    obstacle_velocities_ned_m_s: tuple[np.ndarray, ...]
    obstacle_radii_m: tuple[float, ...]
    noise_px: float
    min_separation_m: float


def _read(path: Path) -> _Table:
    if not path.is_file():
        raise KinematicScenarioError(f"scenario file not found: {path}")
    try:
        return _Table(tomllib.loads(path.read_text()), "", path)
    except tomllib.TOMLDecodeError as e:
        raise KinematicScenarioError(f"{path}: not valid TOML: {e}") from None


def _obstacles(top: _Table, path: Path) -> tuple[tuple, tuple, tuple]:
    """A scenario table's ``[[obstacles]]`` -> (centres (3,) m, velocities (3,) m/s,
    radii m), NED, each a tuple in file order."""
    obstacles = top.raw("obstacles", [])
    if not isinstance(obstacles, list):
        raise top.err("obstacles", "must be an array of tables [[obstacles]]")
    obs = [_Table(o, f"obstacles[{i}]", path) for i, o in enumerate(obstacles)]
    return (
        tuple(t.length_vec("position") for t in obs),
        tuple(t.speed_vec("velocity", [0.0] * 3) for t in obs),
        tuple(t.length("radius", positive=True) for t in obs),
    )


def read_obstacles(path: str | Path) -> tuple[str, tuple, tuple, tuple]:
    """A scenario file's name and its obstacles only (no start or mission needed): (name,
    centres (3,) m, velocities (3,) m/s, radii m), NED."""
    path = Path(path)
    top = _read(path)
    return (top.string("name", path.stem), *_obstacles(top, path))


def load_kinematic_scenario(path: str | Path = PAPER_SCENARIO) -> KinematicScenario:
    """Read the geometry of a simulator scenario file (and its mission's waypoints) ->
    KinematicScenario. The mission's first avoiding waypoint ends the avoiding leg; the
    waypoint after it is the terminal point (the same point if it is the last)."""
    path = Path(path)
    top = _read(path)
    st = top.sub("start")
    roll, pitch, yaw = np.radians(st.vector("attitude_deg", [0.0, 0.0, 0.0]))
    centres, velocities, radii = _obstacles(top, path)
    try:
        mission = load_mission(path.parent / top.string("mission"))
    except MissionError as e:
        raise KinematicScenarioError(f"{path}: mission: {e}") from None
    wps = [w.position_ned_m for w in mission.waypoints]
    k = next((i for i, w in enumerate(mission.waypoints) if w.avoid), None)
    if k is None:
        raise top.err("mission", "its mission has no avoiding leg (avoid = true)")
    return KinematicScenario(
        name=top.string("name", path.stem),
        start_position_ned_m=st.length_vec("position"),
        start_velocity_ned_m_s=st.speed_vec("velocity", [0.0, 0.0, 0.0]),
        R_LB=euler_to_R(float(roll), float(pitch), float(yaw)),
        waypoint_ned_m=np.asarray(wps[k], dtype=float),
        terminal_ned_m=np.asarray(wps[min(k + 1, len(wps) - 1)], dtype=float),
        obstacle_centres_ned_m=centres,
        obstacle_velocities_ned_m_s=velocities,
        obstacle_radii_m=radii,
        noise_px=top.sub("camera", required=False).number("noise_px", 1.0, nonneg=True),
        min_separation_m=top.sub("pass", required=False).quantity(
            "min_separation", LENGTH_UNITS, 100.0 * FT_TO_M, positive=True
        ),
    )


@dataclass
class FlightLog:
    """What one kinematic flight recorded (SI, F_L). Arrays per frame unless noted."""

    t_s: list[float] = field(default_factory=list)
    pos_m: list[np.ndarray] = field(default_factory=list)
    vel_m_s: list[np.ndarray] = field(default_factory=list)
    accel_cmd_m_s2: list[np.ndarray] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    critical_id: list[int | None] = field(default_factory=list)
    # per track id: (t, estimated obstacle position (3,), σ diag (3,), velocity (3,))
    estimates: dict[int, list[tuple[float, np.ndarray, np.ndarray]]] = field(default_factory=dict)
    # per obstacle index: the track ids its measurements went to, in order
    assoc: dict[int, list[int | None]] = field(default_factory=dict)
    # fine-sampled true distance to each obstacle centre: (t, d0, d1, ...)
    dist: list[tuple[float, ...]] = field(default_factory=list)
    n_measurements: int = 0
    # the avoider's own steps (keep_steps), in the leg frame ``leg`` it works in
    steps: list[AvoiderStep] = field(default_factory=list)
    leg: LegFrame | None = None


@dataclass(frozen=True)
class FlightResult:
    """Outcome of :func:`fly_paper`. metrics: the JSON-ready figures; passed: paper criteria."""

    metrics: dict
    passed: bool
    log: FlightLog
    scenario: KinematicScenario


def _obstacle_main_track(ids: list[int | None]) -> int | None:
    vals = [i for i in ids if i is not None]
    if not vals:
        return None
    u, c = np.unique(vals, return_counts=True)
    return int(u[np.argmax(c)])


def fly_paper(
    *,
    scenario: KinematicScenario | None = None,
    seed: int = 1,
    margin_m: float | None = None,
    noise_px: float | None = None,
    config: AvoiderConfig | None = None,
    frame_rate_hz: float = FRAME_RATE_HZ,
    keep_steps: bool = False,
    camera: CameraModel | None = None,
    R_LB: np.ndarray | None = None,
    obstacles_ft: tuple[tuple[float, float, float], ...] | None = None,
    latency_s: float = 0.0,
    obstacle_velocities_ft_s: tuple[tuple[float, float, float], ...] | None = None,
    obstacle_truth: list[list[float]] | None = None,
    on_avoider: Callable[[Avoider], None] | None = None,
) -> FlightResult:
    """Fly a scenario once (default: the paper's, :data:`PAPER_SCENARIO`). seed seeds
    the pixel noise (numpy Generator); noise_px: its sigma (default the scenario's);
    margin_m overrides the config's safety margin (None: the config's default);
    config: avoider parameters (default :meth:`AvoiderConfig.paper`); camera: the
    camera both renders the detections (OpenCV projection, with its distortion) and
    is given to the avoider (default: ideal 640x480 pinhole, 60° HFOV); R_LB: fixed
    body attitude, body FRD -> F_L (default the scenario's start attitude);
    obstacles_ft: obstacle centres (ft, F_L) instead of the scenario's;
    latency_s: the command computed at a frame takes effect this much later (a whole
    number of frames, e.g. the paper's 0.12 s image processing);
    obstacle_velocities_ft_s: per obstacle its constant velocity (ft/s, F_L; None: the
    scenario's, or static with obstacles_ft), its centre at t = 0 being obstacles_ft;
    obstacle_truth: if given, a list that receives one row per frame: t and every
    obstacle's true centre (m); on_avoider: called with the avoider before the first
    frame (the estimator bench times its steps)."""
    sc = load_kinematic_scenario() if scenario is None else scenario
    noise_px = sc.noise_px if noise_px is None else noise_px
    rng = np.random.default_rng(seed)
    cfg = config if config is not None else AvoiderConfig.paper()
    if margin_m is not None:
        cfg = AvoiderConfig(**{**cfg.__dict__, "margin_m": float(margin_m)})
    camera = CameraModel.from_hfov(640, 480, 60.0) if camera is None else camera
    avoider = Avoider(cfg, camera)
    if on_avoider is not None:
        on_avoider(avoider)
    R_LB = sc.R_LB if R_LB is None else np.asarray(R_LB, dtype=float)  # holds heading
    R_CL = (R_LB @ camera.R_BC).T
    if obstacles_ft is None:
        obstacles0 = list(sc.obstacle_centres_ned_m)
    else:
        obstacles0 = [ft(o) for o in obstacles_ft]
    if obstacle_velocities_ft_s is None:
        if obstacles_ft is None:
            velocities = list(sc.obstacle_velocities_ned_m_s)
        else:
            velocities = [np.zeros(3) for _ in obstacles0]
    else:
        velocities = [ft(w) for w in obstacle_velocities_ft_s]
        if len(velocities) != len(obstacles0):
            raise ValueError("obstacle_velocities_ft_s: one velocity per obstacle")

    def centres(t_s: float) -> list[np.ndarray]:
        return [o + w * t_s for o, w in zip(obstacles0, velocities, strict=True)]

    obstacles = obstacles0
    wp, terminal = sc.waypoint_ned_m, sc.terminal_ned_m
    delay_frames = round(latency_s * frame_rate_hz)
    pending: list[np.ndarray] = []
    pos, vel = sc.start_position_ned_m.copy(), sc.start_velocity_ned_m_s.copy()
    # the avoiding leg's frame, as the companion flies it (visavoid.core.legs): the core
    # works in it, the waypoint is reached where the along-leg coordinate (p - wp)·u
    # crosses zero (eq. 3's X = X_wp)
    leg = LegFrame.between(pos, wp)
    u_leg = leg.R_NL[:, 0]
    accel = np.zeros(3)
    dt = 1.0 / frame_rate_hz
    log = FlightLog(assoc={k: [] for k in range(len(obstacles))}, leg=leg)
    t = 0.0
    wp_miss_m: float | None = None
    wp_time_s: float | None = None
    phase = "avoid"
    t_stop_start = None
    while True:
        # ---- camera frame at t
        meas: list[PixelMeasurement] = []
        meas_obs: list[int] = []
        obstacles = centres(t)
        if obstacle_truth is not None:
            obstacle_truth.append([t, *np.concatenate(obstacles).tolist()])
        if phase == "avoid":
            X_C = np.array([R_CL @ (o - pos) for o in obstacles])
            vis = camera.in_view(X_C)
            if vis.any():
                uv = camera.project(X_C[vis]) + rng.normal(0.0, noise_px, (int(vis.sum()), 2))
                for k, (u, v) in zip(np.flatnonzero(vis), uv, strict=True):
                    if camera.pixel_in_image(u, v):
                        meas.append(PixelMeasurement(float(u), float(v), None))
                        meas_obs.append(int(k))
            own = OwnShipState(t, pos, vel, accel, R_LB)
            out = avoider.step(leg.own_to_leg(own), meas, leg.waypoint_leg_m)
            log.n_measurements += len(meas)
            for k, tid in zip(meas_obs, out.measurement_track_ids, strict=True):
                log.assoc[k].append(tid)
            for tr in out.tracks:
                log.estimates.setdefault(tr.track_id, []).append(
                    (
                        t,
                        leg.point_to_ned(tr.obstacle_position_ned_m),
                        np.sqrt(np.diag(leg.R_NL @ tr.covariance_ned_m2 @ leg.R_NL.T)),
                        leg.to_ned(tr.velocity_ned_m_s),
                    )
                )
            if keep_steps:
                log.steps.append(out)
            a_new = leg.to_ned(out.accel_cmd_ned_m_s2)
            log.mode.append(out.mode)
            log.critical_id.append(out.critical_track_id)
        else:
            e = terminal - pos
            a_new = STOP_OMEGA_RAD_S**2 * e - 2.0 * STOP_OMEGA_RAD_S * vel
            n = float(np.linalg.norm(a_new))
            if n > cfg.accel_limit_m_s2:
                a_new *= cfg.accel_limit_m_s2 / n
            log.mode.append("stop")
            log.critical_id.append(None)
        log.t_s.append(t)
        log.pos_m.append(pos.copy())
        log.vel_m_s.append(vel.copy())
        log.accel_cmd_m_s2.append(a_new.copy())
        pending.append(a_new)
        accel = pending.pop(0) if len(pending) > delay_frames else accel
        # ---- integrate eqs. (1-2) over the frame, exactly, sampling the separation
        h = dt / SUBSTEPS
        for _ in range(SUBSTEPS):
            p_next = pos + vel * h + 0.5 * accel * h * h
            if phase == "avoid" and (pos - wp) @ u_leg < 0.0 <= (p_next - wp) @ u_leg:
                # interpolate the crossing of X_wp (eq. 3) within the substep
                lo, hi = 0.0, h
                for _ in range(50):
                    mid = 0.5 * (lo + hi)
                    if (pos + vel * mid + 0.5 * accel * mid * mid - wp) @ u_leg < 0.0:
                        lo = mid
                    else:
                        hi = mid
                pc = pos + vel * hi + 0.5 * accel * hi * hi
                wp_miss_m = float(np.linalg.norm(np.cross(u_leg, pc - wp)))
                wp_time_s = t + hi
            vel = vel + accel * h
            pos = p_next
            t += h
            log.dist.append((t, *[float(np.linalg.norm(o - pos)) for o in centres(t)]))
        t = round(t * frame_rate_hz) / frame_rate_hz
        if phase == "avoid" and wp_miss_m is not None:
            phase = "stop"
            t_stop_start = t
        if phase == "stop":
            assert t_stop_start is not None
            done = np.linalg.norm(terminal - pos) < 0.05 and np.linalg.norm(vel) < 0.05
            if done or t - t_stop_start > STOP_TIMEOUT_S:
                break
        if t > 200.0:  # never reached the waypoint: stop the run, it fails
            break
    return FlightResult(
        *_metrics(log, obstacles0, velocities, cfg, wp_miss_m, wp_time_s, terminal, pos, seed, sc),
        scenario=sc,
    )


def _metrics(log, obstacles, velocities, cfg, wp_miss_m, wp_time_s, terminal, pos, seed, sc):
    dist = np.array(log.dist)
    per_obs = []
    ok = wp_miss_m is not None and wp_miss_m < WAYPOINT_MISS_FT * FT_TO_M
    for k, o in enumerate(obstacles):
        i = int(np.argmin(dist[:, 1 + k]))
        t_ca, d_min = float(dist[i, 0]), float(dist[i, 1 + k])
        tid = _obstacle_main_track(log.assoc[k])
        est_err = vel_err = None
        if tid is not None:
            hist = log.estimates[tid]
            times = np.array([h[0] for h in hist])
            j = int(np.argmin(np.abs(times - t_ca)))
            est_err = float(np.linalg.norm(hist[j][1] - (o + velocities[k] * times[j])))
            vel_err = float(np.linalg.norm(hist[j][3] - velocities[k]))
        n_meas = len(log.assoc[k])
        wrong = sum(1 for x in log.assoc[k] if x is not None and x != tid)
        dropped = sum(1 for x in log.assoc[k] if x is None)
        per_obs.append(
            {
                "name": f"obstacle{k + 1}",
                "position_m": o.tolist(),
                "position_ft": (o / FT_TO_M).tolist(),
                "min_separation_m": d_min,
                "min_separation_ft": d_min / FT_TO_M,
                "time_of_closest_approach_s": t_ca,
                "track_id": tid,
                "estimation_error_at_closest_m": est_err,
                "estimation_error_at_closest_ft": None if est_err is None else est_err / FT_TO_M,
                "velocity_m_s": velocities[k].tolist(),
                "velocity_error_at_closest_m_s": vel_err,
                "n_measurements": n_meas,
                "measurements_not_on_its_track": wrong,
                "measurements_dropped": dropped,
            }
        )
        ok = ok and d_min >= sc.min_separation_m
        ok = ok and est_err is not None and est_err < ESTIMATION_ERROR_FT * FT_TO_M
    final_err = float(np.linalg.norm(terminal - pos))
    metrics = {
        "scenario": f"{sc.name} (kinematic point mass, ideal pinhole 640x480, 60 deg HFOV)",
        "seed": seed,
        "margin_m": cfg.margin_m,
        "margin_ft": cfg.margin_m / FT_TO_M,
        "d_m": cfg.d_m,
        "d_ft": cfg.d_m / FT_TO_M,
        "obstacles": per_obs,
        "waypoint_miss_m": wp_miss_m,
        "waypoint_miss_ft": None if wp_miss_m is None else wp_miss_m / FT_TO_M,
        "waypoint_time_s": wp_time_s,
        "final_position_error_m": final_err,
        "final_position_error_ft": final_err / FT_TO_M,
        "n_tracks": len(log.estimates),
        "n_frames": sum(1 for m in log.mode if m != "stop"),
        "n_measurements": log.n_measurements,
        "max_accel_cmd_m_s2": float(np.max(np.linalg.norm(np.array(log.accel_cmd_m_s2), axis=1))),
        "criteria": {
            "min_separation_ft": sc.min_separation_m / FT_TO_M,
            "waypoint_miss_ft": WAYPOINT_MISS_FT,
            "estimation_error_at_closest_ft": ESTIMATION_ERROR_FT,
        },
        "passed": bool(ok),
    }
    return metrics, bool(ok), log


def plot(result: FlightResult, out_dir: Path, d_ft: float) -> list[Path]:
    """Write trajectory.png, distance.png, estimation_error.png, acceleration.png to out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = result.log
    obstacles = [np.asarray(o["position_m"]) for o in result.metrics["obstacles"]]
    P = np.array(log.pos_m) / FT_TO_M
    t = np.array(log.t_s)
    files = []

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained")
    ax1.plot(P[:, 0], P[:, 1], "b-", label="vehicle")
    ax2.plot(P[:, 0], -P[:, 2], "b-")
    for k, o in enumerate(obstacles):
        of = o / FT_TO_M
        for ax, c in ((ax1, of[1]), (ax2, -of[2])):
            ax.add_patch(plt.Circle((of[0], c), d_ft, color="r", fill=False, ls="--"))
            r_ft = result.scenario.obstacle_radii_m[k] / FT_TO_M
            ax.add_patch(plt.Circle((of[0], c), r_ft, color="r", alpha=0.5))
        for tid, hist in log.estimates.items():
            if tid == result.metrics["obstacles"][k]["track_id"]:
                E = np.array([h[1] for h in hist]) / FT_TO_M
                ax1.plot(E[:, 0], E[:, 1], "m.", ms=1)
                ax2.plot(E[:, 0], -E[:, 2], "m.", ms=1)
    for ax in (ax1, ax2):
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True)
    W = np.array([result.scenario.waypoint_ned_m, result.scenario.terminal_ned_m]) / FT_TO_M
    ax1.plot(W[:, 0], W[:, 1], "gs")
    ax1.set_ylabel("east (ft)")
    ax2.set_ylabel("altitude (ft)")
    ax2.set_xlabel("north (ft)")
    ax1.set_title("Vehicle trajectory (d circles dashed, estimates magenta)")
    files.append(out_dir / "trajectory.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    D = np.array(log.dist)
    fig, ax = plt.subplots(figsize=(8, 4))
    for k in range(len(obstacles)):
        ax.plot(D[:, 0], D[:, 1 + k] / FT_TO_M, label=f"obstacle{k + 1}")
    ax.axhline(d_ft, color="r", ls="--", label=f"d = {d_ft:.0f} ft")
    ax.set_ylim(0, 500)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (ft)")
    ax.legend()
    ax.grid(True)
    ax.set_title("Distance from obstacles")
    files.append(out_dir / "distance.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for k, o in enumerate(obstacles):
        tid = result.metrics["obstacles"][k]["track_id"]
        if tid is None:
            continue
        hist = log.estimates[tid]
        th = np.array([h[0] for h in hist])
        E = (np.array([h[1] for h in hist]) - o) / FT_TO_M
        S = np.array([h[2] for h in hist]) / FT_TO_M
        for a, ax in enumerate(axes):
            (line,) = ax.plot(th, E[:, a], label=f"obstacle{k + 1} (track {tid})")
            ax.plot(th, 3 * S[:, a], ":", color=line.get_color())
            ax.plot(th, -3 * S[:, a], ":", color=line.get_color())
    for a, ax in enumerate(axes):
        ax.set_ylabel(f"e_{'XYZ'[a]} (ft)")
        ax.set_ylim(-250, 250)
        ax.grid(True)
    axes[0].legend()
    axes[0].set_title("Position estimation errors (dotted: ±3σ)")
    axes[-1].set_xlabel("t (s)")
    files.append(out_dir / "estimation_error.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    A = np.array(log.accel_cmd_m_s2) / FT_TO_M
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, A[:, 1], label="a_y (east)")
    ax.plot(t, A[:, 2], label="a_z (down)")
    crit = np.array([c is not None for c in log.critical_id])
    ax.fill_between(t, -40, 40, where=crit, color="orange", alpha=0.2, label="critical")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("accel command (ft/s²)")
    ax.legend()
    ax.grid(True)
    files.append(out_dir / "acceleration.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def main(argv: list[str] | None = None) -> int:
    """``visavoid paper-kinematic --out DIR [--scenario FILE] [--seed N] [--margin-ft X]``;
    0 iff criteria hold."""
    ap = argparse.ArgumentParser(
        prog="visavoid paper-kinematic", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", required=True, type=Path, help="run directory to write")
    ap.add_argument(
        "--scenario",
        type=Path,
        default=PAPER_SCENARIO,
        help="scenario file to read the geometry from (default: the paper's)",
    )
    ap.add_argument("--seed", type=int, default=1, help="pixel-noise seed (default 1)")
    ap.add_argument(
        "--margin-ft", type=float, default=None, help="safety margin added to d (default: 10 ft)"
    )
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if args.margin_ft is not None and not (math.isfinite(args.margin_ft) and args.margin_ft >= 0):
        ap.error(f"--margin-ft must be >= 0, got {args.margin_ft}")
    margin_m = None if args.margin_ft is None else args.margin_ft * FT_TO_M
    try:
        scenario = load_kinematic_scenario(args.scenario)
    except KinematicScenarioError as e:
        print(f"visavoid paper-kinematic: {e}", file=sys.stderr)
        return 2
    res = fly_paper(scenario=scenario, seed=args.seed, margin_m=margin_m)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(res.metrics, indent=2) + "\n")
    files = plot(res, out, res.metrics["d_ft"])
    m = res.metrics
    print(
        f"paper-kinematic: seed {m['seed']}, margin {m['margin_ft']:.1f} ft, {m['n_tracks']} tracks"
    )
    for o in m["obstacles"]:
        e = o["estimation_error_at_closest_ft"]
        print(
            f"  {o['name']}: min separation {o['min_separation_ft']:.1f} ft "
            f"({o['min_separation_m']:.2f} m), estimation error at closest approach "
            f"{'n/a' if e is None else f'{e:.1f} ft'}"
        )
    wm = m["waypoint_miss_ft"]
    print(
        f"  waypoint miss {'not reached' if wm is None else f'{wm:.4f} ft'}; "
        f"final position error {m['final_position_error_ft']:.2f} ft"
    )
    print(
        f"  {'PASS' if res.passed else 'FAIL'} (>= {m['criteria']['min_separation_ft']:.0f} ft, "
        f"miss < "
        f"{WAYPOINT_MISS_FT:.0f} ft, estimation < {ESTIMATION_ERROR_FT:.0f} ft)"
    )
    print(f"  wrote {out / 'metrics.json'}")
    for f in files:
        print(f"  wrote {f}")
    return 0 if res.passed else 1


if __name__ == "__main__":
    sys.exit(main())
