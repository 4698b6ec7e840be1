"""Warm flight workers: interpreters and loaded modules kept across flights.

A cold campaign flight starts four interpreters (``fly``, the companion's ``--check``,
the simulator, the companion) and pays their imports (numpy, OpenCV, pymavlink,
JSBSim, matplotlib) every time. A warm worker keeps them:

- :class:`WarmWorker`: one resident ``python -m sim.flights.warm worker`` process that runs
  ``sim.flights.fly.main`` in-process, one flight at a time, its output to the flight's
  ``fly.out``;
- inside it, a :class:`Resident` per program (``python -m sim.flights.warm resident``): one for
  the simulator (``sim.flights.fly_serve``), one for the companion (``visavoid.cli``). A
  resident runs that program's ``main(argv)`` in-process for each request, its fd 1/2
  pointed at the flight's ``serve.out`` / ``companion.out``, and answers with the exit
  code and the CPU seconds it used. ``fly`` talks to it through a Popen-like handle
  (:class:`ResidentRun`), so ``fly`` itself is unchanged.

Reset between flights: each flight calls the program's ``main`` afresh, which builds
everything anew (scenario, a fresh FGFDMExec per flight as DESIGN.md requires, shim,
links on new ports, camera and its noise generator from the seed; the companion's
mission, detector, avoider, log); only imported modules and their pure caches stay.
The signal handlers a ``main`` installs stay behind it; a stray SIGTERM between flights
lands on a finished flight's stop flag. A resident that dies (or is killed to stop a
flight) is started again for the next flight. ``[faults] companion_kill_at_s`` kills the
companion's resident (the pid ``fly`` hands the simulator is the resident's), and
``fly``'s restart starts it again within the flight, as a cold flight starts a new
companion; the killed run is charged the CPU its resident used after its last reply.

Resident processes die with their worker, the worker with its executor (sim.flights.procs);
each is a session of its own, so a signal to the campaign's process group (a terminal's
Ctrl-C) does not reach them.
The resident runs any program by module name, as ``python -m`` would; sim imports no
visavoid module itself.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

from sim.flights.procs import die_with_parent

#: how long a resident may take to start (import its program) before a request fails
START_TIMEOUT_S = 60.0
#: how long a resident whose reply pipe closed may take to end (wall s)
EXIT_TIMEOUT_S = 5.0


@contextlib.contextmanager
def _output_to(path: str):
    """Point fd 1 and 2 (and sys.stdout/err) at ``path`` (appended) for the block."""
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = os.dup(1), os.dup(2)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for s in saved:
            os.close(s)


def _run_main(module: str, argv: list[str]) -> int:
    try:
        rc = importlib.import_module(module).main(argv)
    except SystemExit as e:  # argparse errors and the like
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
        rc = 1
    return int(rc or 0)


def _serve(reply_fd: int, handle) -> None:
    """The request loop of a resident or worker: one JSON line in on stdin, one out on
    ``reply_fd``, until stdin closes."""
    for line in sys.stdin:
        req = json.loads(line)
        cpu0 = time.process_time()
        with _output_to(req["out"]):
            rc = handle(req)
        # cpu_total_s: this process's CPU so far, from which a run killed before it could
        # reply is charged (Resident.cpu_since_reply_s)
        rep = {"rc": rc, "cpu_s": time.process_time() - cpu0, "cpu_total_s": time.process_time()}
        if isinstance(rc, dict):  # a worker's flight: its own CPU and its programs'
            rep = {
                **rc,
                "cpu_s": rep["cpu_s"] + rc.get("cpu_s", 0.0),
                "cpu_total_s": rep["cpu_total_s"],
            }
        os.write(reply_fd, (json.dumps(rep) + "\n").encode())


class Resident:
    """A resident interpreter for one program (module doc): started lazily, restarted
    after it died. Not thread-safe: one flight at a time."""

    def __init__(self, module: str, mode: tuple[str, ...] | None = None):
        self.module = module
        self.mode = mode or ("resident", module)
        self.proc: subprocess.Popen | None = None
        self.reply_r = -1
        self._buf = b""
        #: the process's CPU s at its last reply, and in all once it died (reaped here)
        self.cpu_at_reply_s = 0.0
        self.cpu_at_death_s: float | None = None

    def alive(self) -> bool:
        """Whether the process runs (a dead one is reaped here, for its CPU)."""
        if self.proc is None:
            return False
        if self.proc.returncode is None:
            try:
                pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: no CPU figure
                return self.proc.poll() is None
            if not pid:
                return True
            self._reaped(status, usage)
        return False

    def _reaped(self, status: int, usage) -> None:
        assert self.proc is not None
        self.proc.returncode = os.waitstatus_to_exitcode(status)  # Popen must not reap it
        self.cpu_at_death_s = usage.ru_utime + usage.ru_stime

    def kill(self) -> None:
        """SIGKILL the process and reap it (for its CPU)."""
        if self.alive():
            assert self.proc is not None
            self.proc.kill()
            _, status, usage = os.wait4(self.proc.pid, 0)  # SIGKILL: it ends at once
            self._reaped(status, usage)

    def cpu_since_reply_s(self) -> float:
        """CPU s the dead process used after its last reply: that of the run it was
        killed in (with its imports, if it had not answered any request yet)."""
        if self.cpu_at_death_s is None:
            return 0.0
        return max(0.0, self.cpu_at_death_s - self.cpu_at_reply_s)

    def _start(self, env: dict) -> None:
        r, w = os.pipe()
        cmd = [sys.executable, "-m", "sim.flights.warm", *self.mode, str(w), str(os.getpid())]
        # a session of its own, as a cold flight's fly has: a terminal's Ctrl-C (sent to
        # its foreground process group) reaches the campaign only, which stops the flight
        # as interrupted; here it would end the flight's main as a failed flight
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            pass_fds=(w,), env=env, preexec_fn=die_with_parent, start_new_session=True,
        )  # fmt: skip
        os.close(w)
        self.reply_r = r
        self._buf = b""
        self.cpu_at_reply_s, self.cpu_at_death_s = 0.0, None

    def submit(self, argv: list[str], out_path: str, env: dict) -> ResidentRun:
        """Run ``module.main(argv)`` in the resident, output appended to ``out_path``."""
        if not self.alive():
            self.close()
            self._start(env)
        assert self.proc is not None and self.proc.stdin is not None
        req = {"argv": argv, "out": out_path}
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        self.proc.stdin.flush()
        return ResidentRun(self)

    def read_reply(self, timeout_s: float | None) -> dict | None:
        """The next reply, waiting up to ``timeout_s`` (None: forever); None if none came
        in time or the process died (then ``{"rc": -signal}``-like: see ResidentRun)."""
        if self.reply_r < 0:
            return None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            wait_s = 0.2 if left is None else min(left, 0.2)
            ready, _, _ = select.select([self.reply_r], [], [], wait_s)
            if ready:
                chunk = os.read(self.reply_r, 65536)
                if not chunk:  # the resident died: it is gone (reaped) within moments
                    end = time.monotonic() + EXIT_TIMEOUT_S
                    while self.alive() and time.monotonic() < end:
                        time.sleep(0.005)
                    return None
                self._buf += chunk
                continue
            if not self.alive():
                return None
            if deadline is not None and time.monotonic() >= deadline:
                return None
        line, self._buf = self._buf.split(b"\n", 1)
        rep = json.loads(line)
        self.cpu_at_reply_s = float(rep.get("cpu_total_s", self.cpu_at_reply_s))
        return rep

    def close(self) -> None:
        """Stop the process (closing its stdin ends its loop; killed if it lingers)."""
        if self.proc is not None:
            if self.proc.stdin is not None:
                with contextlib.suppress(OSError):
                    self.proc.stdin.close()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None
        if self.reply_r >= 0:
            os.close(self.reply_r)
            self.reply_r = -1


class ResidentRun:
    """A program's run inside a :class:`Resident`, as ``fly`` sees a Popen: pid, poll,
    wait, send_signal, kill, returncode; ``cpu_s`` once it ended (a run whose resident
    was killed: the CPU the resident used after its last reply)."""

    def __init__(self, resident: Resident):
        self.resident = resident
        self.returncode: int | None = None
        self.cpu_s = 0.0
        self.cpu_parts_s: dict[str, float] = {}
        self.module = resident.module

    def _take(self, timeout_s: float | None) -> None:
        if self.returncode is not None:
            return
        rep = self.resident.read_reply(timeout_s)
        if rep is not None:
            self.returncode, self.cpu_s = int(rep["rc"]), float(rep.get("cpu_s", 0.0))
            self.cpu_parts_s = rep.get("cpu_parts_s", {})
        elif not self.resident.alive():
            rc = self.resident.proc.returncode if self.resident.proc is not None else -9
            self.returncode = rc if rc is not None and rc < 0 else -signal.SIGKILL
            self.cpu_s = self.resident.cpu_since_reply_s()

    @property
    def pid(self) -> int:
        """The resident's pid: a signal to it reaches the run (SIGKILL ends the resident,
        as it would a cold program; :meth:`Resident.submit` starts it again); -1 if none."""
        return self.resident.proc.pid if self.resident.proc is not None else -1

    def poll(self) -> int | None:
        """The exit code if the run ended, else None (does not wait)."""
        self._take(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the end (``subprocess.TimeoutExpired`` after ``timeout`` s)."""
        self._take(timeout)
        if self.returncode is None:
            raise subprocess.TimeoutExpired("resident", timeout or 0.0)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        """Signal the run (its program's handlers stop it); nothing if it ended."""
        if self.poll() is None and self.resident.proc is not None:
            self.resident.proc.send_signal(sig)

    def kill(self) -> None:
        """Kill the resident (it is started again for the next flight)."""
        if self.returncode is None:
            self.resident.kill()
            self._take(0.0)  # a reply that came before the kill, else the kill's end
        if self.returncode is None:  # no resident at all
            self.returncode = -signal.SIGKILL


