"""The flight report's figures: one function per figure of the paper (Figs. 6-15).

Each ``figNN_*`` function draws one figure (or a pair) from a :class:`ReportInputs`, the
logs of one flight, and saves it through :meth:`ReportInputs.add` as a PNG in the run's
``figures`` directory, listing it for the page. Axes in the paper's units (ft, ft/s,
ft/s²), time on the vehicle clock (s); vectors in the leg frame in use (:class:`LegView`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from mavlink_bridge.units import M_TO_FT
from sim.flights.legview import LegView
from sim.flights.metrics import mission_waypoints
from sim.scenarios.scenario import Obstacle

if TYPE_CHECKING:
    from matplotlib.figure import Figure

M2FT = M_TO_FT
TRACK_COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _c(i: int) -> str:
    return TRACK_COLORS[int(i) % len(TRACK_COLORS)]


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


@dataclass
class ReportInputs:
    """One flight's logs as the figures use them. Companion tables (column -> (N,) array,
    empty dict if absent): ``frames``, ``meas``, ``tracks``, ``ztest``; ``view``: the leg
    frames; ``tob``: track id (str) -> obstacle name; vehicle truth ``t`` (N,) s and ``P``,
    ``V``, ``A`` (N, 3) NED m, m/s, m/s²; ``obs``: the scenario's obstacles; ``d_m``: the
    separation d, m; ``cam_truth``: the renderer's true projections; ``figs``: (file,
    label, caption) of each figure saved so far."""

    figdir: Path
    frames: dict
    meas: dict
    tracks: dict
    ztest: dict
    view: LegView
    tob: dict
    t: np.ndarray
    P: np.ndarray
    V: np.ndarray
    A: np.ndarray
    obs: list[Obstacle]
    d_m: float
    cam_truth: dict
    metrics: dict
    mission_path: Path | None = None
    figs: list[tuple[str, str, str]] = field(default_factory=list)

    def add(self, fig: Figure, fname: str, label: str, caption: str) -> None:
        """Save one figure and list it (file, "Fig. N", caption) for the page."""
        _save(fig, self.figdir / fname)
        self.figs.append((fname, label, caption))


def fig06_measurements(r: ReportInputs) -> None:
    """Fig. 6: detections per frame and the measured u, v (px) by track over the true
    projections of the obstacle centres."""
    frames, meas, cam_truth, obs, tob, add = r.frames, r.meas, r.cam_truth, r.obs, r.tob, r.add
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


def fig07_ztest(r: ReportInputs) -> None:
    """Fig. 7: z-test values of each measurement against each track, the threshold, and
    the track each measurement was assigned to."""
    meas, ztest, metrics, tob, add = r.meas, r.ztest, r.metrics, r.tob, r.add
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


def fig08_09_estimates(r: ReportInputs) -> None:
    """Figs. 8 and 9: position estimation errors (estimate − truth, ft, leg axes, ±1σ)
    and the estimates' standard deviations (ft)."""
    tracks, view, tob, t, P, obs, add = r.tracks, r.view, r.tob, r.t, r.P, r.obs, r.add
    fig8, axs8 = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    fig9, axs9 = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    if tracks:
        p_at = np.stack([np.interp(tracks["t_s"], t, P[:, k]) for k in range(3)], axis=1)
        for tid in sorted(set(tracks["track"].astype(int).tolist())):
            name = tob.get(str(tid))
            sel = tracks["track"] == tid
            tt = tracks["t_s"][sel]
            est = view.rotate(tt, np.stack([tracks[f"rel_{a}_m"][sel] for a in "ned"], axis=1))
            leg_sig = "sigma_x_m" in tracks and view.axes is LegView.AXES
            sig = np.stack(
                [tracks[f"sigma_{a}_m"][sel] for a in ("xyz" if leg_sig else "ned")], axis=1
            )
            for k in range(3):
                axs9[k].plot(tt, sig[:, k] * M2FT, color=_c(tid), label=_track_label(tid, tob))
            if name is None:
                continue
            ob = next(o for o in obs if o.name == name)
            err = est - view.rotate(tt, ob.position_at(tt) - p_at[sel])
            for k in range(3):
                axs8[k].plot(tt, err[:, k] * M2FT, color=_c(tid), label=_track_label(tid, tob))
                axs8[k].fill_between(
                    tt, -sig[:, k] * M2FT, sig[:, k] * M2FT, color=_c(tid), alpha=0.15
                )
    for k in range(3):
        axs8[k].set_ylabel(f"e {view.axes[k]} (ft)", fontsize=8)
        axs8[k].axhline(0, color="k", lw=0.5)
        axs9[k].set_ylabel(f"σ {view.axes[k]} (ft)", fontsize=8)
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


