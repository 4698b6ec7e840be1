"""``visavoid-sim bench PART``: benchmarks of the simulator's parts.

Each part is a module with ``main(argv) -> int`` printing its figures.
"""

from __future__ import annotations

import sys

from mavlink_bridge.cli import dispatch

PARTS = {
    "vehicle": ("sim.bench.vehicle", "closed-loop physics + controller steps per second"),
    "render": ("sim.bench.render", "render and encode ms per frame"),
    "shim": ("sim.bench.shim", "shim overhead per step and MAVLink round trip"),
    "companion": (
        "sim.bench.companion",
        "a lockstep flight: frame received -> setpoint sent latency, real-time factor",
    ),
    "campaign": ("sim.bench.campaign", "campaign throughput: flights/min, CPU-s a flight"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``bench PART ...``; returns the exit code."""
    return dispatch("visavoid-sim bench", PARTS, sys.argv[1:] if argv is None else argv)
