"""The flight report: the paper's Figures 6–15 drawn from one flight's logs, and a page.

``write_report(run_dir, scenario, truth, cam_truth, metrics)`` reads the
companion log tables in ``run_dir/companion`` (the CSV contract of
``visavoid/complog.py``), draws one PNG per figure into ``run_dir/figures`` and
writes ``run_dir/report.html`` showing the metrics and the figures. Axes are in
the paper's units (ft, ft/s, ft/s²) with SI in the metrics table, time on the
vehicle clock (s).

Figures (paper numbering):
 6 image measurements u, v per track, with the true projections of the obstacles;
 7 z-test values of each measurement against each track, the threshold, and the
   track each measurement was assigned to;
 8 position estimation errors (estimate − truth) per axis and obstacle;
 9 the estimates' standard deviations per axis;
10 trajectory (top and side view) with the obstacles, their d circles, start and waypoints;
11 distance from each obstacle with d marked;
12–14 position, velocity and acceleration with the commands;
15 critical-obstacle flags per track.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from sim.metrics import mission_waypoints, read_csv
from sim.scenario import FT_TO_M, Scenario

M2FT = 1.0 / FT_TO_M
AX = ("north", "east", "down")
TRACK_COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _c(i: int) -> str:
    return TRACK_COLORS[int(i) % len(TRACK_COLORS)]


def _vec(t: dict, prefix: str, suffix: str) -> np.ndarray:
    return np.stack([t[f"{prefix}_{a}_{suffix}"] for a in ("n", "e", "d")], axis=1)


def _save(fig, path: Path) -> None:
    for ax in fig.axes:
        if ax.get_yscale() == "linear":
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _track_label(tid: int, track_obstacle: dict) -> str:
    name = track_obstacle.get(str(int(tid)))
    return f"track {int(tid)}" + (f" ({name})" if name else "")


def write_report(
    run_dir: Path,
    scenario: Scenario,
    truth: dict[str, np.ndarray],
    cam_truth: dict[str, np.ndarray],
    metrics: dict,
    mission_path: Path | None = None,
) -> Path:
    """Draw the figures and the HTML page; returns the page's path."""
    run_dir = Path(run_dir)
    comp = run_dir / "companion"
    figdir = run_dir / "figures"
    figdir.mkdir(parents=True, exist_ok=True)

    def table(name: str) -> dict:
        p = comp / name
        return read_csv(p) if p.exists() else {}

    frames, meas, tracks, ztest = (
        table("frames.csv"),
        table("measurements.csv"),
        table("tracks.csv"),
        table("ztest.csv"),
    )
    tob = metrics.get("track_obstacle", {})
    t = truth["t_s"]
    P = _vec(truth, "pos", "m")
    V = _vec(truth, "vel", "m_s")
    A = _vec(truth, "acc", "m_s2")
    obs = scenario.obstacles
    d_m = scenario.pass_criteria.get("min_separation_m", 100 * FT_TO_M)
    figs: list[tuple[str, str, str]] = []

    def add(fig, fname: str, label: str, caption: str) -> None:
        """Save one figure and list it (file, "Fig. N", caption) for the page."""
        _save(fig, figdir / fname)
        figs.append((fname, label, caption))

    # ---- Fig 6: image measurements
    fig, axs = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    if frames:
        axs[0].step(frames["t_s"], frames["n_meas"], where="post", color="k")
    axs[0].set_ylabel("detections")
    axs[0].yaxis.set_major_locator(MaxNLocator(integer=True))
    for k, lab in ((1, "u_px"), (2, "v_px")):
        if cam_truth:
            for j, ob in enumerate(obs):
                sel = (cam_truth["obstacle"] == j) & (cam_truth["drawn"] > 0)
                axs[k].plot(
                    cam_truth["t_s"][sel],
                    cam_truth[lab][sel],
                    "-",
                    color="0.6",
                    lw=2.5,
                    label=f"true {ob.name}" if k == 1 else None,
                    zorder=1,
                )
        if meas:
            for tid in sorted(set(meas["track"].astype(int).tolist())):
                sel = meas["track"] == tid
                axs[k].plot(
                    meas["t_s"][sel],
                    meas[lab][sel],
                    ".",
                    ms=3,
                    color=_c(tid) if tid >= 0 else "k",
                    label=_track_label(tid, tob) if k == 1 else None,
                    zorder=2,
                )
        axs[k].set_ylabel(f"{lab[0]} (px)")
    axs[1].legend(fontsize=7, loc="best")
    axs[2].invert_yaxis()
    axs[2].set_xlabel("t (s)")
    axs[0].set_title("Fig. 6  Image processor outputs: detections and image coordinates")
    add(
        fig,
        "fig06_measurements.png",
        "Fig. 6",
        "detections per frame; measured u, v by "
        "track (dots) over the true projections of the obstacle centres (grey)",
    )

    # ---- Fig 7: z-test values + assignments
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    thr = metrics.get("ztest_threshold", 3.0)
    if ztest:
        for tid in sorted(set(ztest["track"].astype(int).tolist())):
            sel = (ztest["track"] == tid) & np.isfinite(ztest["ztest"])
            axs[0].semilogy(
                ztest["t_s"][sel],
                np.maximum(ztest["ztest"][sel], 1e-3),
                ".",
                ms=3,
                color=_c(tid),
                label=_track_label(tid, tob),
            )
    axs[0].axhline(thr, color="r", ls="--", label=f"threshold {thr:g}")
    axs[0].set_ylabel("z-test value")
    axs[0].legend(fontsize=7)
    if meas:
        sel = meas["track"] >= 0
        axs[1].scatter(
            meas["t_s"][sel],
            meas["track"][sel],
            s=4,
            c=[_c(i) for i in meas["track"][sel].astype(int)],
        )
        newt = meas["new_track"] > 0
        axs[1].scatter(
            meas["t_s"][newt],
            meas["track"][newt],
            s=60,
            marker="*",
            color="k",
            label="track created",
        )
        axs[1].legend(fontsize=7)
    axs[1].set_ylabel("assigned track")
    axs[1].yaxis.set_major_locator(MaxNLocator(integer=True))  # track ids are integers
    axs[1].set_xlabel("t (s)")
    axs[0].set_title("Fig. 7  Correspondence: z-test values and assignments")
    add(
        fig,
        "fig07_ztest.png",
        "Fig. 7",
        "z-test of each measurement against each "
        "predicted track (log scale) with the threshold; the track each measurement "
        "updated, stars where a track was created",
    )

    # ---- Fig 8, 9: estimation errors and sigmas
    fig8, axs8 = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    fig9, axs9 = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    if tracks:
        p_at = np.stack([np.interp(tracks["t_s"], t, P[:, k]) for k in range(3)], axis=1)
        for tid in sorted(set(tracks["track"].astype(int).tolist())):
            name = tob.get(str(tid))
            sel = tracks["track"] == tid
            tt = tracks["t_s"][sel]
            est = np.stack([tracks[f"rel_{a}_m"][sel] for a in "ned"], axis=1)
            sig = np.stack([tracks[f"sigma_{a}_m"][sel] for a in "ned"], axis=1)
            for k in range(3):
                axs9[k].plot(tt, sig[:, k] * M2FT, color=_c(tid), label=_track_label(tid, tob))
            if name is None:
                continue
            ob = next(o for o in obs if o.name == name)
            err = est - (ob.position_ned_m - p_at[sel])
            for k in range(3):
                axs8[k].plot(tt, err[:, k] * M2FT, color=_c(tid), label=_track_label(tid, tob))
                axs8[k].fill_between(
                    tt, -sig[:, k] * M2FT, sig[:, k] * M2FT, color=_c(tid), alpha=0.15
                )
    for k in range(3):
        axs8[k].set_ylabel(f"e_{AX[k]} (ft)")
        axs8[k].axhline(0, color="k", lw=0.5)
        axs9[k].set_ylabel(f"σ_{AX[k]} (ft)")
        axs9[k].set_yscale("log")
    for ax_ in (axs8, axs9):
        ax_[0].legend(fontsize=7)
        ax_[2].set_xlabel("t (s)")
    for k in range(3):
        lim = axs8[k].get_ylim()
        axs8[k].set_ylim(max(lim[0], -250), min(lim[1], 250))
    axs8[0].set_title("Fig. 8  Position estimation errors (estimate − truth), ±1σ shaded")
    axs9[0].set_title("Fig. 9  Standard deviation of the estimates")
    add(
        fig8,
        "fig08_est_error.png",
        "Fig. 8",
        "error of each track's relative-position "
        "estimate against the truth of the obstacle it belongs to, per axis, ±1σ",
    )
    add(fig9, "fig09_est_sigma.png", "Fig. 9", "the estimates' standard deviations")

    # ---- Fig 10: trajectory
    wps = mission_waypoints(mission_path) if mission_path else []
    fig, axs = plt.subplots(2, 1, figsize=(9, 7))
    for k, (j, lab) in enumerate(((1, "east (ft)"), (2, "altitude (ft)"))):
        sign = 1.0 if j == 1 else -1.0
        axs[k].plot(P[:, 0] * M2FT, sign * P[:, j] * M2FT, "b-", label="vehicle")
        for i, ob in enumerate(obs):
            c = ob.position_ned_m
            axs[k].add_patch(
                plt.Circle(
                    (c[0] * M2FT, sign * c[j] * M2FT), ob.radius_m * M2FT, color="r", alpha=0.8
                )
            )
            axs[k].add_patch(
                plt.Circle(
                    (c[0] * M2FT, sign * c[j] * M2FT),
                    d_m * M2FT,
                    color="r",
                    fill=False,
                    ls="--",
                    label="d boundary" if i == 0 else None,
                )
            )
            axs[k].annotate(ob.name, (c[0] * M2FT, sign * c[j] * M2FT), fontsize=7)
        axs[k].plot(P[0, 0] * M2FT, sign * P[0, j] * M2FT, "go", label="start")
        for i, (p, _) in enumerate(wps):
            axs[k].plot(
                p[0] * M2FT, sign * p[j] * M2FT, "k^", label="waypoints" if i == 0 else None
            )
        if frames:
            sel = np.isfinite(frames["aim_n_m"])
            pa = sign * frames[f"aim_{'ned'[j]}_m"][sel]
            axs[k].plot(frames["aim_n_m"][sel] * M2FT, pa * M2FT, "m.", ms=2, label="aiming points")
        axs[k].set_aspect("equal", adjustable="datalim")
        axs[k].set_ylabel(lab)
    axs[0].invert_yaxis()  # east to the right of north: plot as seen from above
    axs[1].set_xlabel("north (ft)")
    axs[0].legend(fontsize=7, loc="upper left")
    axs[0].set_title("Fig. 10  Vehicle trajectory (top: from above; bottom: from the side)")
    add(
        fig,
        "fig10_trajectory.png",
        "Fig. 10",
        "trajectory with obstacles (filled), "
        "their d circles (dashed), start, waypoints and the aiming points used",
    )

    # ---- Fig 11: distances
    fig, ax = plt.subplots(figsize=(8, 4))
    for j, ob in enumerate(obs):
        dist = np.linalg.norm(P - ob.position_ned_m, axis=1) * M2FT
        ax.plot(t, dist, label=f"{ob.name}: min {dist.min():.1f} ft", color=_c(j))
    ax.axhline(d_m * M2FT, color="r", ls="--", label=f"d = {d_m * M2FT:.0f} ft")
    ax.set_ylim(0, max(600, d_m * M2FT * 2))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (ft)")
    ax.legend(fontsize=8)
    ax.set_title("Fig. 11  Distance from obstacles")
    add(fig, "fig11_distance.png", "Fig. 11", "distance from each obstacle's centre, d marked")

    # ---- Fig 12-14: position, velocity, acceleration
    specs = (
        ("fig12_position.png", "Fig. 12  Vehicle position", P, "pos", "m", "ft", None),
        (
            "fig13_velocity.png",
            "Fig. 13  Vehicle velocity (true and commanded reference)",
            V,
            "vel",
            "m_s",
            "ft/s",
            "vref",
        ),
        (
            "fig14_accel.png",
            "Fig. 14  Vehicle acceleration (true and guidance command)",
            A,
            "acc",
            "m_s2",
            "ft/s²",
            "acmd",
        ),
    )
    for fname, title, X, _pre, suf, unit, cmd in specs:
        fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for k in range(3):
            axs[k].plot(t, X[:, k] * M2FT, "b-", lw=1, label="true")
            if cmd and frames:
                axs[k].plot(
                    frames["t_s"],
                    frames[f"{cmd}_{'ned'[k]}_{suf}"] * M2FT,
                    "r-",
                    lw=0.8,
                    label="command",
                )
            if fname.startswith("fig12") and wps:
                for p, _ in wps:
                    axs[k].axhline(p[k] * M2FT, color="0.7", ls=":", lw=0.8)
            axs[k].set_ylabel(f"{AX[k]} ({unit})")
        axs[0].legend(fontsize=7)
        axs[2].set_xlabel("t (s)")
        axs[0].set_title(title)
        add(fig, fname, *title.split("  ", 1))

    # ---- Fig 15: critical flags
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if tracks:
        for n, tid in enumerate(sorted(set(tracks["track"].astype(int).tolist()))):
            sel = tracks["track"] == tid
            ax.step(
                tracks["t_s"][sel],
                tracks["critical"][sel] + 1.2 * n,
                where="post",
                color=_c(tid),
                label=_track_label(tid, tob),
            )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("critical flag (offset per track)")
    ax.legend(fontsize=7)
    ax.set_title("Fig. 15  Critical obstacle flags")
    add(
        fig,
        "fig15_critical.png",
        "Fig. 15",
        "1 while a track is the critical obstacle "
        "candidate (cone (19) and time-to-go (22) both hold), per track",
    )

    page = run_dir / "report.html"
    page.write_text(_html(scenario, metrics, figs))
    return page


