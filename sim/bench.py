"""``visavoid-sim bench PART``: benchmarks of the simulator's parts.

Each part is a module with ``main(argv) -> int`` printing its figures.
"""

from __future__ import annotations

import sys

from sim.cli import dispatch

PARTS = {
    "vehicle": ("sim.bench_vehicle", "closed-loop physics + controller steps per second"),
    "render": ("sim.bench_render", "render and encode ms per frame"),
    "shim": ("sim.bench_shim", "shim overhead per step and MAVLink round trip"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``bench PART ...``; returns the exit code."""
    return dispatch("visavoid-sim bench", PARTS, sys.argv[1:] if argv is None else argv)