class ResidentPair:
    """The two programs of a flight kept resident, as ``sim.flights.fly.main``'s ``spawn`` and
    ``check``; ``cpu_s()``: what the runs of the current flight used."""

    def __init__(self):
        self.residents: dict[str, Resident] = {}
        self.runs: list[ResidentRun] = []

    def _resident(self, cmd: list[str]) -> tuple[Resident, list[str]]:
        if len(cmd) < 3 or cmd[1] != "-m":
            raise ValueError(f"sim.flights.warm: cannot keep {cmd[:3]} resident (not python -m)")
        module = cmd[2]
        if module not in self.residents:
            self.residents[module] = Resident(module)
        return self.residents[module], cmd[3:]

    def spawn(self, cmd: list[str], out, env: dict) -> ResidentRun:
        """``sim.flights.fly``'s spawn: the program of ``cmd`` in its resident, output to
        ``out``."""
        res, argv = self._resident(cmd)
        run = res.submit(argv, out.name, env)
        self.runs.append(run)
        return run

    def cpu_by_program(self) -> dict[str, float]:
        """CPU s of the current flight's runs by program (module name)."""
        out: dict[str, float] = {}
        for r in self.runs:
            name = r.module
            out[name] = out.get(name, 0.0) + r.cpu_s
        return out

    def check(self, cmd: list[str]) -> tuple[int, str]:
        """``sim.flights.fly``'s check, in the companion's resident."""
        res, argv = self._resident(cmd)
        path = Path(os.environ.get("TMPDIR", "/tmp")) / f"visavoid-check-{os.getpid()}.out"
        path.write_text("")
        run = res.submit(argv, str(path), dict(os.environ))
        self.runs.append(run)
        rc = run.wait(START_TIMEOUT_S)
        text = path.read_text()
        path.unlink(missing_ok=True)
        return rc, text

    def cpu_s(self) -> float:
        """CPU s of the runs since the last :meth:`reset_cpu`."""
        return sum(r.cpu_s for r in self.runs)

    def reset_cpu(self) -> None:
        """Forget the runs (a new flight)."""
        self.runs = []

    def close(self) -> None:
        """Stop every resident."""
        for r in self.residents.values():
            r.close()


