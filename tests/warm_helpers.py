"""A program for a warm resident (sim/flights/warm.py) in the tests: ``main(["burn", S])``
uses S CPU seconds, prints ``burnt`` and keeps burning until it is killed;
``main(["quick"])`` returns at once."""

from __future__ import annotations

import time


def main(argv: list[str]) -> int:
    """``quick`` -> 0 at once; ``burn S`` -> S CPU s, the line ``burnt``, then forever."""
    if argv[0] == "quick":
        return 0
    cpu0 = time.process_time()
    said = False
    while True:  # ends when the resident is killed
        if not said and time.process_time() - cpu0 >= float(argv[1]):
            print("burnt", flush=True)
            said = True
