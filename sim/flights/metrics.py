"""Flight metrics: join the simulator's truth with the companion's log.

Inputs (a run directory, see ``sim/flights/fly.py``):

- the truth log (vehicle truth per physics sample: time s, position/velocity/
  acceleration F_L NED SI) and the camera truth (per frame and obstacle: the
  true pixel projection of its centre and whether it was drawn);
- the companion log tables (``companion/frames.csv``, ``measurements.csv``,
  ``tracks.csv``): which measurement went to which track and each track's
  estimate (relative position ``rel_*_m`` and, from companions that estimate it, the
  obstacle's velocity ``obs_vel_*_m_s``, both NED SI). The simulator never imports
  ``visavoid``: the CSV columns are the contract (``visavoid/companion/complog.py`` documents them);
- the obstacles' truth (``obstacles.csv``, :func:`read_obstacles`: centre at t = 0 and
  constant velocity), the same as the scenario's, which the metrics take.

The metrics (``METRIC_UNITS`` names each key's unit; lengths are SI with the
paper's feet beside them under ``*_ft``):

- ``min_separation_m``: per obstacle (scenario order), the least distance from
  the vehicle to the obstacle's centre over the flight (the paper's ‖X‖ ≥ d); a moving
  obstacle's centre where it is at each truth sample (``Obstacle.position_at``).
- ``waypoint_miss_m``: distance from each avoiding waypoint where the vehicle
  crosses the plane through it perpendicular to its leg (the paper's (3) at t_f; the
  leg from the previous waypoint, or from the start for the first; each searched
  after the previous one's); the largest if several.
- ``final_position_error_m``: distance from the final waypoint at the end.
- ``estimation_error_at_closest_m``: per obstacle, ‖estimated − true relative
  position‖ of the track that belongs to it, at the last companion frame at or
  before the closest approach; NaN if no track ever belonged to it. Of two or more
  of its tracks alive at that frame (a duplicate), the one a measurement updated last: a
  track born of a few measurements near its disc and coasted since is not its estimate
  (seen: layout 0297 under distractors, a duplicate last updated at 6.4 s, 300 m off,
  judged in place of the track that measured the sphere until 8 s, 0.11 m off, because
  the log lists it after). The choice uses only what the companion knows, not the
  truth; the most measurements or the smallest sigma chose worse (a far sphere's
  early track, measured without parallax, over its later one: 0221, 37-150 m). Its pass criterion
  judges the obstacles the avoidance acted on (``avoided``: a track of theirs was
  critical at some frame) and any passed within d. The truth is the obstacle's relative
  position at that frame's time, moving with a moving obstacle: a sphere passed far away without a
  manoeuvre was never a threat, and a range estimate from bearings is poor for it by
  nature (seen: 570-810 ft errors for spheres passed at 180 ft and more). Each is
  judged by its error less the clearance it was passed with beyond d, max(0, sep − d):
  at or within d that is the paper's error, and a sphere passed at 175 ft may be 75 ft
  off before its error counts — an estimate that far off could not have brought the
  vehicle within d of it, and bearings give a range that far off no better (seen: 66 ft
  for a sphere acted on and passed at 175 ft). The criterion's value is the largest
  such excess.
- ``velocity_error_at_closest_m_s``: per obstacle, ‖estimated − true obstacle velocity‖
  (NED, m/s) of the same track at the same frame, from ``tracks.csv``'s ``obs_vel_n_m_s,
  obs_vel_e_m_s, obs_vel_d_m_s`` (a static-model track writes 0, 0, 0: its error is the
  obstacle's speed); NaN if no track belonged to it or the log has no such columns (an
  older companion). Reported, not a pass criterion.
- ``avoided``: per obstacle, whether a track of it was ever critical.
- ``association_errors``: measurements given to a track that belongs to a
  different obstacle. Each measurement is matched to the obstacle whose true
  projection is nearest (within the sphere's image radius + ``GATE_PX``); a
  track belongs to the obstacle most of its measurements came from (a sphere wholly
  hidden behind a nearer one, its image disc inside the nearer one's, shows no pixel
  and is no measurement's source; nor is a sphere inside the disc of a larger one of its
  colour). A measurement of two overlapping discs whose centres it lies nearly as near —
  the second within one ``sigma_px`` of the measurement's own of the first, the blob is
  their union — is ``ambiguous``: it counts for neither sphere, in the votes or as an
  error (``ambiguous_measurements`` counts them). A track that keeps one sphere's
  measurements and then takes the other's, once they are apart, still errs. Unless more of
  them were near no obstacle (a track of a false detection, say a ``distractors``
  box, that once took a measurement near a sphere belongs to none).
  ``false_measurements`` counts measurements near no obstacle,
  ``duplicate_tracks`` extra tracks for one obstacle (reported, not a pass rule).
- ``realtime_factor``: simulated seconds flown over the wall-clock seconds that
  simulating them took (from the simulator's start to its last physics step).
- ``companion_latency_ms``: median and p99 of frame received -> setpoint sent.
- ``camera_frames_dropped``: the companion's camera-stream drops by reason (corrupt,
  truncated, bad_version, duplicate, out_of_order, outliers, late_frames, decode_errors,
  size_mismatch), and ``mavlink_datagrams_dropped`` its MAVLink link's, from the last
  ``camera_dropped`` / ``mavlink_dropped`` rows of its ``events.csv`` (``reason=count``
  pairs; empty if it dropped nothing).
"""

