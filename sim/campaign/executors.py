"""Where a campaign's flights run: one flight is one task, :func:`fly_flight`.

:func:`fly_flight` runs on a worker (a thread of this process, or a dask.distributed
worker on another machine): it flies ``visavoid-sim fly`` as a subprocess there (the
simulator and the companion talk over that machine's loopback, exactly as a single
``fly``) and returns the flight's outcome, a JSON-ready dict (verdict, failed criteria,
metrics, host, attempt, wall and CPU seconds). The run directory is written by the
worker, so it must be on storage the worker reaches (``--out``).

Each run directory keeps the flight's own ledger (:class:`FlightLedger`), so that a
campaign can be resumed after any interruption without losing or repeating a flight:

- ``attempts.jsonl``: one line per event of an attempt (start, died, interrupted,
  finish) with its host and process id;
- ``lease.json``: the attempt flying now (host, pid of its ``fly``, refreshed every
  ``LEASE_REFRESH_S``); a second task for the same flight waits while it is alive;
- ``result.json``: the outcome, written atomically once the flight is over. A flight
  with a result is never flown again: :func:`fly_flight` returns the result.

A flight whose worker died (its ``fly`` killed by a signal, or its attempt started and
never finished nor was interrupted) is retried once; after ``MAX_ATTEMPTS`` dead
attempts it is reported as an infrastructure failure (``infrastructure_failure``),
not as a failed flight. An attempt interrupted by the campaign itself (Ctrl-C) does not
count.

Executors (:class:`LocalExecutor`, :class:`DaskExecutor`) take the flights and yield
their outcomes as they complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

#: dead attempts (worker died) after which a flight is an infrastructure failure
MAX_ATTEMPTS = 2
#: how often a flying attempt refreshes its lease, and when a lease of another host
#: counts as dead without news (wall s)
LEASE_REFRESH_S = 2.0
LEASE_STALE_S = 30.0
#: how often a task looks at its fly process (wall s)
POLL_S = 0.1
#: SIGTERM to a cancelled fly, then SIGKILL after this long (wall s)
TERMINATE_GRACE_S = 10.0
#: how long a stopped campaign waits for its LocalCluster's flights to record their
#: interruption: a cancelled fly's SIGTERM grace, its SIGKILL and the record (wall s)
INTERRUPT_WAIT_S = TERMINATE_GRACE_S + 2.0
#: connecting to a --scheduler (wall s)
CONNECT_TIMEOUT_S = 30.0


class OutNotWritableError(OSError):
    """A worker cannot create or write the campaign's run directories."""


class SchedulerLostError(RuntimeError):
    """The connection to the Dask scheduler broke during a campaign."""


@dataclass(frozen=True)
class FlightSpec:
    """One flight of a campaign. key: unique in the campaign ("scenario seed S" plus
    any other factor's value); source: the scenario as given (name or path, resolvable
    on the worker); name: its scenario name; seed; factors: (factor, value) pairs of the
    sweep in order (scenario first, seed last); run_dir: absolute path; fly_args:
    further ``visavoid-sim fly`` arguments."""

    key: str
    source: str
    name: str
    seed: int
    factors: tuple[tuple[str, str], ...]
    run_dir: str
    fly_args: tuple[str, ...] = ()
    #: fly in this thread's warm worker (sim/flights/warm.py) instead of fresh processes
    warm: bool = False

    def to_json(self) -> dict:
        """A JSON-ready dict (lists for tuples)."""
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> FlightSpec:
        """The inverse of :meth:`to_json`."""
        return cls(
            key=d["key"],
            source=d["source"],
            name=d["name"],
            seed=int(d["seed"]),
            factors=tuple((str(a), str(b)) for a, b in d["factors"]),
            run_dir=d["run_dir"],
            fly_args=tuple(d.get("fly_args", ())),
            warm=bool(d.get("warm", False)),
        )


