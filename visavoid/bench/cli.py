"""``visavoid bench PART``: benchmarks of the avoidance stack's parts.

Each part is a module with ``main(argv) -> int`` printing its figures.
"""

from __future__ import annotations

import sys

from mavlink_bridge.cli import dispatch

PARTS = {
    "avoider": ("visavoid.bench.avoider", "Avoider.step with 0, 2, 10 tracks: us per call"),
    "detect": ("visavoid.bench.detect", "decode and detect ms per frame"),
    "capture": ("visavoid.bench.capture", "how late a live camera's frame reaches the loop"),
    "estimators": (
        "visavoid.bench.estimators",
        "EKF vs filterpy's UKF per track: NEES, separation, us per frame",
    ),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``bench PART ...``; returns the exit code."""
    return dispatch("visavoid bench", PARTS, sys.argv[1:] if argv is None else argv)