from __future__ import annotations

import csv
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mavlink_bridge.complog_schema import read_log_table
from mavlink_bridge.units import FT_TO_M
from sim.flights.faults import COMPANION_RESTART_S
from sim.scenarios.scenario import Obstacle, Scenario

GATE_PX = 4.0
#: associate(): a measurement's source is ambiguous when a second overlapping disc's
#: centre is within this many of its sigma_px of as near as the nearest's
AMBIGUOUS_SIGMAS = 1.0
#: meas_obstacle of an ambiguous measurement (-1: near no obstacle)
AMBIGUOUS = -2
#: a leg that stops at its waypoint counts as arrived this close to the waypoint's plane (m)
STOP_SHORT_M = 1.0

METRIC_UNITS = {
    "passed": "bool: every pass criterion of the scenario holds",
    "criteria": "per criterion: {limit, value, ok}, SI units as the key says",
    "min_separation_m": "m, per obstacle in scenario order (centre distance)",
    "waypoint_miss_m": "m, where the vehicle crosses the waypoint's plane across its leg",
    "final_position_error_m": "m, distance from the final waypoint at the end of the flight",
    "estimation_error_at_closest_m": "m, per obstacle, |estimate - truth| of its track",
    "velocity_error_at_closest_m_s": (
        "m/s, per obstacle, |estimated - true obstacle velocity| (NED) of its track at "
        "closest approach; null if untracked or the companion log has no obs_vel_* columns"
    ),
    "association_errors": "count of measurements assigned to another obstacle's track",
    "false_measurements": "count of measurements near no obstacle's true projection",
    "ambiguous_measurements": (
        "count of measurements of two overlapping discs, within one sigma_px of equally near "
        "both centres: no association error whichever track took them"
    ),
    "duplicate_tracks": "count of tracks beyond one per obstacle",
    "measurements": "count of pixel measurements the companion used",
    "realtime_factor": "simulated s / wall_time_s",
    "companion_latency_ms": "ms, {median, p99}: frame received -> setpoint sent",
    "camera_frames_dropped": "count per reason: camera datagrams/frames the companion dropped",
    "mavlink_datagrams_dropped": "count per reason: MAVLink datagrams the companion dropped",
    "vehicle_link_stats": "counts per link of the simulator: messages in/out, drops by reason",
    "closest_approach_time_s": "s, vehicle clock, per obstacle",
    "waypoint_time_s": "s, vehicle clock, per avoiding waypoint: when it was crossed",
    "sim_duration_s": "s, simulated time flown",
    "wall_time_s": "s, wall clock of the flight (sim start to its last physics step)",
    "lockstep_wait_s": "s, of wall_time_s, the time the simulator waited for the companion",
    "seed": "int, the scenario's random seed used",
    "versions": "package versions",
    "*_ft": "the same length in feet (the paper's units)",
    "*_ft_s": "the same speed in ft/s (the paper's units)",
}