def _host() -> str:
    return socket.gethostname()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def strict_json(x):
    """NaN/inf -> None, recursively through dicts, lists and tuples: strict JSON (the
    flight ledger's result.json and the campaign's campaign.json)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [strict_json(v) for v in x]
    return x


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class FlightLedger:
    """The attempts, lease and result of one flight, in its run directory (module doc)."""

    def __init__(self, run_dir: Path):
        self.dir = Path(run_dir)
        self.attempts_path = self.dir / "attempts.jsonl"
        self.lease_path = self.dir / "lease.json"
        self.result_path = self.dir / "result.json"

    def clear_outputs(self) -> None:
        """Remove everything in the run directory but the ledger (attempts.jsonl,
        lease.json): a killed attempt's files (its metrics, its restart request, its
        track checkpoint, ...) must neither count for nor act on the next one."""
        keep = {self.attempts_path.name, self.lease_path.name}
        for p in self.dir.iterdir():
            if p.name in keep:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)

    def events(self) -> list[dict]:
        """Every event recorded, oldest first (a torn last line is skipped)."""
        try:
            lines = self.attempts_path.read_text().splitlines()
        except FileNotFoundError:
            return []
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
        return out

    def event(self, kind: str, attempt: int, **extra) -> None:
        """Append one event of attempt ``attempt`` (with this host, pid and wall time)."""
        rec = {"event": kind, "attempt": attempt, "host": _host(), "pid": os.getpid()}
        rec.update(extra, t_unix_s=round(time.time(), 3))
        with open(self.attempts_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def started(self) -> int:
        """How many attempts have started."""
        return sum(e.get("event") == "start" for e in self.events())

    def dead_attempts(self) -> list[dict]:
        """The start events of attempts that neither finished nor were interrupted."""
        ev = self.events()
        ended = {e["attempt"] for e in ev if e.get("event") in ("finish", "interrupted")}
        return [e for e in ev if e.get("event") == "start" and e["attempt"] not in ended]

    def result(self) -> dict | None:
        """The flight's recorded outcome, or None."""
        try:
            return json.loads(self.result_path.read_text())
        except (FileNotFoundError, ValueError):
            return None

    def write_result(self, outcome: dict) -> None:
        """Record the outcome (atomically) and drop the lease."""
        _write_atomic(self.result_path, json.dumps(strict_json(outcome), indent=1))
        self.lease_path.unlink(missing_ok=True)

    def lease(self, attempt: int, pid: int) -> None:
        """Claim (or refresh) the flight for ``attempt`` flown by process ``pid``."""
        rec = {"attempt": attempt, "host": _host(), "pid": pid, "t_unix_s": time.time()}
        _write_atomic(self.lease_path, json.dumps(rec))

    def lease_alive(self) -> bool:
        """Whether another attempt holds a live lease: its fly still runs on this host,
        or, on another host, it refreshed the lease less than LEASE_STALE_S ago."""
        try:
            rec = json.loads(self.lease_path.read_text())
        except (FileNotFoundError, ValueError):
            return False
        if rec.get("host") == _host():
            return _pid_alive(int(rec.get("pid", -1)))
        return time.time() - float(rec.get("t_unix_s", 0.0)) < LEASE_STALE_S


def infrastructure_failure(spec: FlightSpec, why: str, attempts: list[dict]) -> dict:
    """The outcome of a flight that could not be flown for reasons of the machinery
    (its worker died ``MAX_ATTEMPTS`` times, ...): not a criteria failure."""
    hosts = sorted({str(a.get("host")) for a in attempts}) or [_host()]
    return {
        "key": spec.key,
        "scenario": spec.name,
        "source": spec.source,
        "seed": spec.seed,
        "factors": dict(spec.factors),
        "passed": False,
        "failed": [f"infrastructure: {why}"],
        "metrics": {},
        "run_dir": spec.run_dir,
        "wall_s": math.nan,
        "cpu_s": math.nan,
        "host": ",".join(hosts),
        "attempt": len(attempts),
        "infrastructure_failure": True,
        "returncode": None,
    }


