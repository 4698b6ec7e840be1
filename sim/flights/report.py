"""The flight report: the paper's Figures 6–15 drawn from one flight's logs, and a page.

``write_report(run_dir, scenario, truth, cam_truth, metrics)`` reads the
companion log tables in ``run_dir/companion`` (the CSV contract of
``visavoid/companion/complog.py``), draws one PNG per figure into ``run_dir/figures`` and
writes ``run_dir/report.html`` showing the metrics and the figures. Axes are in
the paper's units (ft, ft/s, ft/s²) with SI in the metrics table, time on the
vehicle clock (s).

Figures (paper numbering):
 6 image measurements u, v per track, with the true projections of the obstacles;
 7 z-test values of each measurement against each track, the threshold, and the
   track each measurement was assigned to;
 8 position estimation errors (estimate − truth, the truth moving with a moving obstacle)
   per axis and obstacle; 8b (when the companion logs obs_vel_* and something moves or a
   track estimates a velocity) the obstacle velocity
   estimates over the true velocities;
 9 the estimates' standard deviations per axis;
10 trajectory (top and side view) with the obstacles, their d circles, start and waypoints,
   one row per avoiding leg in that leg's frame; a moving obstacle as its path over the leg
   and the sphere where it was at the closest approach;
11 distance from each obstacle with d marked;
12–14 position, velocity and acceleration with the commands.

Figures 8, 9 and 12–14 show vectors in the frame of the leg flown at the time (the
companion's ``legs.csv``: along the leg, right of it, below it; a rotation of NED, so a
level leg to the north reads north, east, down, as in the paper), see :class:`LegView`;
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

from mavlink_bridge.units import FT_TO_M
from sim.flights.metrics import mission_waypoints, read_csv
from sim.scenarios.scenario import Scenario

M2FT = 1.0 / FT_TO_M
AX = ("north", "east", "down")
TRACK_COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _c(i: int) -> str:
    return TRACK_COLORS[int(i) % len(TRACK_COLORS)]


def _vec(t: dict, prefix: str, suffix: str) -> np.ndarray:
    return np.stack([t[f"{prefix}_{a}_{suffix}"] for a in ("n", "e", "d")], axis=1)


class LegView:
    """The companion's leg frames (``companion/legs.csv``) as the report's axes.

    A vector (NED) at time t is shown in the frame of the leg in use then, F_L: along
    the leg (x), right of it (y) and below it (z), a rotation only, in which the filter
    and the guidance work. A position is shown over the ground instead
    (:meth:`position`): along the route, right of the leg, height above home. A level leg
    flown to the east then reads like the paper's leg to the north (north, east, down).
    Before the first leg frame (a take-off) the first leg's frame; without any (no
    avoiding leg) plain NED.
    """

    AXES = ("along-track", "cross-track (right)", "below")
    NED_AXES = AX
    #: the axes of :meth:`position`
    POSITION_AXES = ("along the route", "cross-track (right)", "height")

    def __init__(self, legs: dict[str, np.ndarray]):
        if not legs or not len(np.atleast_1d(legs["t_s"])):
            self.t0_s, self.legs = np.array([-math.inf]), np.array([-1])
            self.R_LN = self.R_HN = np.eye(3)[None]
            self.origin_m, self.route_m = np.zeros((1, 3)), np.zeros(1)
            self.axes = self.NED_AXES
            return
        t = np.atleast_1d(legs["t_s"]).astype(float)
        x = np.stack([np.atleast_1d(legs[f"x_{a}"]) for a in "ned"], axis=1)
        y = np.stack([np.atleast_1d(legs[f"y_{a}"]) for a in "ned"], axis=1)
        z = np.cross(x, y)
        self.R_LN = np.stack([x, y, z], axis=1)  # rows: the leg's axes in NED
        # the heading frame: the leg's along and right axes made horizontal (positions)
        xh = np.stack([x[:, 0], x[:, 1], np.zeros(len(x))], axis=1)
        xh /= np.linalg.norm(xh, axis=1, keepdims=True)
        self.R_HN = np.stack([xh, y, np.tile([0.0, 0.0, 1.0], (len(x), 1))], axis=1)
        self.t0_s = np.where(np.isfinite(t), t, -math.inf)
        self.legs = np.atleast_1d(legs["leg"]).astype(int)
        self.axes = self.AXES
        self.origin_m = np.stack([np.atleast_1d(legs[f"origin_{a}_m"]) for a in "ned"], axis=1)
        # distance along the route (over the ground) at each frame's origin: the first
        # leg's from home, as the paper's north; each leg after the previous one's end
        ground = np.atleast_1d(legs["length_m"]).astype(float) * np.hypot(x[:, 0], x[:, 1])
        self.route_m = np.zeros(len(t))
        for i in range(len(t)):
            if i == 0:
                self.route_m[i] = float(self.origin_m[0] @ self.R_HN[0, 0])
            elif self.legs[i] == self.legs[i - 1]:
                d = self.origin_m[i] - self.origin_m[i - 1]
                self.route_m[i] = self.route_m[i - 1] + float(d @ self.R_HN[i - 1, 0])
            else:
                self.route_m[i] = self.route_m[i - 1] + float(ground[i - 1])

    def _rows(self, t_s) -> np.ndarray:
        return np.clip(np.searchsorted(self.t0_s, np.asarray(t_s), side="right") - 1, 0, None)

    def rotate(self, t_s: np.ndarray, V_ned: np.ndarray) -> np.ndarray:
        """(N,) times (s), (N, 3) NED vectors -> (N, 3) in the leg frame in use then."""
        k = self._rows(t_s)
        return np.einsum("kij,kj->ki", self.R_LN[k], np.asarray(V_ned, dtype=float))

    def position(self, t_s: np.ndarray, P_ned_m: np.ndarray, row: int | None = None) -> np.ndarray:
        """(N, 3) NED positions (m) at (N,) times -> (along the route, right of the leg,
        height) in m, over the ground: the distance along the route's legs (the paper's
        north for a leg to the north from home), the offset to the right of the leg's
        line, and the height above home (a climbing leg climbs in it). ``row``: use that
        frame for every position instead of the one in use at t."""
        P = np.atleast_2d(np.asarray(P_ned_m, dtype=float))
        k = self._rows(t_s) if row is None else np.full(len(P), row)
        Q = np.einsum("kij,kj->ki", self.R_HN[k], P - self.origin_m[k])
        return np.stack([Q[:, 0] + self.route_m[k], Q[:, 1], -P[:, 2]], axis=1)

    def windows(self, t_end_s: float) -> list[tuple[int, float, float, int]]:
        """Per mission leg: (leg, from s, to s, the row of its last frame)."""
        out = []
        idx = sorted(set(self.legs.tolist()))
        for n, leg in enumerate(idx):
            rows = np.flatnonzero(self.legs == leg)
            t_from = -math.inf if n == 0 else float(self.t0_s[rows[0]])
            later = [float(self.t0_s[np.flatnonzero(self.legs == j)[0]]) for j in idx[n + 1 :]]
            out.append((leg, t_from, later[0] if later else t_end_s, int(rows[-1])))
        return out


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
    view = LegView(table("legs.csv"))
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

    # ---- Fig 8b: the obstacle velocity estimates (companions that log obs_vel_*), where
    # an obstacle moves or a track estimates a velocity (a static-model track logs zeros)
    has_vel = bool(tracks) and all(f"obs_vel_{a}_m_s" in tracks for a in "ned")
    if has_vel and (
        any(ob.moving for ob in obs)
        or any(np.any(tracks[f"obs_vel_{a}_m_s"] != 0.0) for a in "ned")
    ):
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

    # ---- Fig 10: trajectory, one row per avoiding leg in its own frame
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

    # ---- Fig 11: distances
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
        "velocity_error_at_closest_m_s",
        "velocity_error_at_closest_ft_s",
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