def companion_drops(events_csv: Path) -> dict[str, dict[str, int]]:
    """The last ``camera_dropped`` and ``mavlink_dropped`` events of a companion log ->
    {"camera": {reason: count}, "mavlink": {...}} (empty dicts if there are none)."""
    out: dict[str, dict[str, int]] = {"camera": {}, "mavlink": {}}
    try:
        with open(events_csv, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return out
    for row in rows:
        kind = {"camera_dropped": "camera", "mavlink_dropped": "mavlink"}.get(row.get("kind"))
        if kind is None:
            continue
        counts = {}
        for item in (row.get("text") or "").split():
            k, sep, v = item.partition("=")
            if sep and v.isdigit():
                counts[k] = int(v)
        out[kind] = counts
    return out


def mission_waypoints(path: Path) -> list[tuple[np.ndarray, bool]]:
    """The waypoints of a companion mission file: [(position_ned_m (3,), avoid)]. The
    mission's own loader lives in ``visavoid``; this reads only the two keys it needs."""
    data = tomllib.loads(Path(path).read_text())
    out = []
    for w in data.get("waypoints", []):
        if "position_m" in w:
            p = np.array(w["position_m"], float)
        else:
            p = np.array(w["position_ft"], float) * FT_TO_M
        out.append((p, bool(w.get("avoid", True))))
    return out


def read_obstacles(run_dir: str | Path) -> tuple[Obstacle, ...]:
    """The obstacles of a flight from its run directory's ``obstacles.csv`` (written by the
    simulator, ``sim/flights/fly_serve.py``), in scenario order: each one's centre at t = 0 of the
    vehicle clock (NED, m), constant velocity (NED, m/s) and radius (m); distractors are
    left out. So ``read_obstacles(run)[j].position_at(t)`` is obstacle j's true centre at
    time t without the scenario file. () if the file is absent (an older run)."""
    path = Path(run_dir) / "obstacles.csv"
    if not path.is_file():
        return ()
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("kind") == "obstacle"]
    rows.sort(key=lambda r: int(r["index"]))
    return tuple(
        Obstacle(
            name=r["name"],
            position_ned_m=np.array([float(r[f"pos_{a}_m"]) for a in "ned"]),
            radius_m=float(r["radius_m"]),
            velocity_ned_m_s=np.array([float(r[f"vel_{a}_m_s"]) for a in "ned"]),
        )
        for r in rows
    )


def ned_columns(t: dict[str, np.ndarray], prefix: str, suffix: str) -> np.ndarray:
    """The columns ``{prefix}_n_{suffix}``, ``_e_``, ``_d_`` of a table -> (N, 3) NED."""
    return np.stack([t[f"{prefix}_{a}_{suffix}"] for a in ("n", "e", "d")], axis=1)


def _interp_rows(t: np.ndarray, X: np.ndarray, tq: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tq, t, X[:, k]) for k in range(X.shape[1])], axis=1)


def _crossing(
    t: np.ndarray, P: np.ndarray, start_m: np.ndarray, waypoint_m: np.ndarray, after_s: float
) -> tuple[float, np.ndarray] | None:
    """Where the trajectory (t (N,), P (N, 3) NED) after ``after_s`` first crosses the plane
    through the waypoint perpendicular to the leg start -> waypoint (the paper's t_f): (time
    s, position). A leg that stops at its waypoint may end a hair short of the plane: then
    the point of the trajectory furthest along the leg, if within ``STOP_SHORT_M`` of it.
    None if the leg never got there."""
    axis = waypoint_m - start_m
    axis = axis / np.linalg.norm(axis)
    ahead = (P - waypoint_m) @ axis  # signed distance past the plane, m
    ok = t >= after_s
    idx = np.nonzero(ok[:-1] & (ahead[:-1] < 0.0) & (ahead[1:] >= 0.0))[0]
    if len(idx):
        i = int(idx[0])
        s = -ahead[i] / (ahead[i + 1] - ahead[i])
        return float(t[i] + s * (t[i + 1] - t[i])), P[i] + s * (P[i + 1] - P[i])
    if not np.any(ok):
        return None
    k = int(np.flatnonzero(ok)[np.argmax(ahead[ok])])
    if ahead[k] < -STOP_SHORT_M:
        return None
    return float(t[k]), P[k] - ahead[k] * axis


