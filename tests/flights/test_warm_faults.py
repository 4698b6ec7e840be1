"""Warm flight workers (sim/flights/warm.py) under the companion_restart fault: the
simulator SIGKILLs the companion (a resident interpreter, warm) at companion_kill_at_s and
``fly`` starts it again; the flight must come out as the cold one does."""

import csv
import json
import math
import shutil
from pathlib import Path

from sim.campaign.executors import FlightSpec, fly_flight
from sim.flights.faults import RESTART_REQUEST
from sim.flights.fly import COMPANION_STATE
from sim.flights.warm import thread_worker

#: metrics.json keys that are figures of the machine (wall clock), not of the flight
MACHINE_METRICS = ("companion_latency_ms", "lockstep_wait_s", "realtime_factor",
                   "vehicle_link_stats", "wall_time_s")  # fmt: skip
#: criteria of the machine, not of the flight (a loaded machine is slower than real time)
MACHINE_CRITERIA = ("min_realtime_factor",)
KILL_AT_S = 12.0  # sim/scenarios/faults/companion_restart.toml


def _spec(tmp: Path, warm: bool) -> FlightSpec:
    name = "dead_ahead"
    return FlightSpec(
        key=f"{name} seed 1", source=name, name=name, seed=1,
        factors=(("scenario", name), ("seed", "1")),
        run_dir=str(tmp / ("warm" if warm else "cold")),
        fly_args=("--report-if-failed", "--vehicle-model", "point_mass",
                  "--faults", "companion_restart", "--timeout-s", "300"),
        warm=warm,
    )  # fmt: skip


def _truth_until(run: Path, t_s: float) -> list[list[str]]:
    with open(run / "truth.csv") as f:
        rows = list(csv.reader(f))
    return [r for r in rows[1:] if float(r[0]) <= t_s]


