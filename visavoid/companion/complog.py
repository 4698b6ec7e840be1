"""The companion log: plain CSV tables, one row per record, flushed once per frame.

The tables and their columns are the schema in :mod:`mavlink_bridge.complog_schema`
(its docstring says what each column holds; the flight tools read the log by it);
this module writes them. A killed process leaves every frame logged before the kill
intact: a frame's rows in all tables are flushed together after its frames.csv row,
events as they happen.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

from mavlink_bridge.complog_schema import (
    EVENT_COLUMNS,
    FRAME_COLUMNS,
    GUIDANCE_MODES,
    LEG_COLUMNS,
    MEAS_COLUMNS,
    PHASES,
    TEXT_COLUMNS,
    TRACK_COLUMNS,
    ZTEST_COLUMNS,
)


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
    text_cols = TEXT_COLUMNS
    dtype = [(c, "U200" if c in text_cols else "f8") for c in header]
    out = np.zeros(len(rows), dtype=dtype)
    for i, r in enumerate(rows):
        if len(r) != len(header):
            out = out[:i]  # a row cut by a kill: keep everything before it
            break
        for c, v in zip(header, r, strict=True):
            out[c][i] = v if c in text_cols else float(v)
    return out


# the codes frames.csv holds, for the companion that writes them
__all__ = ["GUIDANCE_MODES", "PHASES", "CompanionLog", "read_table"]