def _wholly_hidden(
    cam_truth: dict[str, np.ndarray],
    by_seq: dict[int, list[int]],
    colours: Sequence[tuple[int, int, int]] | None = None,
) -> np.ndarray:
    """Per camera-truth row, whether that sphere's image disc lies inside the disc of
    another sphere of the same frame (centre distance + its radius <= the other's radius,
    px) that is nearer — it shows no pixel — or, with ``colours`` (BGR per obstacle index)
    the same for both, farther: a small sphere in front of a larger one of its colour
    shows no outline of its own, the blob there is the larger one's disc (turned layout 26
    of seed 17). False for every row if the log has no ``range_m``."""
    hidden = np.zeros(len(cam_truth["seq"]), dtype=bool)
    if "range_m" not in cam_truth:
        return hidden
    u, v, r_px, rng = (cam_truth[c] for c in ("u_px", "v_px", "radius_px", "range_m"))
    ob = cam_truth["obstacle"].astype(int)

    def same_colour(j: int, k: int) -> bool:
        if colours is None or max(ob[j], ob[k]) >= len(colours):
            return False
        return tuple(colours[ob[j]]) == tuple(colours[ob[k]])

    for rows in by_seq.values():
        for k in rows:
            for j in rows:
                if j == k or not cam_truth["drawn"][j]:
                    continue
                if rng[j] < rng[k] or same_colour(j, k):
                    if math.hypot(u[k] - u[j], v[k] - v[j]) + r_px[k] <= r_px[j]:
                        hidden[k] = True
                        break
    return hidden


def associate(
    meas: dict[str, np.ndarray],
    cam_truth: dict[str, np.ndarray],
    n_obstacles: int,
    colours: Sequence[tuple[int, int, int]] | None = None,
) -> dict:
    """Join measurements with the renderer's truth.

    meas: measurements.csv columns (seq, u_px, v_px, track). cam_truth: camera truth
    columns (seq, obstacle, u_px, v_px, radius_px, drawn). colours: BGR per obstacle index
    (a sphere inside the disc of a larger one of its colour is no source,
    :func:`_wholly_hidden`). Returns {"meas_obstacle":
    (n,) int (-1 none, AMBIGUOUS of two), "track_obstacle": {track: obstacle},
    "association_errors", "false_measurements", "ambiguous_measurements",
    "duplicate_tracks"}. With a ``sigma_px`` column, a measurement of two overlapping
    discs within AMBIGUOUS_SIGMAS of its sigma of equally near both is ambiguous.
    """
    n = len(meas.get("seq", ()))
    meas_obs = np.full(n, -1, dtype=int)
    by_seq: dict[int, list[int]] = {}
    if n and len(cam_truth.get("seq", ())):
        for k, s in enumerate(cam_truth["seq"].astype(int)):
            by_seq.setdefault(int(s), []).append(k)
        hidden = _wholly_hidden(cam_truth, by_seq, colours)
        u, v, r_px = (cam_truth[c] for c in ("u_px", "v_px", "radius_px"))
        sig = meas.get("sigma_px")
        for i in range(n):
            near = sorted(
                (math.hypot(meas["u_px"][i] - u[k], meas["v_px"][i] - v[k]), k)
                for k in by_seq.get(int(meas["seq"][i]), [])
                if cam_truth["drawn"][k] and not hidden[k]
            )
            near = [(d, k) for d, k in near if d <= r_px[k] + GATE_PX]
            if not near:
                continue
            meas_obs[i] = int(cam_truth["obstacle"][near[0][1]])
            if len(near) > 1 and sig is not None:
                (d1, k1), (d2, k2) = near[0], near[1]
                apart = math.hypot(u[k1] - u[k2], v[k1] - v[k2])
                if apart < r_px[k1] + r_px[k2] and d2 - d1 <= AMBIGUOUS_SIGMAS * sig[i]:
                    meas_obs[i] = AMBIGUOUS
    tracks = meas["track"].astype(int) if n else np.zeros(0, int)
    track_obs: dict[int, int] = {}
    for tid in sorted(set(tracks.tolist()) - {-1}):
        # votes per obstacle, with "near no obstacle" (-1) in slot 0; ambiguous: no vote
        mine = meas_obs[(tracks == tid) & (meas_obs != AMBIGUOUS)]
        votes = np.bincount(mine + 1, minlength=n_obstacles + 1)
        best = int(votes[1:].argmax())
        if votes[1 + best] > 0 and votes[1 + best] >= votes[0]:
            track_obs[tid] = best
    errors = 0
    for i in range(n):
        tid = int(tracks[i])
        if tid >= 0 and meas_obs[i] >= 0 and track_obs.get(tid, meas_obs[i]) != meas_obs[i]:
            errors += 1
    per_obs = np.bincount(np.array(list(track_obs.values()), int), minlength=n_obstacles)
    return {
        "meas_obstacle": meas_obs,
        "track_obstacle": track_obs,
        "association_errors": int(errors),
        "false_measurements": int(np.sum(meas_obs == -1)),
        "ambiguous_measurements": int(np.sum(meas_obs == AMBIGUOUS)),
        "duplicate_tracks": int(np.sum(np.clip(per_obs - 1, 0, None))),
    }