def fig08b_obstacle_velocity(r: ReportInputs) -> None:
    """Fig. 8b: each track's obstacle-velocity estimate over the truth (ft/s, leg axes);
    drawn only when the companion logs obs_vel_* and an obstacle moves or a track
    estimates a velocity (a static-model track logs zeros)."""
    tracks, view, tob, t, obs, add = r.tracks, r.view, r.tob, r.t, r.obs, r.add
    has_vel = bool(tracks) and all(f"obs_vel_{a}_m_s" in tracks for a in "ned")
    if not has_vel or not (
        any(ob.moving for ob in obs)
        or any(np.any(tracks[f"obs_vel_{a}_m_s"] != 0.0) for a in "ned")
    ):
        return
    fig, axs = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ob in obs:
        vt = view.rotate(t, np.broadcast_to(ob.velocity_ned_m_s, (len(t), 3)))
        for k in range(3):
            axs[k].plot(t, vt[:, k] * M2FT, "-", color="0.6", lw=2.5,
                        label=f"true {ob.name}" if k == 0 else None, zorder=1)  # fmt: skip
    for tid in sorted(set(tracks["track"].astype(int).tolist())):
        sel = tracks["track"] == tid
        tt = tracks["t_s"][sel]
        ve = view.rotate(tt, np.stack([tracks[f"obs_vel_{a}_m_s"][sel] for a in "ned"], 1))
        for k in range(3):
            axs[k].plot(tt, ve[:, k] * M2FT, color=_c(tid),
                        label=_track_label(tid, tob) if k == 0 else None)  # fmt: skip
    for k in range(3):
        axs[k].set_ylabel(f"v {view.axes[k]} (ft/s)", fontsize=8)
    axs[0].legend(fontsize=7)
    axs[2].set_xlabel("t (s)")
    axs[0].set_title("Obstacle velocity: each track's estimate and the truth")
    add(
        fig,
        "fig08b_obs_velocity.png",
        "Fig. 8b",
        "each track's estimate of its obstacle's velocity (NED, in the leg's axes) "
        "over the true velocities (grey); a static-model track reads 0",
    )


def fig10_trajectory(r: ReportInputs) -> None:
    """Fig. 10: trajectory (ft) from above and from the side, one row per avoiding leg in its frame,
    with obstacles, d circles, start, waypoints and aiming points."""
    frames, view, t, P, obs, d_m, mission_path, add = (
        r.frames,
        r.view,
        r.t,
        r.P,
        r.obs,
        r.d_m,
        r.mission_path,
        r.add,
    )
    wps = mission_waypoints(mission_path) if mission_path else []
    t_closest = [float(t[np.argmin(np.linalg.norm(P - ob.position_at(t), axis=1))]) for ob in obs]
    windows = view.windows(float(t[-1]))
    fig, axs = plt.subplots(len(windows), 2, figsize=(13, 3.8 * len(windows)), squeeze=False)
    for row, (leg, t_from, t_to, frame_row) in enumerate(windows):
        sel = (t >= t_from) & (t <= t_to)

        def at(p_ned, frame_row=frame_row):
            return view.position(np.zeros(len(np.atleast_2d(p_ned))), p_ned, frame_row)

        Q = at(P[sel]) if np.any(sel) else np.zeros((0, 3))  # along, right, height
        R_LN = view.R_LN[frame_row]  # for the heading in the title
        for k, (j, lab) in enumerate(((1, f"{view.axes[1]} (ft)"), (2, "height (ft)"))):
            ax = axs[row, k]
            ax.plot(Q[:, 0] * M2FT, Q[:, j] * M2FT, "b-", label="vehicle")
            for i, ob in enumerate(obs):
                if not t_from <= t_closest[i] <= t_to:
                    continue
                # a moving obstacle: its centre's path over this leg (a line, dots each
                # 2 s) and the sphere where it was at the closest approach
                c = at(ob.position_at(t_closest[i]))[0]
                xy = (c[0] * M2FT, c[j] * M2FT)
                if ob.moving:
                    tw = np.arange(max(t_from, t[0]), min(t_to, t[-1]) + 1e-9, 0.1)
                    path = at(ob.position_at(tw)) * M2FT
                    ax.plot(path[:, 0], path[:, j], "r-", lw=1, label="obstacle path")
                    ax.plot(path[::20, 0], path[::20, j], "r.", ms=3)
                ax.add_patch(plt.Circle(xy, ob.radius_m * M2FT, color="r", alpha=0.8))
                ax.add_patch(
                    plt.Circle(xy, d_m * M2FT, color="r", fill=False, ls="--", label="d boundary")
                )
                ax.annotate(ob.name, xy, fontsize=7)
            if len(Q):
                ax.plot(Q[0, 0] * M2FT, Q[0, j] * M2FT, "go", label="start")
            lo, hi = (Q.min(axis=0), Q.max(axis=0)) if len(Q) else (np.zeros(3), np.zeros(3))
            shown = 0
            for wp, _ in wps:
                w = at(wp)[0]
                if np.all(w >= lo - 1.0) and np.all(w <= hi + 1.0):
                    ax.plot(w[0] * M2FT, w[j] * M2FT, "k^", label=None if shown else "waypoint")
                    shown += 1
            if frames:
                fs = np.isfinite(frames["aim_n_m"]) & (frames["t_s"] >= t_from)
                fs &= frames["t_s"] <= t_to
                aim = np.stack([frames[f"aim_{a}_m"][fs] for a in "ned"], axis=1)
                if len(aim):
                    aim = at(aim)
                    ax.plot(aim[:, 0] * M2FT, aim[:, j] * M2FT, "m.", ms=2, label="aim")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_ylabel(lab)
            ax.set_xlabel("along the route (ft)")
            if k == 0:
                ax.invert_yaxis()  # right of the leg downwards: as seen from above
                heading = math.degrees(math.atan2(R_LN[0, 1], R_LN[0, 0]))
                ax.set_title(f"leg {leg}: heading {heading:.0f} deg, from above", fontsize=9)
            else:
                ax.set_title(f"leg {leg}: from the side", fontsize=9)
            handles, labels = ax.get_legend_handles_labels()
            keep = dict(zip(labels, handles, strict=True))
            if row == 0 and k == 0:
                ax.legend(keep.values(), keep.keys(), fontsize=7, loc="upper left")
    fig.suptitle("Fig. 10  Vehicle trajectory per leg: along the route, right of the leg, height")
    add(
        fig,
        "fig10_trajectory.png",
        "Fig. 10",
        "trajectory with obstacles (filled; a moving one where it was at the closest "
        "approach, its path a red line with a dot every 2 s), "
        "their d circles (dashed), start, waypoints and the aiming points used; one row "
        "per avoiding leg, in that leg's along-track / cross-track / height coordinates",
    )