def _fmt(v) -> str:
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else f"{v:.3f}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _timeline(scenario: Scenario, metrics: dict) -> str:
    """The paper's Sec. VI.C narrative for this flight: start, passes, waypoint, stop."""
    parts = ["start at X0: t = 0.0 s"]
    for ob, tc, sep in zip(
        scenario.obstacles,
        metrics.get("closest_approach_time_s", []),
        metrics.get("min_separation_m", []),
        strict=False,
    ):
        parts.append(
            f"passed {html.escape(ob.name)} at t = {tc:.1f} s, {sep * M2FT:.1f} ft from its centre"
        )
    for tw in metrics.get("waypoint_time_s", []):
        if tw is not None and math.isfinite(tw):
            parts.append(f"reached the waypoint at t = {tw:.1f} s")
    dur = metrics.get("sim_duration_s")
    if dur:
        err = metrics.get("final_position_error_m")
        errs = f", {err * M2FT:.1f} ft from the final point" if err is not None else ""
        parts.append(f"stopped and handed back by t = {dur:.1f} s{errs}")
    return "; ".join(parts) + "."


def _html(scenario: Scenario, metrics: dict, figs) -> str:
    ok = metrics.get("passed")
    rows = []
    for name, c in metrics.get("criteria", {}).items():
        rows.append(
            f"<tr><td>{html.escape(name)}</td><td>{_fmt(c['value'])}</td>"
            f"<td>{_fmt(c['limit'])}</td><td class={'ok' if c['ok'] else 'bad'}>"
            f"{'pass' if c['ok'] else 'FAIL'}</td></tr>"
        )
    keys = (
        "min_separation_m",
        "min_separation_ft",
        "waypoint_miss_m",
        "waypoint_miss_ft",
        "final_position_error_m",
        "final_position_error_ft",
        "estimation_error_at_closest_m",
        "estimation_error_at_closest_ft",
        "association_errors",
        "false_measurements",
        "duplicate_tracks",
        "realtime_factor",
        "companion_latency_ms",
        "sim_duration_s",
        "seed",
    )
    mrows = "".join(
        f"<tr><td>{k}</td><td>{_fmt(metrics[k])}</td></tr>" for k in keys if k in metrics
    )
    body = "".join(
        f'<figure><img src="figures/{f}" alt="{html.escape(n)}"><figcaption><b>{html.escape(n)}'
        f"</b> {html.escape(cap)}</figcaption></figure>"
        for f, n, cap in figs
    )
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>visavoid flight: {html.escape(scenario.name)}</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:auto;padding:1em}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px}}
.ok{{color:#070}}.bad{{color:#b00;font-weight:bold}}img{{max-width:100%}}
figure{{margin:1.5em 0}}</style></head><body>
<h1>Flight <code>{html.escape(scenario.name)}</code>:
<span class={"ok" if ok else "bad"}>{"PASSED" if ok else "FAILED"}</span></h1>
<p>{html.escape(scenario.description)}</p>
<h2>Pass criteria (SI)</h2>
<table><tr><th>criterion</th><th>value</th><th>limit</th><th></th></tr>{"".join(rows)}</table>
<h2>Timeline (vehicle clock)</h2><p>{_timeline(scenario, metrics)}</p>
<h2>Metrics</h2><table>{mrows}</table>
<p>All metrics with units: <a href="metrics.json">metrics.json</a>. Logs:
<code>truth.csv</code>, <code>camera_truth.csv</code>, <code>companion/*.csv</code>,
<code>flight.tlog</code>.</p>
<h2>Figures (the paper's Figs. 6–15, from this flight)</h2>{body}
<pre>{html.escape(json.dumps(metrics.get("versions", {})))}</pre>
</body></html>
"""