def _kill_window(scenario: Scenario) -> tuple[float, float] | None:
    """The companion log's rows the metrics leave out of a flight whose companion is
    killed and restarted ([faults] companion_kill_at_s): (from, to) s of vehicle time, or
    None. The sim kills it on the answer to a frame, while the companion writes that
    frame's rows (after its setpoint, off the latency path): they are in the log or not as
    the wall clock has it. That frame was captured no earlier than the kill time less
    the latency or a frame period, whichever is longer, and a physics step; from there to
    the restart the log is left out, so that the figures are the same every run."""
    kill_at = scenario.faults.companion_kill_at_s
    if kill_at is None:
        return None
    frame_s = 1.0 / scenario.camera.rate_hz
    back_s = max(scenario.sim.latency_s, frame_s) + 1.0 / scenario.sim.physics_hz + 1e-6
    return kill_at - back_s, kill_at + COMPANION_RESTART_S


def _without_rows(table: dict[str, np.ndarray], t0_s: float, t1_s: float) -> dict:
    """A log table ({column: array}) without its rows stamped t0_s <= t_s < t1_s."""
    if not table or "t_s" not in table:
        return table
    keep = ~((table["t_s"] >= t0_s) & (table["t_s"] < t1_s))
    return {k: v[keep] for k, v in table.items()}


def _latest_updated_row(tracks: dict[str, np.ndarray], rows: np.ndarray) -> int:
    """Of an obstacle's track rows at one frame (indices into tracks.csv's columns; two or
    more when it has a duplicate), the one of the track a measurement updated last, up to
    that frame (its ``updated`` rows); of two updated as late, the later in the log.
    Without an ``updated`` column, the last."""
    if len(rows) == 1 or "updated" not in tracks:
        return int(rows[-1])
    ids, t_s = tracks["track"].astype(int), tracks["t_s"]
    upd = (tracks["updated"] > 0) & (t_s <= t_s[rows[0]])
    last = [float(t_s[upd & (ids == ids[k])].max(initial=-math.inf)) for k in rows]
    return int(rows[np.flatnonzero(np.array(last) == max(last))[-1]])


