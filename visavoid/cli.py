"""``visavoid``: one console script, one subcommand per job.

Each subcommand lives in its own module with a ``main(argv) -> int``; this file
only dispatches, so the import cost of one job is not paid by another.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "run": ("visavoid.companion", "the companion process: camera + MAVLink -> avoidance setpoints"),
    "detect": ("visavoid.detect_cli", "detect red spheres in images; one JSON line per image"),
    "paper-kinematic": ("visavoid.kinematic", "the paper's flight in one process (point mass)"),
    "bench": ("visavoid.bench", "benchmarks of the avoidance core"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``visavoid COMMAND ...``; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: visavoid COMMAND [args]\n\ncommands:")
        for name, (_, helptext) in COMMANDS.items():
            print(f"  {name:8s} {helptext}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
