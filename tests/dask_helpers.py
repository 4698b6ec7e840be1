"""A real dask.distributed cluster on 127.0.0.1 for the campaign tests: a ``dask
scheduler`` process and ``dask worker`` processes (no nanny, so a killed worker stays
dead until the test starts another), started and stopped by the test."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

DASK = Path(sys.executable).with_name("dask")
START_TIMEOUT_S = 60.0


def _wait_for(cond, what: str, timeout_s: float = START_TIMEOUT_S, proc=None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what}: the process exited with {proc.returncode}")
        time.sleep(0.1)
    raise TimeoutError(f"{what}: not within {timeout_s:g} s")


class LoopbackCluster:
    """``dask scheduler`` + ``dask worker`` processes on 127.0.0.1 (module doc); logs
    and the scheduler file in ``tmp``. Use as a context manager; stops everything."""

    def __init__(self, tmp: Path, nthreads: int = 1):
        self.tmp = Path(tmp)
        self.nthreads = nthreads
        self.sched_file = self.tmp / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.worker: subprocess.Popen | None = None
        self.address = ""
        self._workers_started = 0

    def __enter__(self) -> LoopbackCluster:
        log = open(self.tmp / "scheduler.log", "w")
        p = subprocess.Popen(
            [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(self.sched_file)],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        log.close()
        self.procs.append(p)
        _wait_for(self.sched_file.exists, "dask scheduler", proc=p)
        _wait_for(lambda: self._read_address() != "", "scheduler file", proc=p)
        self.address = self._read_address()
        self.start_worker()
        return self

    def _read_address(self) -> str:
        try:
            return json.loads(self.sched_file.read_text()).get("address", "")
        except ValueError:
            return ""

    def start_worker(self) -> subprocess.Popen:
        """Start one more worker and wait until it has registered with the scheduler."""
        self._workers_started += 1
        path = self.tmp / f"worker{self._workers_started}.log"
        log = open(path, "w")
        p = subprocess.Popen(
            [str(DASK), "worker", "--scheduler-file", str(self.sched_file), "--no-nanny",
             "--nthreads", str(self.nthreads), "--host", "127.0.0.1",
             "--dashboard-address", "127.0.0.1:0"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        log.close()
        self.procs.append(p)
        self.worker = p
        _wait_for(lambda: "Registered to" in path.read_text(), "dask worker", proc=p)
        return p

    def kill_worker(self) -> None:
        """SIGKILL the newest worker (as a machine lost) and reap it."""
        assert self.worker is not None
        self.worker.send_signal(signal.SIGKILL)
        self.worker.wait(30)

    def kill_scheduler(self) -> None:
        """SIGKILL the scheduler (as its machine lost) and reap it; workers live on."""
        self.procs[0].send_signal(signal.SIGKILL)
        self.procs[0].wait(30)

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