def compute_metrics(
    scenario: Scenario,
    truth: dict[str, np.ndarray],
    cam_truth: dict[str, np.ndarray],
    comp_dir: Path,
    mission_path: Path | None,
    wall_time_s: float,
) -> dict:
    """All metrics of one flight (see the module docstring) -> a JSON-ready dict."""
    t = truth["t_s"]
    P = ned_columns(truth, "pos", "m")
    obstacles = scenario.obstacles
    n_obs = len(obstacles)
    frames = read_log_table(comp_dir, "frames")
    meas = read_log_table(comp_dir, "measurements")
    tracks = read_log_table(comp_dir, "tracks")
    if (window := _kill_window(scenario)) is not None:
        frames, meas, tracks = (_without_rows(tab, *window) for tab in (frames, meas, tracks))

    min_sep, t_closest = [], []
    for ob in obstacles:
        d = np.linalg.norm(P - ob.position_at(t), axis=1)
        k = int(np.argmin(d))
        min_sep.append(float(d[k]))
        t_closest.append(float(t[k]))

    wps = mission_waypoints(mission_path) if mission_path else []
    misses, wp_times = [], []
    leg_start, after = P[0], float(t[0])
    for p, avoid in wps:
        if avoid:
            c = _crossing(t, P, leg_start, p, after) if len(t) > 1 else None
            misses.append(math.inf if c is None else float(np.linalg.norm(c[1] - p)))
            wp_times.append(math.nan if c is None else c[0])
            after = after if c is None else c[0]
        leg_start = p
    waypoint_miss = max(misses) if misses else math.nan
    final_err = float(np.linalg.norm(P[-1] - wps[-1][0])) if wps else math.nan

    assoc = (
        associate(meas, cam_truth, n_obs, [o.color_bgr for o in obstacles])
        if meas
        else {
            "track_obstacle": {},
            "association_errors": 0,
            "false_measurements": 0,
            "ambiguous_measurements": 0,
            "duplicate_tracks": 0,
        }
    )
    est_err, vel_err, acted = [], [], []
    has_vel = bool(tracks) and all(f"obs_vel_{a}_m_s" in tracks for a in "ned")
    for j, ob in enumerate(obstacles):
        tids = [tid for tid, o in assoc["track_obstacle"].items() if o == j]
        best = verr = math.nan
        if tids and tracks:
            sel = np.isin(tracks["track"].astype(int), tids) & (tracks["t_s"] <= t_closest[j])
            if np.any(sel):
                # of its tracks alive at that frame (a duplicate), the one updated last
                k = _latest_updated_row(
                    tracks, np.flatnonzero(sel & (tracks["t_s"] == tracks["t_s"][sel].max()))
                )
                tk = tracks["t_s"][k]
                rel_est = np.array([tracks[f"rel_{a}_m"][k] for a in "ned"])
                p_true = _interp_rows(t, P, np.array([tk]))[0]
                best = float(np.linalg.norm(rel_est - (ob.position_at(tk) - p_true)))
                if has_vel:
                    v_est = np.array([tracks[f"obs_vel_{a}_m_s"][k] for a in "ned"])
                    verr = float(np.linalg.norm(v_est - ob.velocity_ned_m_s))
        est_err.append(best)
        vel_err.append(verr)
        # did the avoidance act on this obstacle (one of its tracks critical at some frame)?
        acted.append(
            bool(tids and tracks)
            and bool(np.any(np.isin(tracks["track"].astype(int), tids) & (tracks["critical"] > 0)))
        )

    lat = frames.get("latency_ms", np.zeros(0)) if frames else np.zeros(0)
    lat = lat[np.isfinite(lat)]
    sim_dur = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    m = {
        "min_separation_m": min_sep,
        "closest_approach_time_s": t_closest,
        "waypoint_miss_m": waypoint_miss,
        "waypoint_time_s": wp_times,
        "final_position_error_m": final_err,
        "estimation_error_at_closest_m": est_err,
        "velocity_error_at_closest_m_s": vel_err,
        "avoided": acted,
        "association_errors": assoc["association_errors"],
        "false_measurements": assoc["false_measurements"],
        "ambiguous_measurements": assoc["ambiguous_measurements"],
        "duplicate_tracks": assoc["duplicate_tracks"],
        "track_obstacle": {str(k): obstacles[v].name for k, v in assoc["track_obstacle"].items()},
        "measurements": len(meas.get("seq", ())) if meas else 0,
        "realtime_factor": sim_dur / wall_time_s if wall_time_s > 0 else math.nan,
        "sim_duration_s": sim_dur,
        "wall_time_s": wall_time_s,
        "companion_latency_ms": {
            "median": float(np.median(lat)) if len(lat) else math.nan,
            "p99": float(np.percentile(lat, 99)) if len(lat) else math.nan,
        },
    }
    drops = companion_drops(comp_dir / "events.csv")
    m["camera_frames_dropped"] = drops["camera"]
    m["mavlink_datagrams_dropped"] = drops["mavlink"]
    m["criteria"] = judge(scenario, m)
    m["passed"] = bool(m["criteria"]) and all(c["ok"] for c in m["criteria"].values())
    add_feet(m)
    return m


