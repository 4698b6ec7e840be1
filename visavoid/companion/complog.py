"""The companion log: plain CSV tables, one row per record, flushed once per frame.

A log directory holds:

Every position, velocity and acceleration is NED (m, m/s, m/s²), origin at home, even
where the avoider computed it in a leg frame F_L (:mod:`visavoid.core.legs`).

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
import math
import time
from pathlib import Path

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


def _fmt(x: object) -> object:
    if isinstance(x, float):  # includes numpy floats: write plain decimal
        return "nan" if math.isnan(x) else repr(float(x))
    if isinstance(x, bool):
        return int(x)
    return x


def _cell(x: object) -> str:
    """One field of a numeric table: the text csv.writer writes for ``_fmt(x)`` (floats,
    numpy's too, as repr; bools as 0/1), without its per-row overhead."""
    t = type(x)
    if t is float:
        return repr(x)  # repr(nan) is "nan", as _fmt writes it
    if t is int:
        return repr(x)
    if t is bool:
        return "1" if x else "0"
    if isinstance(x, float):
        return repr(float(x))
    if isinstance(x, str):
        if any(ch in x for ch in ',"\r\n'):
            return '"' + x.replace('"', '""') + '"'
        return x
    return str(_fmt(x))


#: file buffer: far more than one frame's rows, so that none is written out half
LOG_BUFFER_BYTES = 1 << 16


class _Table:
    """One CSV table. ``text``: it has free-text columns (quoted by the csv module);
    numeric tables are written field by field (:func:`_cell`, the same bytes)."""

    def __init__(self, path: Path, columns: tuple[str, ...], text: bool = False):
        self.columns = columns
        self.f = open(path, "w", newline="", buffering=LOG_BUFFER_BYTES)  # closed in close()
        self.w = csv.writer(self.f) if text else None
        csv.writer(self.f).writerow(columns)
        self.f.flush()
        self.dirty = False

    def row(self, values: dict[str, object], flush: bool = True) -> None:
        get = values.get
        if self.w is not None:
            self.w.writerow([_fmt(get(c, math.nan)) for c in self.columns])
        else:
            self.f.write(",".join([_cell(get(c, math.nan)) for c in self.columns]) + "\r\n")
        if flush:
            self.f.flush()
        else:
            self.dirty = True

    def flush(self) -> None:
        if self.dirty and not self.f.closed:
            self.f.flush()
            self.dirty = False

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()


class CompanionLog:
    """Writes the companion log tables into ``directory`` (created if needed)."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.frames = _Table(self.dir / "frames.csv", FRAME_COLUMNS)
        self.measurements = _Table(self.dir / "measurements.csv", MEAS_COLUMNS)
        self.tracks = _Table(self.dir / "tracks.csv", TRACK_COLUMNS)
        self.ztest = _Table(self.dir / "ztest.csv", ZTEST_COLUMNS)
        self.events = _Table(self.dir / "events.csv", EVENT_COLUMNS, text=True)
        self.legs = _Table(self.dir / "legs.csv", LEG_COLUMNS)

    def frame(self, row: dict[str, object]) -> None:
        """Write a frame's frames.csv row, then flush every table: the frame's
        measurement, z-test and track rows (written unflushed before it) and this row
        reach the files together, once a frame."""
        self.frames.row(row, flush=False)
        for t in (self.measurements, self.ztest, self.tracks, self.frames):
            t.flush()

    def event(self, t_s: float, kind: str, text: str = "") -> None:
        """Log an event at vehicle time ``t_s`` (s; NaN if unknown)."""
        self.events.row({"t_s": t_s, "wall_s": time.time(), "kind": kind, "text": text})

    def leg(self, t_s: float, index: int, frame) -> None:
        """Log a leg frame (:class:`visavoid.core.legs.LegFrame`) that the companion begins to
        use at vehicle time ``t_s`` for mission leg ``index``: its origin and waypoint
        (NED, m) and axes x (along the leg) and y (right of it) in NED."""
        o, w, R = frame.origin_ned_m, frame.waypoint_ned_m, frame.R_NL
        self.legs.row(
            {
                "leg": index,
                "t_s": t_s,
                **{f"origin_{a}_m": float(o[i]) for i, a in enumerate("ned")},
                **{f"waypoint_{a}_m": float(w[i]) for i, a in enumerate("ned")},
                **{f"x_{a}": float(R[i, 0]) for i, a in enumerate("ned")},
                **{f"y_{a}": float(R[i, 1]) for i, a in enumerate("ned")},
                "length_m": frame.length_m,
                "heading_deg": math.degrees(frame.heading_rad),
                "climb_deg": math.degrees(frame.climb_rad),
            }
        )

    def close(self) -> None:
        """Close every table."""
        for t in (self.frames, self.measurements, self.tracks, self.ztest, self.events, self.legs):
            t.close()


def read_table(path: str | Path):
    """Read one log table -> numpy structured array (one row per record; may be empty).

    Text columns (events' kind/text) come back as strings.
    """
    import numpy as np

    path = Path(path)
    with open(path) as f:
        header = f.readline().strip().split(",")
        rows = list(csv.reader(f))
    text_cols = {"kind", "text"}
    dtype = [(c, "U200" if c in text_cols else "f8") for c in header]
    out = np.zeros(len(rows), dtype=dtype)
    for i, r in enumerate(rows):
        if len(r) != len(header):
            out = out[:i]  # a row cut by a kill: keep everything before it
            break
        for c, v in zip(header, r, strict=True):
            out[c][i] = v if c in text_cols else float(v)
    return out