def fly_flight(spec: FlightSpec, cancel: threading.Event | None = None) -> dict | None:
    """Fly one campaign flight on this machine -> its outcome (module doc), or None if
    ``cancel`` was set while it flew (the attempt is recorded as interrupted). A flight
    that already has a result is not flown again: the result is returned. Raises
    :class:`OutNotWritableError` if the run directory cannot be written here."""
    run = Path(spec.run_dir)
    try:
        run.mkdir(parents=True, exist_ok=True)
        probe = run / f".probe.{_host()}.{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OutNotWritableError(
            f"worker on {_host()} cannot write the run directory {run}: {e} "
            "(--out must be on storage every worker can write, at the same path)"
        ) from None
    ledger = FlightLedger(run)
    while True:
        done = ledger.result()
        if done is not None and done.get("key") == spec.key:
            return done
        if not ledger.lease_alive():
            break
        if cancel is not None and cancel.is_set():
            return None
        time.sleep(POLL_S * 5)  # another task flies it now: wait for its result
    while True:
        dead = ledger.dead_attempts()
        if len(dead) >= MAX_ATTEMPTS:
            out = infrastructure_failure(spec, f"the worker died during {len(dead)} attempts", dead)
            ledger.write_result(out)
            return out
        outcome = _fly_attempt(spec, ledger, ledger.started() + 1, cancel)
        if outcome is None or outcome == "died":
            if outcome is None:
                return None
            continue
        ledger.write_result(outcome)
        ledger.event("finish", outcome["attempt"], passed=outcome["passed"])
        return outcome


def _fly_attempt(
    spec: FlightSpec, ledger: FlightLedger, attempt: int, cancel: threading.Event | None
) -> dict | str | None:
    """One attempt: ``fly`` as a subprocess (its own session, dying with this process)
    -> the outcome, "died" if it was killed by a signal, None if cancelled."""
    run = Path(spec.run_dir)
    ledger.clear_outputs()  # nothing of an earlier attempt counts or acts on this one
    ledger.event("start", attempt)
    cmd = [sys.executable, "-m", "sim.flights.procs", str(os.getpid()), "fly", spec.source]
    cmd += ["--out", str(run), "--seed", str(spec.seed), *spec.fly_args]
    if spec.warm:
        return _fly_attempt_warm(spec, ledger, attempt, cancel)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    with open(run / "fly.out", "w") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        ledger.lease(attempt, proc.pid)
        next_lease = t0 + LEASE_REFRESH_S
        cancelled_at: float | None = None
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            now = time.monotonic()
            if cancel is not None and cancel.is_set() and cancelled_at is None:
                cancelled_at = now
                os.kill(proc.pid, signal.SIGTERM)
            if cancelled_at is not None and now - cancelled_at > TERMINATE_GRACE_S:
                os.kill(proc.pid, signal.SIGKILL)
            if now >= next_lease:
                ledger.lease(attempt, proc.pid)
                next_lease = now + LEASE_REFRESH_S
            time.sleep(POLL_S)
        rc = os.waitstatus_to_exitcode(status)
        proc.returncode = rc  # reaped here (wait4 gives its CPU); Popen must not reap it
    cpu = usage.ru_utime + usage.ru_stime  # fly and the simulator and companion it waited for
    return _attempt_outcome(
        spec, ledger, attempt, rc, time.monotonic() - t0, cpu, cancelled_at is not None
    )


def _fly_attempt_warm(
    spec: FlightSpec, ledger: FlightLedger, attempt: int, cancel: threading.Event | None
) -> dict | str | None:
    """One attempt in this thread's warm worker (sim/flights/warm.py); as :func:`_fly_attempt`."""
    from sim.flights.warm import thread_worker

    run_dir = Path(spec.run_dir)
    (run_dir / "fly.out").write_text("")
    worker = thread_worker()
    t0 = time.monotonic()
    argv = [spec.source, "--out", str(run_dir), "--seed", str(spec.seed), *spec.fly_args]
    run = worker.start(argv, str(run_dir / "fly.out"))
    ledger.lease(attempt, worker.pid)
    next_lease = t0 + LEASE_REFRESH_S
    cancelled = False
    while run.poll() is None:
        if cancel is not None and cancel.is_set():
            cancelled = True
            run.kill()
            break
        if time.monotonic() >= next_lease:
            ledger.lease(attempt, worker.pid)
            next_lease = time.monotonic() + LEASE_REFRESH_S
        time.sleep(POLL_S)
    rc = run.returncode if run.returncode is not None else -signal.SIGKILL
    out = _attempt_outcome(spec, ledger, attempt, rc, time.monotonic() - t0, run.cpu_s, cancelled)
    if isinstance(out, dict):  # fly's own part and each program's (sim.flights.fly_serve, ...)
        out["cpu_parts_s"] = run.cpu_parts_s
    return out


