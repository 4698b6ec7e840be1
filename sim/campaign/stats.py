"""Campaign statistics and failure causes, decided from each flight's logs by code.

The statistics (:func:`campaign_statistics`): the pass rate with its 95 % Wilson score
interval (:func:`wilson_interval`), the distribution of each flight's smallest
separation against the required ``d`` and of its waypoint miss against its limit, and
the failed flights grouped by cause.

A failed flight's causes (:func:`classify_failure`) are read from its run directory
(``metrics.json``, ``truth.csv``, ``companion/frames.csv``; the companion's CSV columns
are the contract, ``visavoid/companion/complog.py`` documents them: sim never imports visavoid)
and its scenario (obstacles, pass criteria, and the mission's avoidance parameters).
``CAUSES`` defines each cause in one line; a flight may have several. Every failed
criterion is explained by at least one cause, if need be ``other``.

Lengths are m, times s on the vehicle clock, positions NED (F_L), as in the logs.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavlink_bridge.complog_schema import MANOEUVRE_MODES, read_log_table
from mavlink_bridge.complog_schema import read_csv_columns as read_csv
from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import Scenario, load_scenario

#: the normal quantile of a two-sided 95 % interval
Z_95 = 1.959963984540054

#: cause -> its one-line definition (the README repeats these)
CAUSES: dict[str, str] = {
    "cluster": (
        "separation from an obstacle broken while its track's estimate at closest approach "
        "was good (within the scenario's estimation limit), with another obstacle's centre "
        "within 2·(d + margin) of it: the aiming point led into a neighbour"
    ),
    "lost_association": (
        "separation broken in a flight with duplicate tracks of one obstacle "
        "(metrics.json duplicate_tracks > 0): a re-born track at r0 guided instead"
    ),
    "late_critical": (
        "an obstacle whose separation was broken first became critical less than half the "
        "mission's time-to-go threshold before its closest approach, or never did"
    ),
    "no_detection": "an obstacle whose separation was broken never had a track of its own",
    "estimation_error": (
        "an obstacle's track at closest approach was further from it than the scenario's "
        "estimation limit (or it had none, where that limit is a criterion)"
    ),
    "acceleration_limited": (
        "from a broken obstacle's first critical frame to its closest approach the guidance "
        "acceleration command sat at the mission's accel_limit for at least 80 % of the "
        "time: the escape needed more acceleration than allowed"
    ),
    "vertical_rate_limited": (
        "before the failure (a broken separation's closest approach, or the waypoint) the "
        "vertical velocity reference sent reached or exceeded the vertical limit (the "
        "autopilot's 4 m/s up, 3 m/s down, or the mission's climb_rate_max / "
        "descent_rate_max where lower, to which the companion clamps it) while the "
        "vehicle climbed or sank at 70 % of that limit or more, for at least 1 s: the "
        "manoeuvre, or the return from it, was held to the vertical limit"
    ),
    "waypoint_miss_nothing_in_view": (
        "the waypoint was missed by more than its limit after an avoidance manoeuvre, with "
        "nothing in view for at least 5 s before the crossing: the return to the waypoint, "
        "not an obstacle, missed it"
    ),
    "association": (
        "more measurements given to another obstacle's track than the scenario allows "
        "(metrics.json association_errors against max_association_errors, judged on the "
        "renderer's truth): spheres near one line of sight"
    ),
    "handed_over": (
        "the vehicle left OFFBOARD without the companion (the autopilot's offboard-loss "
        'failsafe, on a mission without on_offboard_loss = "reengage", or a pilot\'s mode '
        "change) and the companion handed it over, as its mission says, before the end "
        "was reached: the waypoint and final-position criteria, and mission_completed, "
        "fail by design (companion/events.csv handover)"
    ),
    "not_flown": "the flight left no metrics.json (it did not run to its end)",
    "other": "a failed criterion that none of the causes above explains",
}

#: the causes that explain a broken separation
SEPARATION_CAUSES = (
    "cluster",
    "lost_association",
    "late_critical",
    "no_detection",
    "estimation_error",
    "acceleration_limited",
    "vertical_rate_limited",
)
#: the shim's vertical velocity limits (sim/autopilot/cascade.py ControlLimits), m/s
VZ_UP_LIMIT_M_S = 4.0
VZ_DOWN_LIMIT_M_S = 3.0
#: the vehicle's vertical speed counts as at its limit from this fraction of it (the
#: point-mass and JSBSim vehicles settle at 75-80 % of the limit when it clips)
VZ_AT_LIMIT_FRACTION = 0.7
#: a vertical velocity reference this close to the limit counts as at it (m/s): the
#: companion clamps its reference to the mission's limits, exactly
VZ_REF_AT_LIMIT_TOL_M_S = 1e-3
#: time at the vertical limit that makes a flight vertical_rate_limited, s
VZ_SATURATED_MIN_S = 1.0
#: the window before a broken separation's closest approach searched for the vertical
#: limit, in multiples of the mission's time-to-go threshold
VZ_WINDOW_TGO = 1.5
#: late critical: first critical later than this fraction of the time-to-go threshold
LATE_CRITICAL_FRACTION = 0.5
#: acceleration limited: command within this fraction of the limit counts as at it
ACC_AT_LIMIT_FRACTION = 0.99
#: ... for at least this fraction of the time from first critical to closest approach
ACC_SATURATED_FRACTION = 0.8
#: cluster: a neighbour's centre within this many (d + margin) of the broken obstacle's
CLUSTER_SPACING_D = 2.0
#: waypoint miss with nothing in view: no measurement for at least this long before it, s
NOTHING_IN_VIEW_S = 5.0
#: defaults when the mission gives no avoidance parameters (the paper's)
DEFAULT_TGO_THRESHOLD_S = 4.0
DEFAULT_MARGIN_M = 0.0
DEFAULT_ACCEL_LIMIT_M_S2 = 4.0
#: the estimation-error limit when the scenario sets none (the paper's 10 ft), m
DEFAULT_EST_LIMIT_M = 10.0 * FT_TO_M


def wilson_interval(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion: ``k`` successes in ``n``
    trials, ``z`` the normal quantile (1.96 for 95 %) -> (lo, hi) in [0, 1].
    (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class AvoidanceParams:
    """What the classifier needs of a flight's scenario and mission: d_m (required
    separation), margin_m (the avoider's margin beyond d), tgo_threshold_s (the time to
    go at which a track becomes critical), est_limit_m (estimation error at closest
    allowed), est_is_criterion: the scenario judges it; waypoint_limit_m (or inf);
    accel_limit_m_s2: the guidance command bound; vz_up_limit_m_s, vz_down_limit_m_s:
    the vertical speed limits the reference meets (the shim's, or the mission's
    ``climb_rate_max`` / ``descent_rate_max`` where lower)."""

    d_m: float
    margin_m: float
    tgo_threshold_s: float
    est_limit_m: float
    est_is_criterion: bool
    waypoint_limit_m: float
    accel_limit_m_s2: float
    vz_up_limit_m_s: float = VZ_UP_LIMIT_M_S
    vz_down_limit_m_s: float = VZ_DOWN_LIMIT_M_S


def avoidance_params(scenario: Scenario) -> AvoidanceParams:
    """The classifier's parameters from a scenario and its mission file (the mission's
    ``[avoidance]`` ``margin_ft``/``margin_m``, ``time_to_go_threshold_s`` and
    ``accel_limit``, and its ``climb_rate_max`` / ``descent_rate_max``; sim reads only
    these keys)."""
    pc = scenario.pass_criteria
    d = float(pc.get("min_separation_m", math.nan))
    doc: dict = {}
    if scenario.mission is not None and Path(scenario.mission).is_file():
        try:
            doc = tomllib.loads(Path(scenario.mission).read_text())
        except (OSError, ValueError):
            doc = {}
    av = doc.get("avoidance", {})

    def quantity(base: str, tail: str, default: float, table: dict = av) -> float:
        """key_ft<tail> or key_m<tail> of ``table``, in m (per s ...)."""
        if f"{base}_ft{tail}" in table:
            return float(table[f"{base}_ft{tail}"]) * FT_TO_M
        return float(table.get(f"{base}_m{tail}", default))

    return AvoidanceParams(
        d_m=d,
        margin_m=quantity("margin", "", DEFAULT_MARGIN_M),
        tgo_threshold_s=float(av.get("time_to_go_threshold_s", DEFAULT_TGO_THRESHOLD_S)),
        est_limit_m=float(pc.get("estimation_error_at_closest_m", DEFAULT_EST_LIMIT_M)),
        est_is_criterion="estimation_error_at_closest_m" in pc,
        waypoint_limit_m=float(pc.get("waypoint_miss_m", math.inf)),
        accel_limit_m_s2=quantity("accel_limit", "_s2", DEFAULT_ACCEL_LIMIT_M_S2),
        vz_up_limit_m_s=min(VZ_UP_LIMIT_M_S, quantity("climb_rate_max", "_s", math.inf, doc)),
        vz_down_limit_m_s=min(VZ_DOWN_LIMIT_M_S, quantity("descent_rate_max", "_s", math.inf, doc)),
    )


def _num(x) -> float:
    return float(x) if isinstance(x, int | float) and x is not None else math.nan


def _failed_criteria(m: dict) -> list[str]:
    return [k for k, c in m.get("criteria", {}).items() if not c.get("ok")]


def _vertical_saturated_s(
    frames: dict, truth: dict, t0: float, t1: float, p: AvoidanceParams
) -> float:
    """Time (s) in [t0, t1] during which the companion's vertical velocity reference was
    at or beyond the vertical limit (``p``'s) while the true vertical velocity was near
    it (frames at the camera rate; each counts for its frame interval)."""
    t = frames.get("t_s")
    if t is None or len(t) < 2 or "vel_d_m_s" not in truth or "vref_d_m_s" not in frames:
        return 0.0
    vd = np.interp(t, truth["t_s"], truth["vel_d_m_s"])
    vref = frames["vref_d_m_s"]
    f, tol = VZ_AT_LIMIT_FRACTION, VZ_REF_AT_LIMIT_TOL_M_S
    up_lim, down_lim = p.vz_up_limit_m_s, p.vz_down_limit_m_s
    with np.errstate(invalid="ignore"):
        up = (vd <= -f * up_lim) & (vref <= -(up_lim - tol))
        down = (vd >= f * down_lim) & (vref >= down_lim - tol)
    dt = np.diff(t, append=t[-1])
    sel = (up | down) & (t >= t0) & (t <= t1)
    return float(np.sum(dt[sel]))


def diagnose(run_dir: str | Path, scenario: Scenario | str | Path) -> dict[str, list[str]]:
    """A failed flight's causes with their evidence: {cause: [one line per finding]}
    (CAUSES order; {} for a flight that passed). ``run_dir``: the flight's run directory
    (``visavoid-sim fly --out``); ``scenario``: the scenario flown (or its name/path)."""
    run = Path(run_dir)
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    out: dict[str, list[str]] = {}

    def add(cause: str, why: str) -> None:
        out.setdefault(cause, []).append(why)

    try:
        m = json.loads((run / "metrics.json").read_text())
    except (OSError, ValueError):
        return {"not_flown": [f"no readable {run / 'metrics.json'}"]}
    failed = _failed_criteria(m)
    if m.get("passed") and not failed:
        return {}
    p = avoidance_params(sc)
    comp = run / "companion"
    frames = read_log_table(comp, "frames")
    truth = read_csv(run / "truth.csv") if (run / "truth.csv").is_file() else {}
    obstacles = sc.obstacles
    names = [o.name for o in obstacles]

    def centres(t_s: float) -> np.ndarray:
        """(N, 3) every obstacle's centre at t_s (NED, m; moving ones move; t = 0 if t_s
        is unknown)."""
        t_s = t_s if math.isfinite(t_s) else 0.0
        return np.array([o.position_at(t_s) for o in obstacles], float).reshape(-1, 3)

    seps = [_num(x) for x in m.get("min_separation_m", [])]
    est = [_num(x) for x in m.get("estimation_error_at_closest_m", [])]
    t_close = [_num(x) for x in m.get("closest_approach_time_s", [])]
    tracks_of: dict[str, list[int]] = {}
    for tid, name in m.get("track_obstacle", {}).items():
        tracks_of.setdefault(name, []).append(int(tid))
    dup = int(m.get("duplicate_tracks", 0) or 0)
    explained: set[str] = set()

    broken = [j for j, s in enumerate(seps) if j < len(obstacles) and s < p.d_m]
    if "min_separation_m" in failed:
        for j in broken:
            name, s_ft = names[j], seps[j] / FT_TO_M
            tids = tracks_of.get(name, [])
            e = est[j] if j < len(est) else math.nan
            tc = t_close[j] if j < len(t_close) else math.nan
            if not tids:
                add("no_detection", f"{name} passed at {s_ft:.1f} ft had no track")
            elif math.isfinite(e) and e <= p.est_limit_m:
                at_tc = centres(tc)  # the neighbours where they were at the closest approach
                gaps = np.linalg.norm(at_tc - at_tc[j], axis=1)
                gaps[j] = math.inf
                k = int(np.argmin(gaps)) if len(gaps) > 1 else -1
                if k >= 0 and gaps[k] <= CLUSTER_SPACING_D * (p.d_m + p.margin_m):
                    add(
                        "cluster",
                        f"{name} passed at {s_ft:.1f} ft (estimate within {e / FT_TO_M:.1f} ft)"
                        f", {names[k]} {gaps[k] / FT_TO_M:.0f} ft from it",
                    )
            elif math.isfinite(e):
                add(
                    "estimation_error",
                    f"{name} passed at {s_ft:.1f} ft; its track {e / FT_TO_M:.0f} ft off",
                )
            if tids and frames and math.isfinite(tc):
                crit = np.isin(frames["critical_track"], tids) & (frames["t_s"] <= tc)
                lead = tc - float(frames["t_s"][crit][0]) if np.any(crit) else -math.inf
                if lead < LATE_CRITICAL_FRACTION * p.tgo_threshold_s:
                    add(
                        "late_critical",
                        f"{name}: never critical before closest approach"
                        if not np.any(crit)
                        else f"{name}: critical only {lead:.1f} s before closest approach",
                    )
                if np.any(crit):
                    sel = (frames["t_s"] >= frames["t_s"][crit][0]) & (frames["t_s"] <= tc)
                    acc = np.sqrt(sum(frames[f"acmd_{a}_m_s2"][sel] ** 2 for a in "ned"))
                    at = np.mean(acc >= ACC_AT_LIMIT_FRACTION * p.accel_limit_m_s2)
                    if at >= ACC_SATURATED_FRACTION:
                        add(
                            "acceleration_limited",
                            f"{name}: command at the {p.accel_limit_m_s2:g} m/s² limit "
                            f"{100 * at:.0f} % of the last {lead:.1f} s",
                        )
            if frames and truth and math.isfinite(tc):
                sat = _vertical_saturated_s(
                    frames, truth, tc - VZ_WINDOW_TGO * p.tgo_threshold_s, tc, p
                )
                if sat >= VZ_SATURATED_MIN_S:
                    add(
                        "vertical_rate_limited",
                        f"{sat:.1f} s at the vertical limit before closest approach to {name}",
                    )
        if broken and dup > 0:
            add("lost_association", f"{dup} duplicate track(s); separation broken")
        if set(out) & set(SEPARATION_CAUSES):
            explained.add("min_separation_m")

    if "waypoint_miss_m" in failed:
        miss = _num(m.get("waypoint_miss_m"))
        wts = [_num(x) for x in m.get("waypoint_time_s", [])]
        t_wp = max((x for x in wts if math.isfinite(x)), default=math.nan)
        if frames and math.isfinite(t_wp):
            t = frames["t_s"]
            before = t <= t_wp
            seen = t[before & (frames["n_meas"] > 0)]
            quiet_s = t_wp - float(seen[-1]) if len(seen) else t_wp - float(t[0])
            manoeuvred = np.any(before & np.isin(frames["guidance"], MANOEUVRE_MODES))
            if manoeuvred and quiet_s >= NOTHING_IN_VIEW_S:
                add(
                    "waypoint_miss_nothing_in_view",
                    f"missed by {miss / FT_TO_M:.1f} ft; nothing in view for the last "
                    f"{quiet_s:.1f} s",
                )
                explained.add("waypoint_miss_m")
            if truth:
                sat = _vertical_saturated_s(frames, truth, float(t[0]), t_wp, p)
                if sat >= VZ_SATURATED_MIN_S:
                    add("vertical_rate_limited", f"{sat:.1f} s at the vertical limit on the leg")
                    explained.add("waypoint_miss_m")

    mission_end = {"waypoint_miss_m", "final_position_error_m", "mission_completed"}
    if mission_end & set(failed):
        events = read_log_table(comp, "events")
        for kind, t_s, text in zip(
            events.get("kind", ()), events.get("t_s", ()), events.get("text", ()), strict=True
        ):
            if kind == "handover":
                add("handed_over", f"at t = {float(t_s):.1f} s: {text}; the companion handed over")
                explained |= mission_end
                break

    if "estimation_error_at_closest_m" in failed:
        for j, e in enumerate(est[: len(obstacles)]):
            # as the criterion (sim/flights/metrics.py): less the clearance beyond d it had
            slack = max(0.0, seps[j] - p.d_m) if j < len(seps) and math.isfinite(seps[j]) else 0.0
            if not math.isfinite(e) or e - slack > p.est_limit_m:
                what = "no track" if not math.isfinite(e) else f"track {e / FT_TO_M:.0f} ft off"
                line = f"{names[j]}: {what} at closest approach"
                if line not in out.get("estimation_error", []):
                    add("estimation_error", line)
        if "estimation_error" in out:
            explained.add("estimation_error_at_closest_m")
    if "max_association_errors" in failed:
        n = m.get("association_errors", "?")
        add("association", f"{n} measurements given to another obstacle's track")
        explained.add("max_association_errors")
    for c in failed:
        if c not in explained:
            add("other", f"{c} failed ({_criterion_text(m, c)})")
    return {c: out[c] for c in CAUSES if c in out}


def _criterion_text(m: dict, name: str) -> str:
    c = m.get("criteria", {}).get(name, {})
    return f"value {c.get('value')}, limit {c.get('limit')}"


def classify_failure(run_dir: str | Path, scenario: Scenario | str | Path) -> tuple[str, ...]:
    """A failed flight's causes (names in CAUSES, in its order; () if it passed), decided
    from its run directory and the scenario flown; see :func:`diagnose` for the evidence."""
    return tuple(diagnose(run_dir, scenario))


def _finite(xs) -> np.ndarray:
    a = np.array([_num(x) for x in xs], float)
    return a[np.isfinite(a)]


def campaign_statistics(results: list[dict], z: float = Z_95) -> dict:
    """The campaign's statistics from its per-flight results (campaign.json ``results``
    rows: passed, min_separation_m, waypoint_miss_m, separation_limit_m,
    waypoint_limit_m, causes, scenario, seed) -> a JSON-ready dict: pass rate and its
    Wilson interval (confidence from ``z``), separation and waypoint-miss quantiles (m)
    and how many flights broke each limit, and failures per cause with their flights."""
    n = len(results)
    k = sum(bool(r.get("passed")) for r in results)
    lo, hi = wilson_interval(k, n, z)
    sep = _finite(r.get("min_separation_m") for r in results)
    miss = _finite(r.get("waypoint_miss_m") for r in results)
    by_cause: dict[str, list[str]] = {c: [] for c in CAUSES}
    for r in results:
        if not r.get("passed"):
            for c in r.get("causes") or ["other"]:
                by_cause.setdefault(c, []).append(f"{r.get('scenario')} seed {r.get('seed')}")

    def quantiles(a: np.ndarray) -> dict:
        if not len(a):
            return {}
        q = np.percentile(a, [0, 1, 5, 50, 95, 99, 100])
        return dict(
            zip(("min", "p1", "p5", "median", "p95", "p99", "max"), map(float, q), strict=True)
        )

    def below(key: str, limit_key: str, worse) -> int:
        return sum(
            1
            for r in results
            if math.isfinite(_num(r.get(key)))
            and math.isfinite(_num(r.get(limit_key)))
            and worse(_num(r.get(key)), _num(r.get(limit_key)))
        )

    return {
        "flights": n,
        "flights_passed": k,
        "pass_rate": k / n if n else math.nan,
        "pass_rate_interval": [lo, hi],
        "pass_rate_confidence": round(math.erf(z / math.sqrt(2)), 4),
        "interval_method": "Wilson score",
        "min_separation_m": quantiles(sep),
        "flights_below_d": below("min_separation_m", "separation_limit_m", lambda v, lim: v < lim),
        "waypoint_miss_m": quantiles(miss),
        "flights_over_waypoint_limit": below(
            "waypoint_miss_m", "waypoint_limit_m", lambda v, lim: v > lim
        ),
        "failures_by_cause": {
            c: {"count": len(f), "definition": CAUSES.get(c, ""), "flights": f}
            for c, f in by_cause.items()
            if f
        },
    }


def pass_rates_by_factor(results: list[dict], z: float = Z_95) -> dict:
    """The pass rate broken down by each factor of the sweep: results are campaign.json
    ``results`` rows with ``factors`` ({factor: value}) and ``passed``; infrastructure
    failures (``infrastructure_failure``) have no verdict and are counted apart ->
    {factor: {value: {flights, flights_passed, pass_rate, pass_rate_interval,
    infrastructure_failures}}}, factors and values in the order first met."""
    out: dict[str, dict[str, dict]] = {}
    for r in results:
        for f, v in (r.get("factors") or {}).items():
            g = out.setdefault(f, {}).setdefault(
                str(v), {"flights": 0, "flights_passed": 0, "infrastructure_failures": 0}
            )
            if r.get("infrastructure_failure"):
                g["infrastructure_failures"] += 1
            else:
                g["flights"] += 1
                g["flights_passed"] += bool(r.get("passed"))
    for groups in out.values():
        for g in groups.values():
            n, k = g["flights"], g["flights_passed"]
            g["pass_rate"] = k / n if n else math.nan
            g["pass_rate_interval"] = list(wilson_interval(k, n, z))
    return out
