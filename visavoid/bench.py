"""``visavoid bench PART``: benchmarks of the avoidance stack's parts.

Each part is a module with ``main(argv) -> int`` printing its figures.
"""

from __future__ import annotations

import importlib
import sys

PARTS = {
    "avoider": ("visavoid.bench_avoider", "Avoider.step with 0, 2, 10 tracks: us per call"),
    "detect": ("visavoid.bench_detect", "decode and detect ms per frame"),
    "companion": ("visavoid.bench_companion", "frame received -> setpoint sent latency"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``bench PART ...``; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in PARTS:
        print("usage: bench PART [args]\n\nparts:")
        for name, (_, helptext) in PARTS.items():
            print(f"  {name:10s} {helptext}")
        return 2
    return int(importlib.import_module(PARTS[argv[0]][0]).main(argv[1:]) or 0)
