"""The subcommand dispatcher of both console scripts (``visavoid``, ``visavoid-sim``) and
their ``bench`` groups.

Each subcommand lives in its own module with a ``main(argv) -> int``; the script only
dispatches, so the import cost of one job is not paid by another.
"""

from __future__ import annotations

import importlib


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


__all__ = ["dispatch"]
