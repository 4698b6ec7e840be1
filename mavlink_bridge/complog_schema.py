"""The companion log's schema: the contract between the companion that writes the log
(``visavoid.companion.complog``) and the flight tools that read it (``sim.flights.metrics``,
``sim.flights.report``, ``sim.campaign.stats``): plain CSV tables, one row per record.

Every position, velocity and acceleration is NED (m, m/s, m/s²), origin at home, even
where the avoider computed it in a leg frame F_L (:mod:`visavoid.core.legs`).
A log directory holds:

- ``frames.csv``: one row per processed camera frame: frame sequence, capture
  time on the vehicle clock (s), own-ship state used (m, m/s, m/s²,
  roll/pitch/yaw rad), number of measurements and tracks, the most critical
  track (-1 none), aiming point (m; NaN when none), time-to-go (s, vehicle
  clock; NaN when none), guidance acceleration command and the velocity
  reference sent (m/s², m/s) and the yaw sent (rad), mission phase (PHASES),
  guidance mode (GUIDANCE_MODES) and leg, the own-ship position in the leg's frame
  (``leg_x_m`` along the leg, ``leg_y_m`` right of it, ``leg_z_m`` below it; NaN off
  avoiding legs), and the per-frame latency from frame received to
  setpoint sent (ms, wall clock: diagnostics only) and its parts: receive +
  JPEG decode (at half scale for the sim stream: a full decode, when the detector needs
  one, counts in detection), detection, avoider step (ms); the process CPU time when the
  setpoint was sent (s, ``time.process_time``: its differences are CPU per frame)
  and the wall time the frame was received (s, ``time.perf_counter``: its
  differences are the frame-to-frame cycle, which in lockstep sets the
  real-time factor).
- ``measurements.csv``: one row per pixel measurement: frame, time, index in
  the frame, u/v/σ (px), the track it went to (-1 none) and whether it started
  that track.
- ``tracks.csv``: one row per track per frame: estimated relative position
  (obstacle − vehicle, m), estimated obstacle position (m), the
  estimate's standard deviations (m; along NED, and ``sigma_x/y/z_m`` along the leg
  frame's axes, in which the filter works), whether it was updated this frame, its
  critical flag and the obstacle's estimated velocity (m/s; 0 for the static model).
- ``ztest.csv``: one row per measurement × track pair: the z-test value (13).
- ``events.csv``: vehicle time, wall time, kind, text (mode changes, phases,
  link loss, errors).
- ``legs.csv``: one row per leg frame the companion began to use: the mission leg,
  vehicle time (s), origin and waypoint (m), the axes x (along the leg) and y (right
  of it, horizontal) as NED unit vectors, length (m), heading and climb (deg).

Every file starts with a header row; ``numpy.genfromtxt(path, delimiter=",",
names=True)`` (or pandas ``read_csv``) reads it, and a killed process leaves
every frame logged before the kill intact: a frame's rows in all tables are
flushed together after its frames.csv row, events as they happen.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

FRAME_COLUMNS = (
    "seq",
    "t_s",
    "pos_n_m",
    "pos_e_m",
    "pos_d_m",
    "vel_n_m_s",
    "vel_e_m_s",
    "vel_d_m_s",
    "acc_n_m_s2",
    "acc_e_m_s2",
    "acc_d_m_s2",
    "roll_rad",
    "pitch_rad",
    "yaw_rad",
    "n_meas",
    "n_tracks",
    "critical_track",
    "aim_n_m",
    "aim_e_m",
    "aim_d_m",
    "t_go_s",
    "t_f_s",
    "acmd_n_m_s2",
    "acmd_e_m_s2",
    "acmd_d_m_s2",
    "vref_n_m_s",
    "vref_e_m_s",
    "vref_d_m_s",
    "phase",
    "guidance",
    "leg",
    "latency_ms",
    "decode_ms",
    "detect_ms",
    "avoid_ms",
    "cpu_s",
    "received_s",
    "yaw_sp_rad",
    "leg_x_m",
    "leg_y_m",
    "leg_z_m",
)
MEAS_COLUMNS = ("seq", "t_s", "meas", "u_px", "v_px", "sigma_px", "track", "new_track")
TRACK_COLUMNS = (
    "seq",
    "t_s",
    "track",
    "rel_n_m",
    "rel_e_m",
    "rel_d_m",
    "obs_n_m",
    "obs_e_m",
    "obs_d_m",
    "sigma_n_m",
    "sigma_e_m",
    "sigma_d_m",
    "sigma_x_m",
    "sigma_y_m",
    "sigma_z_m",
    "updated",
    "critical",
    "obs_vel_n_m_s",
    "obs_vel_e_m_s",
    "obs_vel_d_m_s",
    "mount_roll_rad",
    "mount_pitch_rad",
    "mount_yaw_rad",
)
ZTEST_COLUMNS = ("seq", "t_s", "meas", "track", "ztest")
EVENT_COLUMNS = ("t_s", "wall_s", "kind", "text")
LEG_COLUMNS = (
    "leg",
    "t_s",
    "origin_n_m",
    "origin_e_m",
    "origin_d_m",
    "waypoint_n_m",
    "waypoint_e_m",
    "waypoint_d_m",
    "x_n",
    "x_e",
    "x_d",
    "y_n",
    "y_e",
    "y_d",
    "length_m",
    "heading_deg",
    "climb_deg",
)

# Mission phases as logged (integers so frames.csv stays numeric).
PHASES = {
    "wait": 0,
    "engage": 1,
    "avoid": 2,
    "stop": 3,
    "hold": 4,
    "done": 5,
    "transit": 6,
    "align": 7,
    "brake": 8,
}
# The avoider's guidance mode per frame (AvoiderStep.mode); -1 when it did not run.
GUIDANCE_MODES = {"pn": 0, "meg": 1, "pn_aim": 2, "escape": 3, "coast": 4}

#: guidance modes that are avoidance manoeuvres (not PN to the waypoint, not coasting)
MANOEUVRE_MODES = tuple(GUIDANCE_MODES[m] for m in ("meg", "pn_aim", "escape"))

#: table name -> its columns, in file order; the file is ``<name>.csv`` in the log directory
TABLES: dict[str, tuple[str, ...]] = {
    "frames": FRAME_COLUMNS,
    "measurements": MEAS_COLUMNS,
    "tracks": TRACK_COLUMNS,
    "ztest": ZTEST_COLUMNS,
    "events": EVENT_COLUMNS,
    "legs": LEG_COLUMNS,
}
#: the free-text columns (quoted CSV); every other column is a number
TEXT_COLUMNS = frozenset({"kind", "text"})


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """A CSV with a header row -> {column: array}; numeric columns as float, the rest
    as str. A last row cut short by a killed writer is dropped."""
    with open(path, newline="") as f:
        r = csv.reader(f)
        try:
            header = next(r)
        except StopIteration:
            return {}
        rows = [row for row in r if len(row) == len(header)]
    out: dict[str, np.ndarray] = {}
    for j, c in enumerate(header):
        col = [row[j] for row in rows]
        try:
            out[c] = np.array([float(x) for x in col], dtype=float)
        except ValueError:
            out[c] = np.array(col, dtype=str)
    return out


def read_log_table(log_dir: str | Path, name: str) -> dict[str, np.ndarray]:
    """The companion log's table ``name`` (a key of :data:`TABLES`; KeyError otherwise)
    in ``log_dir`` -> {column: array} as :func:`read_csv_columns`; {} if the file is
    absent (nothing was logged). A reader may index only columns of the schema
    (``tests/unit/test_complog_schema.py`` checks the simulator's readers)."""
    path = Path(log_dir) / f"{name}.csv"
    if name not in TABLES:
        raise KeyError(f"no companion log table {name!r}; the tables: {list(TABLES)}")
    return read_csv_columns(path) if path.is_file() else {}


__all__ = [
    "EVENT_COLUMNS",
    "FRAME_COLUMNS",
    "GUIDANCE_MODES",
    "LEG_COLUMNS",
    "MANOEUVRE_MODES",
    "MEAS_COLUMNS",
    "PHASES",
    "TABLES",
    "TEXT_COLUMNS",
    "TRACK_COLUMNS",
    "ZTEST_COLUMNS",
    "read_csv_columns",
    "read_log_table",
]
