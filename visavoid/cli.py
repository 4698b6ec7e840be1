"""``visavoid``: one console script, one subcommand per job.

Each subcommand lives in its own module with a ``main(argv) -> int``; this file
only dispatches, so the import cost of one job is not paid by another.
"""

from __future__ import annotations

import importlib
import sys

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


def dispatch(prog: str, table: dict[str, tuple[str, str]], argv: list[str]) -> int:
    """Run ``table[argv[0]]``'s module ``main(argv[1:])``; print the table on no/unknown name.

    table: name -> (module path, one-line help). Returns the exit code (2 for a bad name).
    """
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in table:
        print(f"usage: {prog} NAME [args]\n")
        for name, (_, helptext) in table.items():
            print(f"  {name:16s} {helptext}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return int(importlib.import_module(table[argv[0]][0]).main(argv[1:]) or 0)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``visavoid COMMAND ...``; returns the process exit code."""
    return dispatch("visavoid", COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
