"""``visavoid-sim campaign``: flights x seeds end to end, one verdict, a summary."""

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.dask_helpers import LoopbackCluster

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "sim" / "scenarios"


def _campaign(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", "campaign", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def _write_impossible(tmp: Path) -> Path:
    """dead_ahead with a criterion no flight can meet (d = 10,000 ft)."""
    text = (SCEN / "dead_ahead.toml").read_text()
    impossible = tmp / "impossible.toml"
    impossible.write_text(
        text.replace('name = "dead_ahead"', 'name = "impossible"')
        .replace('"missions/', f'"{SCEN}/missions/')
        .replace('"../data/', f'"{SCEN.parent}/data/')
        .replace("min_separation_ft = 100.0", "min_separation_ft = 10000.0")
    )
    return impossible


#: the four flights of the campaign tests: the same obstacle dead ahead, once with a
#: criterion no flight can meet, two seeds each (point mass: the executor is the point)
def _flights(tmp: Path) -> list[str]:
    return ["dead_ahead", str(_write_impossible(tmp)), "--seed-list", "1,2",
            "--vehicle-model", "point_mass"]  # fmt: skip


def _wait_one_done_one_flying(
    camp: subprocess.Popen, runs: list[Path], timeout_s: float = 300.0
) -> tuple[list[Path], list[Path]]:
    """Wait (bounded) until one of the campaign's run directories has its result and
    another is flying (its lease taken), or the campaign ended: (done, flying)."""
    deadline = time.monotonic() + timeout_s
    done: list[Path] = []
    flying: list[Path] = []
    while time.monotonic() < deadline and camp.poll() is None:
        done = [r for r in runs if (r / "result.json").is_file()]
        flying = [r for r in runs if (r / "lease.json").is_file() and r not in done]
        if done and flying:
            break
        time.sleep(0.1)
    return done, flying


@pytest.fixture(scope="module")
def local_campaign(tmp_path_factory):
    """The four flights through --executor local, two at a time: (out, completed)."""
    tmp = tmp_path_factory.mktemp("local")
    out = tmp / "camp"
    r = _campaign(*_flights(tmp), "--out", str(out), "--jobs", "2")
    return out, r


def test_campaign_flies_each_seed_and_fails_on_one_failed_flight(local_campaign):
    out, r = local_campaign
    assert r.returncode == 1, r.stdout + r.stderr
    assert "[4/4]" in r.stdout  # progress, one line per flight
    doc = json.loads((out / "campaign.json").read_text())
    assert (doc["flights"], doc["flights_passed"], doc["passed"]) == (4, 2, False)
    by = {(x["scenario"], x["seed"]): x for x in doc["results"]}
    assert set(by) == {("dead_ahead", 1), ("dead_ahead", 2), ("impossible", 1), ("impossible", 2)}
    for seed in (1, 2):
        ok, bad = by[("dead_ahead", seed)], by[("impossible", seed)]
        assert ok["passed"] and ok["failed"] == [] and ok["min_separation_m"] >= 100 * 0.3048
        assert not bad["passed"] and bad["failed"] == ["min_separation_m"]
        run = Path(ok["run_dir"])
        assert run == out / "dead_ahead" / f"seed_{seed}" and (run / "metrics.json").is_file()
        assert json.loads((run / "metrics.json").read_text())["seed"] == seed
    # the noise differs by seed, so the flights do too; the verdicts do not
    assert (
        by[("dead_ahead", 1)]["estimation_error_at_closest_m"]
        != (by[("dead_ahead", 2)]["estimation_error_at_closest_m"])
    )
    with open(out / "summary.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 4
    assert (out / "campaign.png").stat().st_size > 10_000
    page = (out / "campaign.html").read_text()
    assert "Campaign FAILED: 2/4 flights" in page and "campaign.png" in page
    assert "href='dead_ahead/seed_2/metrics.json'" in page  # each row links its flight
    # a failed flight's own report is drawn (fly --report-if-failed), and linked
    assert (out / "impossible" / "seed_1" / "report.html").is_file()
    assert not (out / "dead_ahead" / "seed_1" / "report.html").exists()
    assert "href='impossible/seed_1/report.html'" in page and "Wilson" in page
    st = doc["statistics"]
    assert (
        st["flights_passed"] == 2
        and st["pass_rate_interval"][0] < 0.5 < st["pass_rate_interval"][1]
    )
    assert st["flights_below_d"] == 2  # d = 10,000 ft in the impossible scenario
    for seed in (1, 2):
        assert by[("impossible", seed)]["causes"] and by[("dead_ahead", seed)]["causes"] == []
    assert sum(g["count"] for g in st["failures_by_cause"].values()) >= 2


def test_campaign_refuses_a_bad_scenario_before_flying(tmp_path):
    r = _campaign("dead_ahead", "no_such_scenario", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "no_such_scenario" in r.stderr
    assert not (tmp_path / "c").exists()
    r = _campaign("dead_ahead", "--seed-list", "1,x", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "seed-list" in r.stderr
    r = _campaign("dead_ahead", "--lockstep-spin-ms", "-3", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "--lockstep-spin-ms" in r.stderr
    assert not (tmp_path / "c").exists()


#: figures of the machine, not of the flight: they differ between any two runs
MACHINE_KEYS = ("realtime_factor", "wall_s", "cpu_s", "host", "run_dir")


def _figures(doc: dict) -> tuple[dict, dict]:
    flights = {
        r["key"]: {k: v for k, v in r.items() if k not in MACHINE_KEYS} for r in doc["results"]
    }
    return flights, doc["statistics"]


def test_dask_scheduler_and_worker_give_the_figures_of_local(local_campaign, tmp_path):
    from sim.campaign.executors import DaskExecutor, OutNotWritableError

    out_local, _ = local_campaign
    out = tmp_path / "camp"
    with LoopbackCluster(tmp_path, nthreads=2) as cluster:
        # a worker that cannot write under --out is refused before anything flies
        blocker = tmp_path / "a_file"
        blocker.write_text("")
        with pytest.raises(OutNotWritableError, match=r"worker tcp://127\.0\.0\.1:\d+"):
            DaskExecutor(cluster.address, 1, blocker / "campaign")
        # two of the local campaign's four flights (one passes, one fails), to save time
        flights = _flights(tmp_path)
        flights[flights.index("1,2")] = "2"
        r = _campaign(*flights, "--out", str(out), "--executor", "dask",
                      "--scheduler", cluster.address)  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"dask scheduler {cluster.address}, 1 workers, 2 threads" in r.stdout
    local = _figures(json.loads((out_local / "campaign.json").read_text()))[0]
    dask = json.loads((out / "campaign.json").read_text())
    flown = _figures(dask)[0]
    assert set(flown) == {"dead_ahead seed 2", "impossible seed 2"}
    assert flown == {k: local[k] for k in flown}
    assert {(x["host"], x["attempt"]) for x in dask["results"]} == {(socket.gethostname(), 1)}
    for x in dask["results"]:  # the worker wrote each run directory
        run = Path(x["run_dir"])
        assert run.parent.parent == out.resolve() and (run / "truth.csv").is_file()


@pytest.mark.slow
def test_twenty_flights_local_and_dask_give_identical_campaign_figures(tmp_path):
    # the acceptance: 5 built-in scenarios x 4 seeds, full SITL, both executors
    args = ["dead_ahead", "paper", "two_in_view", "three_obstacles", "above_path",
            "--seeds", "4"]  # fmt: skip
    r = _campaign(*args, "--out", str(tmp_path / "local"), "--jobs", "2")
    assert r.returncode in (0, 1) and "[20/20]" in r.stdout, r.stdout + r.stderr
    with LoopbackCluster(tmp_path, nthreads=2) as cluster:
        r = _campaign(*args, "--out", str(tmp_path / "dask"), "--executor", "dask",
                      "--scheduler", cluster.address)  # fmt: skip
    assert r.returncode in (0, 1) and "[20/20]" in r.stdout, r.stdout + r.stderr
    a, b = (json.loads((tmp_path / d / "campaign.json").read_text()) for d in ("local", "dask"))
    assert len(a["results"]) == 20 and _figures(a) == _figures(b)


@pytest.mark.slow
def test_a_killed_worker_and_resume_fly_every_flight_once(tmp_path):
    # three flights on one worker; the worker is killed during the second, the campaign
    # stopped (SIGTERM, as Ctrl-C); a new worker and --resume finish it
    out = tmp_path / "camp"
    args = ["dead_ahead", "--seed-list", "1,2,3", "--vehicle-model", "point_mass"]
    with LoopbackCluster(tmp_path, nthreads=1) as cluster:
        cmd = [sys.executable, "-m", "sim.cli", "campaign", *args, "--out", str(out),
               "--executor", "dask", "--scheduler", cluster.address]  # fmt: skip
        camp = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        runs = [out / "dead_ahead" / f"seed_{s}" for s in (1, 2, 3)]
        done, flying = _wait_one_done_one_flying(camp, runs)
        assert done and flying, camp.stdout.read().decode()
        cluster.kill_worker()
        camp.terminate()
        text = camp.communicate(timeout=120)[0].decode()
        assert camp.returncode == 3 and "--resume" in text, text
        cluster.start_worker()
        r = _campaign("--out", str(out), "--resume", "--executor", "dask",
                      "--scheduler", cluster.address)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "flown before" in r.stdout
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["complete"] and doc["flights"] == 3 and doc["flights_passed"] == 3
    by = {x["seed"]: x for x in doc["results"]}
    for run in runs:
        events = [json.loads(x) for x in (run / "attempts.jsonl").read_text().splitlines()]
        assert sum(e["event"] == "finish" for e in events) == 1, events  # flown once
    killed = flying[0]
    seed = int(killed.name.split("_")[1])
    assert by[seed]["attempt"] == 2  # its first attempt died with the worker
    assert by[int(done[0].name.split("_")[1])]["attempt"] == 1


@pytest.mark.slow
def test_a_lost_scheduler_and_resume_fly_every_flight_once(tmp_path):
    """The scheduler dies during the second of three flights: the campaign stops at once
    (exit 3, naming the scheduler); the worker, which closes itself without a scheduler,
    lets its flight finish within its grace (CLOSE_GRACE_S) or stops it as interrupted;
    and --resume through a new scheduler and worker takes that result or flies it again,
    and flies the third: each flight finished once, and no attempt died. (On a loaded
    machine the second flight outlasted distributed's 30 s wait for a closing worker's
    tasks and died with the worker, an attempt that used up its retry.)"""
    out = tmp_path / "camp"
    args = ["dead_ahead", "--seed-list", "1,2,3", "--vehicle-model", "point_mass"]
    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    runs = [out / "dead_ahead" / f"seed_{s}" for s in (1, 2, 3)]
    with LoopbackCluster(tmp_path / "first") as lost:
        cmd = [sys.executable, "-m", "sim.cli", "campaign", *args, "--out", str(out),
               "--executor", "dask", "--scheduler", lost.address]  # fmt: skip
        camp = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        done, flying = _wait_one_done_one_flying(camp, runs)
        assert done and flying, camp.stdout.read().decode()
        lost.kill_scheduler()
        text = camp.communicate(timeout=120)[0].decode()
        assert camp.returncode == 3, text
        assert f"lost the Dask scheduler {lost.address}" in text and "--resume" in text, text
        with LoopbackCluster(tmp_path / "second") as cluster:
            r = _campaign("--out", str(out), "--resume", "--scheduler", cluster.address)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["complete"] and doc["flights"] == 3 and doc["flights_passed"] == 3
    for run in runs:
        ev = _events(run)
        events = [e["event"] for e in ev]
        assert events.count("finish") == 1, (run.name, events)  # flown to its end once
        ended = {e["attempt"] for e in ev if e["event"] in ("finish", "interrupted")}
        dead = [e["attempt"] for e in ev if e["event"] == "start" and e["attempt"] not in ended]
        assert not dead, f"{run.name}: attempts {dead} died ({events})"


#: metrics.json keys that are figures of the machine (wall clock), not of the flight
MACHINE_METRICS = ("companion_latency_ms", "lockstep_wait_s", "realtime_factor",
                   "vehicle_link_stats", "wall_time_s")  # fmt: skip


def test_warm_flights_give_the_figures_of_a_cold_fly_to_the_last_digit(local_campaign):
    from sim.campaign.executors import FlightSpec, fly_flight
    from sim.flights.warm import thread_worker

    out_local, _ = local_campaign
    cold = {r["key"]: r for r in json.loads((out_local / "campaign.json").read_text())["results"]}
    tmp = out_local.parent
    flights = [("impossible", str(tmp / "impossible.toml"), 2), ("dead_ahead", "dead_ahead", 1)]
    pids = []
    try:
        for name, source, seed in flights:  # one warm worker flies both, one after the other
            key = f"{name} seed {seed}"
            spec = FlightSpec(
                key=key, source=source, name=name, seed=seed,
                factors=(("scenario", name), ("seed", str(seed))),
                run_dir=str(tmp / "warm" / name / f"seed_{seed}"),
                fly_args=("--report-if-failed", "--vehicle-model", "point_mass"), warm=True,
            )  # fmt: skip
            out = fly_flight(spec)
            pids.append(thread_worker().pid)
            warm_run, cold_run = Path(spec.run_dir), Path(cold[key]["run_dir"])
            # the truth, step by step, to the last digit; and every figure of the flight
            for log in ("truth.csv", "camera_truth.csv"):
                assert (warm_run / log).read_bytes() == (cold_run / log).read_bytes(), key
            m_warm, m_cold = (json.loads((d / "metrics.json").read_text())
                              for d in (warm_run, cold_run))  # fmt: skip
            for k in MACHINE_METRICS:
                m_warm.pop(k), m_cold.pop(k)
            assert m_warm == m_cold, key
            assert out["passed"] == cold[key]["passed"] and out["attempt"] == 1
            parts = out["cpu_parts_s"]
            assert set(parts) == {"sim.flights.fly", "sim.flights.fly_serve", "visavoid.cli"}
            assert out["cpu_s"] >= sum(parts.values()) - 1e-6 and parts["sim.flights.fly_serve"] > 0
        assert pids[0] == pids[1] > 0  # the same resident interpreters, reset in between
    finally:
        thread_worker().close()


def _events(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "attempts.jsonl").read_text().splitlines()]


def _ctrl_c_mid_campaign(
    out: Path, *args: str, sig: int = signal.SIGINT
) -> tuple[str, list[Path], list[Path]]:
    """Three point-mass flights (``args``: executor options) started as from a terminal,
    which, once one is done and another flying, is sent a Ctrl-C as a terminal sends it
    (``sig`` to its whole foreground process group; SIGTERM: as a batch system stops a
    job): (output, run dirs, flying ones)."""
    cmd = [sys.executable, "-m", "sim.cli", "campaign", "dead_ahead", "--seed-list", "1,2,3",
           "--vehicle-model", "point_mass", *args, "--out", str(out)]  # fmt: skip
    camp = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    runs = [out / "dead_ahead" / f"seed_{s}" for s in (1, 2, 3)]
    _, flying = _wait_one_done_one_flying(camp, runs)
    assert flying, camp.stdout.read().decode()
    os.killpg(camp.pid, sig)
    text = camp.communicate(timeout=120)[0].decode()
    assert camp.returncode == 3 and "--resume" in text, text
    return text, runs, flying


@pytest.mark.slow
def test_a_terminals_ctrl_c_stops_warm_flights_as_interrupted_not_failed(tmp_path):
    """A terminal's Ctrl-C signals its whole foreground process group. The warm workers
    (and their residents) are in sessions of their own, as a cold flight's fly is, so the
    signal stops the campaign only, which stops its flights as interrupted: none is
    recorded as failed (it was: "no metrics: KeyboardInterrupt", which --resume then
    took as a verdict), and --resume flies each once."""
    out = tmp_path / "camp"
    _, _, flying = _ctrl_c_mid_campaign(out, "--warm")
    events = _events(flying[0])
    assert [e["event"] for e in events] == ["start", "interrupted"], events
    assert not (flying[0] / "result.json").exists()
    r = _campaign("--out", str(out), "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["complete"] and doc["flights_passed"] == 3, doc["results"]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_terminals_ctrl_c_stops_a_local_clusters_flights_as_interrupted(tmp_path, sig):
    """--executor dask without --scheduler: the LocalCluster is the campaign's own. Its
    workers take a signal to the campaign's process group as a stop of their flights,
    not of themselves (a Ctrl-C raised KeyboardInterrupt in each, a SIGTERM killed each,
    and the flight with it was counted as a dead worker's, using up its retry: a second
    one in a flight made it an infrastructure failure); the flights stop as interrupted,
    and --resume flies each to its end once."""
    out = tmp_path / "camp"
    dask_args = ("--executor", "dask", "--jobs", "2", "--warm")
    text, runs, flying = _ctrl_c_mid_campaign(out, *dask_args, sig=sig)
    assert "KeyboardInterrupt" not in text, text
    for run in (r for r in runs if (r / "attempts.jsonl").exists()):
        events = _events(run)
        ended = [e["event"] for e in events if e["event"] != "start"]
        assert len(ended) == sum(e["event"] == "start" for e in events), (run.name, events)
    if not (flying[0] / "result.json").exists():  # not finished in the instant before
        assert [e["event"] for e in _events(flying[0])] == ["start", "interrupted"]
    r = _campaign("--out", str(out), "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["complete"] and doc["flights_passed"] == 3, doc["results"]
    for run in runs:
        events = _events(run)
        assert [e["event"] for e in events].count("finish") == 1, (run.name, events)
        assert not any(e["event"] == "died" for e in events), (run.name, events)


@pytest.mark.slow
def test_ctrl_c_then_resume_loses_no_flight_and_flies_none_twice(tmp_path):
    # local executor: Ctrl-C (SIGINT) during the second of three flights
    out = tmp_path / "camp"
    cmd = [sys.executable, "-m", "sim.cli", "campaign", "dead_ahead", "--seed-list", "1,2,3",
           "--vehicle-model", "point_mass", "--out", str(out)]  # fmt: skip
    camp = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    runs = [out / "dead_ahead" / f"seed_{s}" for s in (1, 2, 3)]
    _, flying = _wait_one_done_one_flying(camp, runs)
    assert flying, camp.stdout.read().decode()
    fly_pid = json.loads((flying[0] / "lease.json").read_text())["pid"]
    camp.send_signal(signal.SIGINT)
    text = camp.communicate(timeout=120)[0].decode()
    assert camp.returncode == 3 and "--resume" in text, text
    events = [json.loads(x) for x in (flying[0] / "attempts.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events] == ["start", "interrupted"]
    with pytest.raises(ProcessLookupError):  # the interrupted flight's fly is gone
        os.kill(fly_pid, 0)
    partial = json.loads((out / "campaign.json").read_text())
    assert not partial["complete"] and not partial["passed"]
    r = _campaign("--out", str(out), "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["complete"] and doc["flights"] == 3 and doc["flights_passed"] == 3
    for run in runs:
        events = [json.loads(x) for x in (run / "attempts.jsonl").read_text().splitlines()]
        assert sum(e["event"] == "finish" for e in events) == 1, events