def _close(a, b, path: str = "") -> list[str]:
    """Where two metrics trees differ (figures: by more than 1e-3 absolute and 1e-6
    relative, i.e. 1 mm) -> those places."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))}"]
        return [d for k in a for d in _close(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} vs {len(b)} items"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _close(x, y, f"{path}[{i}]")
        ]
    numbers = all(isinstance(x, int | float) and not isinstance(x, bool) for x in (a, b))
    if numbers and (isinstance(a, float) or isinstance(b, float)):
        ok = math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-3)
        return [] if ok else [f"{path}: {a!r} vs {b!r}"]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def test_a_warm_flight_with_a_companion_restart_flies_as_a_cold_one(tmp_path):
    cold = fly_flight(_spec(tmp_path, warm=False))
    try:
        warm = fly_flight(_spec(tmp_path, warm=True))
        worker_pid = thread_worker().pid
        # the resident came back; and the flight is a retry after a killed attempt that
        # left its restart request and track checkpoint behind: they must not act on it
        _killed_attempt_left(Path(cold["run_dir"]), tmp_path / "again" / "warm")
        again = fly_flight(_spec(tmp_path / "again", warm=True))
        assert again["attempt"] == 2, again["attempt"]
        assert thread_worker().pid == worker_pid
    finally:
        thread_worker().close()
    for out in (cold, warm, again):
        assert out["metrics"], out["failed"]
        m = out["metrics"]
        assert m["companion_restarted"] is True and m["first_companion_exit_code"] == -9
        assert m["companion_exit_code"] == 0 and m["mission_completed"] is True
        # the frame at the restart time goes to the new companion, which answers it: no
        # wait of lockstep_timeout_s for a frame the killed one never saw
        assert m["lockstep_stalls"] == 0, f"{out['run_dir']}: {m['lockstep_stalls']} stalls"
        run = Path(out["run_dir"])
        faults = list(csv.reader((run / "faults.csv").read_text().splitlines()))[1:]
        assert [f[1] for f in faults] == ["companion_kill", "companion_restart"], faults
        assert abs(float(faults[0][0]) - KILL_AT_S) < 0.01, f"{run}: killed at {faults[0][0]}"
        assert not (run / "stale.txt").exists(), f"{run}: a killed attempt's file is left"
        assert (run / "companion_restart" / "frames.csv").is_file()
    m_cold, m_warm = cold["metrics"], warm["metrics"]
    assert _verdict(m_warm) == _verdict(m_cold)
    # up to the kill the flight is lockstep-deterministic: the same truth to the last digit
    cold_run, warm_run = Path(cold["run_dir"]), Path(warm["run_dir"])
    assert _truth_until(warm_run, KILL_AT_S) == _truth_until(cold_run, KILL_AT_S)
    # after the restart, the figures to within 1 mm: whether the restarted companion has
    # its first own-ship sample before its first frame is a race of the two processes
    # (warm or cold alike), which moves the start of the leg it rejoins by micrometres
    # (and may give the companion one frame's measurement more or less)
    for m_ in (m_cold, m_warm):
        for k in MACHINE_METRICS:
            m_.pop(k)
        for k in MACHINE_CRITERIA:
            m_["criteria"].pop(k, None)
    assert abs(m_warm.pop("measurements") - m_cold.pop("measurements")) <= 2
    assert not _close(m_warm, m_cold)
    # the killed companion's CPU is charged to the flight: its resident's, after its last
    # reply (the check), at least what its frames say it used; and the restarted one's
    killed = _cpu_span(warm_run / "companion" / "frames.csv", until_s=KILL_AT_S)
    restarted = _cpu_span(warm_run / "companion_restart" / "frames.csv")
    parts = warm["cpu_parts_s"]
    assert killed > 0.1 and parts["visavoid.cli"] >= killed + restarted
    assert warm["cpu_s"] >= sum(parts.values()) - 1e-6


def _killed_attempt_left(flown: Path, run: Path) -> None:
    """Leave in ``run`` what an attempt killed after the companion's restart leaves: its
    start in the ledger (no finish: a dead attempt, retried), the simulator's restart
    request, the track checkpoint (of the flight ``flown``) and some other output."""
    run.mkdir(parents=True)
    (run / "attempts.jsonl").write_text(
        json.dumps({"event": "start", "attempt": 1, "host": "gone", "pid": -1}) + "\n"
    )
    for name in (RESTART_REQUEST, COMPANION_STATE):
        shutil.copy(flown / name, run / name)
    (run / "stale.txt").write_text("of the killed attempt")


def _verdict(m: dict) -> dict[str, bool]:
    """Each criterion's ok, but for the machine's."""
    return {k: c["ok"] for k, c in m["criteria"].items() if k not in MACHINE_CRITERIA}


def _cpu_span(frames_csv: Path, until_s: float = math.inf) -> float:
    """CPU s the companion used from its first logged frame to its last before ``until_s``
    (its frames.csv cpu_s: the process's CPU at each frame)."""
    with open(frames_csv) as f:
        cpu = [float(r["cpu_s"]) for r in csv.DictReader(f) if float(r["t_s"]) <= until_s]
    return cpu[-1] - cpu[0]


def test_a_killed_resident_run_is_charged_the_cpu_it_used(tmp_path):
    import os
    import signal
    import time

    from sim.flights.warm import Resident

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    res = Resident("tests.warm_helpers")
    try:
        quick = res.submit(["quick"], str(tmp_path / "quick.out"), env)
        assert quick.wait(60) == 0
        out = tmp_path / "burn.out"
        out.write_text("")
        run = res.submit(["burn", "0.5"], str(out), env)
        deadline = time.monotonic() + 60
        while "burnt" not in out.read_text() and time.monotonic() < deadline:
            assert run.poll() is None
            time.sleep(0.02)
        assert "burnt" in out.read_text()
        pid = run.pid
        os.kill(pid, signal.SIGKILL)  # as the simulator kills a companion ([faults])
        assert run.wait(30) == -signal.SIGKILL
        # its CPU after the quick run's reply: the burn, not the interpreter's start-up
        assert 0.5 <= run.cpu_s < 0.5 + quick.cpu_s + 5.0
        again = res.submit(["quick"], str(tmp_path / "again.out"), env)  # started again
        assert again.wait(60) == 0 and again.pid != pid
    finally:
        res.close()
