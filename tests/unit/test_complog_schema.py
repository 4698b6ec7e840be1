"""The companion log's schema (mavlink_bridge.complog_schema) is the one contract between
the companion that writes the log and the flight tools that read it."""

from __future__ import annotations

import ast
import csv
from pathlib import Path

import pytest

from mavlink_bridge.complog_schema import TABLES, read_log_table
from visavoid.companion.complog import CompanionLog

ROOT = Path(__file__).resolve().parents[2]
#: the modules of the simulator that read companion logs, and the names they give the tables
READERS = [
    "sim/flights/metrics.py",
    "sim/flights/report_figures.py",
    "sim/flights/legview.py",
    "sim/campaign/stats.py",
]
TABLE_OF_NAME = {
    "frames": "frames",
    "meas": "measurements",
    "tracks": "tracks",
    "ztest": "ztest",
    "legs": "legs",
    "events": "events",
}


def test_the_companion_writes_every_table_of_the_schema(tmp_path):
    log = CompanionLog(tmp_path)
    log.close()
    for name, columns in TABLES.items():
        with open(tmp_path / f"{name}.csv", newline="") as f:
            assert tuple(next(csv.reader(f))) == columns, f"{name}.csv header"


def _keys_read(path: Path) -> list[tuple[str, str, int]]:
    """(table, column, line) for every ``frames["col"]``-style read of a companion table."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if (
            isinstance(node, ast.Subscript)
            and isinstance(node.value, ast.Name)
            and node.value.id in TABLE_OF_NAME
            and isinstance(node.slice, ast.Constant)
            and isinstance(node.slice.value, str)
        ):
            out.append((TABLE_OF_NAME[node.value.id], node.slice.value, node.lineno))
    return out


@pytest.mark.parametrize("module", READERS)
def test_every_column_the_flight_tools_read_is_in_the_schema(module):
    """A column renamed on one side only fails here, not as a KeyError in a campaign."""
    reads = _keys_read(ROOT / module)
    assert reads, f"{module}: no table reads found (did the names change?)"
    unknown = [f"{module}:{line}: {t}[{c!r}]" for t, c, line in reads if c not in TABLES[t]]
    assert unknown == []


def test_tables_are_read_by_their_schema_name(tmp_path):
    (tmp_path / "frames.csv").write_text("seq,t_s,phase\n1,0.5,2\n2,0.6,\n")
    frames = read_log_table(tmp_path, "frames")
    assert list(frames["t_s"]) == [0.5, 0.6]
    assert read_log_table(tmp_path, "tracks") == {}  # absent: nothing logged
    with pytest.raises(KeyError, match="no companion log table 'frame'"):
        read_log_table(tmp_path, "frame")