def fig11_distance(r: ReportInputs) -> None:
    """Fig. 11: distance (ft) from each obstacle's centre over time, d marked."""
    t, P, obs, d_m, add = r.t, r.P, r.obs, r.d_m, r.add
    fig, ax = plt.subplots(figsize=(8, 4))
    for j, ob in enumerate(obs):
        dist = np.linalg.norm(P - ob.position_at(t), axis=1) * M2FT
        ax.plot(t, dist, label=f"{ob.name}: min {dist.min():.1f} ft", color=_c(j))
    ax.axhline(d_m * M2FT, color="r", ls="--", label=f"d = {d_m * M2FT:.0f} ft")
    ax.set_ylim(0, max(600, d_m * M2FT * 2))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (ft)")
    ax.legend(fontsize=8)
    ax.set_title("Fig. 11  Distance from obstacles")
    add(fig, "fig11_distance.png", "Fig. 11", "distance from each obstacle's centre, d marked")


def fig12_14_states(r: ReportInputs) -> None:
    """Figs. 12-14: position (ft, over the ground), velocity (ft/s) and acceleration (ft/s²) in the
    leg axes, with the commanded reference velocity and the guidance acceleration."""
    frames, view, t, P, V, A, add = r.frames, r.view, r.t, r.P, r.V, r.A, r.add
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
        XL = view.position(t, X) if fname.startswith("fig12") else view.rotate(t, X)
        CL = None
        if cmd and frames:
            C = np.stack([frames[f"{cmd}_{a}_{suf}"] for a in "ned"], axis=1)
            CL = view.rotate(frames["t_s"], C)
        for k in range(3):
            axs[k].plot(t, XL[:, k] * M2FT, "b-", lw=1, label="true")
            if CL is not None:
                axs[k].plot(frames["t_s"], CL[:, k] * M2FT, "r-", lw=0.8, label="command")
            names = view.POSITION_AXES if fname.startswith("fig12") else view.axes
            axs[k].set_ylabel(f"{names[k]} ({unit})", fontsize=8)
        axs[0].legend(fontsize=7)
        axs[2].set_xlabel("t (s)")
        axs[0].set_title(title)
        add(fig, fname, *title.split("  ", 1))


def fig15_critical(r: ReportInputs) -> None:
    """Fig. 15: critical-obstacle flag per track (offset per track) over time."""
    tracks, tob, add = r.tracks, r.tob, r.add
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


#: the figures in the page's order
FIGURES = (
    fig06_measurements,
    fig07_ztest,
    fig08_09_estimates,
    fig08b_obstacle_velocity,
    fig10_trajectory,
    fig11_distance,
    fig12_14_states,
    fig15_critical,
)
