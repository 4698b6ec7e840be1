"""Child processes that die with their parent (Linux ``PR_SET_PDEATHSIG``).

A campaign flight is a tree of processes: the executor's ``fly``, and under it the
simulator and the companion. If a worker is killed (SIGKILL, OOM, a lost node), its
flight's processes must not fly on as orphans writing into the run directory the retry
uses. Each child of the tree therefore asks the kernel for SIGKILL when its parent dies.

    python -m sim.flights.procs PARENT_PID visavoid-sim-args...   # the executor's fly

On systems without ``prctl`` these are no-ops (the flight then relies on its own
timeouts).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Ask for SIGKILL when the parent process (strictly: the thread that forked us)
    ends; a no-op where the call is not available. Safe as a ``preexec_fn``."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.flights.procs PARENT_PID ARGS...``: die with PARENT_PID, then run
    ``visavoid-sim ARGS...`` in this process; exit 1 at once if the parent is gone."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parent = int(argv[0])
    die_with_parent()
    if os.getppid() != parent:  # the parent died before the request took hold
        return 1
    from sim.cli import main as sim_main

    return sim_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