class WarmWorker:
    """A resident ``sim.flights.fly`` runner (module doc) for one thread of an executor: flies
    one flight at a time, keeping its interpreters between flights."""

    def __init__(self):
        self.res = Resident("sim.flights.fly", mode=("worker",))
        self.lock = threading.Lock()

    def start(self, argv: list[str], fly_out: str) -> ResidentRun:
        """Start ``visavoid-sim fly ARGV`` (output to ``fly_out``) -> its run handle
        (``returncode``, ``cpu_s``: of fly and both its programs; ``kill()``)."""
        if not self.res.alive():
            self.res.close()
            self.res._start(dict(os.environ, PYTHONUNBUFFERED="1"))
        assert self.res.proc is not None and self.res.proc.stdin is not None
        self.res.proc.stdin.write((json.dumps({"argv": argv, "out": fly_out}) + "\n").encode())
        self.res.proc.stdin.flush()
        return ResidentRun(self.res)

    @property
    def pid(self) -> int:
        """The worker process's pid (-1 before it starts)."""
        return self.res.proc.pid if self.res.proc is not None else -1

    def close(self) -> None:
        """Stop the worker and its residents."""
        self.res.close()


_local = threading.local()


def thread_worker() -> WarmWorker:
    """This thread's warm worker (started on first use, kept for the thread's life)."""
    w = getattr(_local, "worker", None)
    if w is None:
        w = _local.worker = WarmWorker()
    return w


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.flights.warm resident MODULE REPLY_FD PARENT_PID`` or ``... worker
    REPLY_FD PARENT_PID`` (both started by this module, not by hand)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    die_with_parent()
    if os.getppid() != int(argv[-1]):
        return 1
    reply_fd = int(argv[-2])
    if argv[0] == "resident":
        module = argv[1]
        importlib.import_module(module)  # the imports are what stays warm

        def handle(req: dict) -> int:
            return _run_main(module, req["argv"])

        _serve(reply_fd, handle)
        return 0
    if argv[0] == "worker":
        from sim.flights import fly

        pair = ResidentPair()

        def handle_fly(req: dict) -> dict:
            pair.reset_cpu()
            cpu0 = time.process_time()
            rc = _run_main_fly(fly, req["argv"], pair)
            for run in pair.runs:  # a fly that failed half-way: no run may outlive it,
                if run.poll() is None:  # or its reply would answer the next flight
                    run.kill()
            parts = {"sim.flights.fly": time.process_time() - cpu0, **pair.cpu_by_program()}
            return {"rc": rc, "cpu_s": pair.cpu_s(), "cpu_parts_s": parts}

        try:
            _serve(reply_fd, handle_fly)
        finally:
            pair.close()
        return 0
    print(f"sim.flights.warm: unknown mode {argv[0]!r}", file=sys.stderr)
    return 2


def _run_main_fly(fly, argv: list[str], pair: ResidentPair) -> int:
    try:
        return int(fly.main(argv, spawn=pair.spawn, check=pair.check) or 0)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1
    except BaseException:
        traceback.print_exc()
        return 1


if __name__ == "__main__":
    sys.exit(main())