def _attempt_outcome(
    spec: FlightSpec,
    ledger: FlightLedger,
    attempt: int,
    rc: int,
    wall: float,
    cpu: float,
    cancelled: bool,
) -> dict | str | None:
    """An attempt's end (exit code ``rc``) -> its outcome read from the run directory,
    "died" (killed by a signal), or None (cancelled); the ledger records which."""
    run = Path(spec.run_dir)
    if cancelled:
        ledger.event("interrupted", attempt)
        ledger.lease_path.unlink(missing_ok=True)
        return None
    if rc < 0:
        ledger.event("died", attempt, signal=-rc)
        return "died"
    base = {
        "key": spec.key,
        "scenario": spec.name,
        "source": spec.source,
        "seed": spec.seed,
        "factors": dict(spec.factors),
        "run_dir": spec.run_dir,
        "wall_s": wall,
        "cpu_s": cpu,
        "host": _host(),
        "attempt": attempt,
        "infrastructure_failure": False,
        "returncode": rc,
    }
    try:
        m = json.loads((run / "metrics.json").read_text())
    except (OSError, ValueError):
        lines = (run / "fly.out").read_text(errors="replace").strip().splitlines()
        why = (lines or [f"exit {rc}"])[-1]
        return {**base, "passed": False, "failed": [f"no metrics: {why}"], "metrics": {}}
    failed = [k for k, c in m.get("criteria", {}).items() if not c.get("ok")]
    passed = bool(m.get("passed")) and rc == 0
    if not passed and not failed:
        failed = [f"fly exit {rc}"]
    return {**base, "passed": passed, "failed": failed, "metrics": m}


def check_writable(out: str) -> str | None:
    """On a worker: None if this machine can create and remove a file in ``out`` (made
    if missing), else the reason."""
    try:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe.{_host()}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        return f"{type(e).__name__}: {e}"
    return None


class Executor(Protocol):
    """Runs flights; yields each flight's outcome (:func:`fly_flight`) as it completes."""

    name: str

    def run(self, specs: list[FlightSpec]) -> Iterator[dict]:
        """Fly ``specs``; outcomes in completion order."""

    def close(self) -> None:
        """Stop: cancel what has not finished (interrupted attempts), release resources."""