def judge(scenario: Scenario, m: dict) -> dict:
    """The scenario's pass criteria against the metrics -> {name: {limit, value, ok}}."""
    pc = scenario.pass_criteria
    out: dict[str, dict] = {}

    def put(name, limit, value, ok):
        out[name] = {"limit": limit, "value": value, "ok": bool(ok)}

    if "min_separation_m" in pc:
        v = min(m["min_separation_m"]) if m["min_separation_m"] else math.inf
        put("min_separation_m", pc["min_separation_m"], v, v >= pc["min_separation_m"])
    if "waypoint_miss_m" in pc:
        v = m["waypoint_miss_m"]
        put("waypoint_miss_m", pc["waypoint_miss_m"], v, v <= pc["waypoint_miss_m"])
    if "final_position_error_m" in pc:
        v = m["final_position_error_m"]
        put(
            "final_position_error_m",
            pc["final_position_error_m"],
            v,
            v <= pc["final_position_error_m"],
        )
    if "estimation_error_at_closest_m" in pc:
        # judged for the obstacles that mattered: those the avoidance acted on (a track of
        # theirs was critical) and those passed within d (an obstacle passed far away
        # without a manoeuvre, or never in view, needs no good estimate; one passed within
        # d that was never tracked fails)
        d = pc.get("min_separation_m", math.inf)
        acted = m.get("avoided") or [True] * len(m["min_separation_m"])
        rows = zip(m["estimation_error_at_closest_m"], m["min_separation_m"], acted, strict=True)
        d_cl = 0.0 if math.isinf(d) else d
        errs = [e - max(0.0, sep - d_cl) for e, sep, a in rows if a or sep < d]
        v = max(errs) if errs and not any(math.isnan(e) for e in errs) else math.inf
        v = 0.0 if not errs else v
        lim = pc["estimation_error_at_closest_m"]
        put("estimation_error_at_closest_m", lim, v, v < lim)
    if "max_association_errors" in pc:
        v = m["association_errors"]
        put(
            "max_association_errors",
            pc["max_association_errors"],
            v,
            v <= pc["max_association_errors"],
        )
    if "min_realtime_factor" in pc:
        v = m["realtime_factor"]
        put("min_realtime_factor", pc["min_realtime_factor"], v, v >= pc["min_realtime_factor"])
    return out


def add_feet(m: dict) -> None:
    """Add ``*_ft`` twins of every ``*_m`` length and ``*_ft_s`` twins of every ``*_m_s``
    speed (lists and scalars) in place."""
    for k in list(m):
        if k == "criteria":
            continue
        for si, ft in (("_m", "_ft"), ("_m_s", "_ft_s")):
            if not k.endswith(si):
                continue
            v, twin = m[k], k[: -len(si)] + ft
            if isinstance(v, list):
                m[twin] = [x / FT_TO_M for x in v]
            elif isinstance(v, float | int):
                m[twin] = v / FT_TO_M
