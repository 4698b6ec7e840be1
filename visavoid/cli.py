"""``visavoid``: one console script, one subcommand per job.

Each subcommand lives in its own module with a ``main(argv) -> int``; this file only
dispatches (:func:`mavlink_bridge.cli.dispatch`), so the import cost of one job is not
paid by another.
"""

from __future__ import annotations

import sys

from mavlink_bridge.cli import dispatch

COMMANDS = {
    "run": (
        "visavoid.companion.run",
        "the companion process: camera + MAVLink -> avoidance setpoints",
    ),
    "detect": (
        "visavoid.vision.detect_cli",
        "detect red spheres in images; one JSON line per image",
    ),
    "paper-kinematic": ("visavoid.kinematic", "the paper's flight in one process (point mass)"),
    "bench": ("visavoid.bench.cli", "benchmarks of the avoidance core"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``visavoid COMMAND ...``; returns the process exit code."""
    return dispatch("visavoid", COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