class LocalExecutor:
    """Flights on this machine, ``jobs`` at a time (threads, each waiting on its fly)."""

    name = "local"

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.cancel = threading.Event()
        self.pool = ThreadPoolExecutor(jobs)

    def describe(self) -> str:
        """One line: where the flights run."""
        return f"local, {self.jobs} at a time on {_host()}"

    @property
    def describe_text(self) -> str:
        """:meth:`describe`, as recorded in campaign.json."""
        return self.describe()

    def run(self, specs: list[FlightSpec]) -> Iterator[dict]:
        """Fly ``specs`` here; outcomes as they complete."""
        futs = [self.pool.submit(fly_flight, s, self.cancel) for s in specs]
        for f in as_completed(futs):
            out = f.result()
            if out is not None:
                yield out

    def close(self) -> None:
        """Interrupt the flights still flying (SIGTERM, recorded) and wait for them."""
        self.cancel.set()
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Flights as tasks on a dask.distributed cluster: the scheduler at ``scheduler``
    (``tcp://HOST:PORT``), or a LocalCluster of ``jobs`` one-thread workers when None.
    Every worker must reach and write ``out``: checked on connect.

    The LocalCluster is the campaign's own: a Ctrl-C or SIGTERM sent to the campaign's
    process group stops its workers' flights, not the workers, and :meth:`close` stops
    the flights still flying there as interrupted (a stopped campaign does not use up a
    flight's retry, as a dead worker does); sim/campaign/dask_worker.py. A cluster given
    by ``--scheduler`` is not the campaign's: its flights fly on and record their
    results. On any cluster a worker that closes (one that lost its scheduler does)
    gives its flights a grace to finish, then stops them as interrupted."""

    name = "dask"

    def __init__(self, scheduler: str | None, jobs: int, out: Path):
        import dask
        from distributed import Client, LocalCluster

        from sim.campaign.dask_worker import CampaignStopsItsFlights, FlightsStopWithTheirWorker

        self.cluster = None
        if scheduler:
            self.client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        else:
            # a worker's death is ours to retry (module doc): the scheduler gives up at once
            with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
                self.cluster = LocalCluster(
                    n_workers=jobs,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                )
            self.client = Client(self.cluster)
            self.client.register_plugin(CampaignStopsItsFlights())
        self.client.register_plugin(FlightsStopWithTheirWorker())
        self.scheduler = self.client.scheduler.address
        self.describe_text = f"dask {self.scheduler}"
        bad = {w: e for w, e in self.client.run(check_writable, str(out)).items() if e}
        if bad:
            lines = "; ".join(f"worker {w}: {e}" for w, e in sorted(bad.items()))
            self.close()
            raise OutNotWritableError(
                f"--out {out}: not writable by every worker ({lines}); the run "
                "directories are written by the workers, so --out must be on storage "
                "they all reach at the same path"
            )

    def describe(self) -> str:
        """One line: the scheduler and its workers."""
        workers = self.client.scheduler_info().get("workers", {})
        threads = sum(int(w.get("nthreads", 0)) for w in workers.values())
        kind = "LocalCluster" if self.cluster is not None else "scheduler"
        self.describe_text = (
            f"dask {kind} {self.scheduler}, {len(workers)} workers, {threads} threads"
        )
        return self.describe_text

    def run(self, specs: list[FlightSpec]) -> Iterator[dict]:
        """Submit every flight as one task; outcomes as they complete. A task whose
        worker died (KilledWorker) is submitted once more; after that the flight is an
        infrastructure failure. Raises SchedulerLostError if the scheduler is lost."""
        from distributed import CancelledError, KilledWorker, as_completed
        from distributed.comm.core import CommClosedError

        from sim.campaign.dask_worker import fly_flight_task

        def submit(spec: FlightSpec, n: int):
            key = f"flight-{spec.key.replace(' ', '_')}-{n}-{uuid.uuid4().hex[:8]}"
            return self.client.submit(fly_flight_task, spec, key=key, pure=False)

        pending = {}
        for s in specs:
            pending[submit(s, 1)] = (s, 1)
        ac = as_completed(list(pending))
        try:
            for f in ac:
                spec, n = pending.pop(f)
                try:
                    out = f.result()
                except KilledWorker as e:
                    # the ledger counts the attempts that died; a task killed before it
                    # began to fly counts only here (bounded: 2 x MAX_ATTEMPTS tasks)
                    ledger = FlightLedger(Path(spec.run_dir))
                    dead = ledger.dead_attempts()
                    if len(dead) < MAX_ATTEMPTS and n < 2 * MAX_ATTEMPTS:
                        nf = submit(spec, n + 1)
                        pending[nf] = (spec, n + 1)
                        ac.add(nf)
                        continue
                    out = infrastructure_failure(spec, f"the worker died ({e})", dead)
                    ledger.write_result(out)
                except (CancelledError, CommClosedError, OSError, TimeoutError) as e:
                    if isinstance(e, OutNotWritableError):
                        raise
                    raise SchedulerLostError(
                        f"lost the Dask scheduler {self.scheduler}: {type(e).__name__}: {e}"
                    ) from None
                if out is not None:
                    yield out
        finally:
            for f in pending:
                f.release()

    def close(self) -> None:
        """Disconnect; flights already running on a ``--scheduler``'s workers finish and
        record results, which --resume takes. On the campaign's own LocalCluster the
        flights still flying are stopped as interrupted first, then it is stopped."""
        try:
            if self.cluster is not None:
                self._interrupt_flights()
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()

    def _interrupt_flights(self) -> None:
        """Stop the flights flying on our LocalCluster's workers and wait (bounded) until
        each has recorded its attempt as interrupted."""
        from sim.campaign.dask_worker import interrupt_worker_flights, worker_flights_flying

        self.client.run(interrupt_worker_flights)
        deadline = time.monotonic() + INTERRUPT_WAIT_S
        while time.monotonic() < deadline:
            if not any(self.client.run(worker_flights_flying).values()):
                return
            time.sleep(POLL_S)


def make_executor(kind: str, jobs: int, scheduler: str | None, out: Path) -> Executor:
    """``--executor`` -> an executor: "local" (``jobs`` at a time here) or "dask"
    (``scheduler`` tcp://HOST:PORT, or a LocalCluster of ``jobs`` workers)."""
    if kind == "local":
        if scheduler:
            raise ValueError("--scheduler needs --executor dask")
        return LocalExecutor(jobs)
    if kind == "dask":
        return DaskExecutor(scheduler, jobs, out)
    raise ValueError(f"--executor: unknown {kind!r} (local or dask)")
