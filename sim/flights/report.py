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

The figures are drawn by :mod:`sim.flights.report_figures` (one function per figure), the
leg frames come from :mod:`sim.flights.legview` and the page from
:mod:`sim.flights.report_html`; this module composes them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mavlink_bridge.complog_schema import read_log_table
from mavlink_bridge.units import FT_TO_M
from sim.flights.legview import AX, LegView
from sim.flights.metrics import ned_columns
from sim.flights.report_figures import FIGURES, M2FT, TRACK_COLORS, ReportInputs
from sim.flights.report_html import page_html
from sim.scenarios.scenario import Scenario

__all__ = ["AX", "M2FT", "TRACK_COLORS", "LegView", "read_inputs", "write_report"]


def read_inputs(
    run_dir: Path,
    scenario: Scenario,
    truth: dict[str, np.ndarray],
    cam_truth: dict[str, np.ndarray],
    metrics: dict,
    mission_path: Path | None = None,
) -> ReportInputs:
    """The companion log tables of ``run_dir/companion`` (absent ones empty) and the truth
    (``truth``: t_s (N,) s, pos/vel/acc_{n,e,d} in m, m/s, m/s²) as the figures use them;
    creates ``run_dir/figures``."""
    run_dir = Path(run_dir)
    comp = run_dir / "companion"
    figdir = run_dir / "figures"
    figdir.mkdir(parents=True, exist_ok=True)

    frames, meas, tracks, ztest = (
        read_log_table(comp, "frames"),
        read_log_table(comp, "measurements"),
        read_log_table(comp, "tracks"),
        read_log_table(comp, "ztest"),
    )
    return ReportInputs(
        figdir=figdir,
        frames=frames,
        meas=meas,
        tracks=tracks,
        ztest=ztest,
        view=LegView(read_log_table(comp, "legs")),
        tob=metrics.get("track_obstacle", {}),
        t=truth["t_s"],
        P=ned_columns(truth, "pos", "m"),
        V=ned_columns(truth, "vel", "m_s"),
        A=ned_columns(truth, "acc", "m_s2"),
        obs=scenario.obstacles,
        d_m=scenario.pass_criteria.get("min_separation_m", 100 * FT_TO_M),
        cam_truth=cam_truth,
        metrics=metrics,
        mission_path=mission_path,
    )


def write_report(
    run_dir: Path,
    scenario: Scenario,
    truth: dict[str, np.ndarray],
    cam_truth: dict[str, np.ndarray],
    metrics: dict,
    mission_path: Path | None = None,
) -> Path:
    """Draw the figures into ``run_dir/figures`` and write ``run_dir/report.html``;
    returns the page's path."""
    r = read_inputs(run_dir, scenario, truth, cam_truth, metrics, mission_path)
    for draw in FIGURES:
        draw(r)
    page = Path(run_dir) / "report.html"
    page.write_text(page_html(scenario, r.metrics, r.figs))
    return page
