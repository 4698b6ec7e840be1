"""The campaign's machinery without flying: the flight ledger (attempts, infrastructure
failures, no flight flown twice), the sweep plan, the pass rate by factor, --resume's
refusals and the progress lines."""

import io
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from sim.campaign import run as campaign
from sim.campaign.executors import (
    MAX_ATTEMPTS,
    FlightLedger,
    FlightSpec,
    OutNotWritableError,
    check_writable,
    fly_flight,
)
from sim.campaign.plan import Factor, plan_flights, read_plan, split_done, write_plan
from sim.campaign.progress import Progress
from sim.campaign.stats import pass_rates_by_factor


def _spec(tmp_path, seed: int = 1) -> FlightSpec:
    return FlightSpec(
        key=f"dead_ahead seed {seed}",
        source="dead_ahead",
        name="dead_ahead",
        seed=seed,
        factors=(("scenario", "dead_ahead"), ("seed", str(seed))),
        run_dir=str(tmp_path / "dead_ahead" / f"seed_{seed}"),
        fly_args=("--vehicle-model", "point_mass"),
    )


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _died_attempts(spec: FlightSpec, n: int) -> FlightLedger:
    """A run directory whose flight started ``n`` attempts on workers that died: start
    events only, and a lease of a fly process that no longer runs on this host."""
    os.makedirs(spec.run_dir)
    ledger = FlightLedger(spec.run_dir)
    for k in range(1, n + 1):
        ledger.event("start", k)
    ledger.lease(n, _dead_pid())
    return ledger


def test_a_flight_whose_worker_died_twice_is_an_infrastructure_failure(tmp_path):
    spec = _spec(tmp_path)
    ledger = _died_attempts(spec, MAX_ATTEMPTS)
    out = fly_flight(spec)  # does not fly: the dead lease is stale, two attempts died
    assert out["infrastructure_failure"] and not out["passed"] and out["metrics"] == {}
    assert out["attempt"] == MAX_ATTEMPTS and out["host"] == socket.gethostname()
    assert "infrastructure: the worker died during 2 attempts" in out["failed"][0]
    rec = ledger.result()
    assert rec["key"] == spec.key and rec["infrastructure_failure"] and rec["wall_s"] is None
    assert not (tmp_path / "dead_ahead" / "seed_1" / "fly.out").exists()  # nothing flew
    # in the summary it is counted apart from the flights that failed their criteria
    r = campaign.FlightResult.from_outcome(out)
    assert r.causes() == () and r.row()["infrastructure_failure"]
    by = pass_rates_by_factor([{**r.row(), "factors": dict(r.factors)}])
    assert by["seed"]["1"]["infrastructure_failures"] == 1 and by["seed"]["1"]["flights"] == 0


def test_a_flight_with_a_result_is_never_flown_again(tmp_path):
    spec = _spec(tmp_path)
    os.makedirs(spec.run_dir)
    ledger = FlightLedger(spec.run_dir)
    recorded = {"key": spec.key, "passed": True, "attempt": 1, "marker": 17}
    ledger.write_result(recorded)
    assert fly_flight(spec) == recorded
    assert ledger.events() == []  # no attempt started
    # a result of another flight (a reused directory) does not count
    other = _spec(tmp_path, seed=1)
    ledger.write_result({**recorded, "key": "something else"})
    done, todo = split_done([other])
    assert done == {} and todo == [other]
    ledger.write_result(recorded)
    assert split_done([other]) == ({spec.key: recorded}, [])


def test_dead_attempts_are_the_started_ones_neither_finished_nor_interrupted(tmp_path):
    ledger = FlightLedger(tmp_path)
    ledger.event("start", 1)
    ledger.event("interrupted", 1)  # Ctrl-C: not the worker's death
    ledger.event("start", 2)
    ledger.event("died", 2, signal=9)
    ledger.event("start", 3)
    ledger.event("finish", 3)
    with open(ledger.attempts_path, "a") as f:
        f.write('{"event": "sta')  # a line torn by a kill
    assert [e["attempt"] for e in ledger.dead_attempts()] == [2]
    assert ledger.started() == 3


def test_a_run_directory_that_cannot_be_written_is_a_clear_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    spec = FlightSpec("k", "dead_ahead", "dead_ahead", 1, (), str(blocker / "run"))
    with pytest.raises(OutNotWritableError, match=r"cannot write the run directory .*a_file"):
        fly_flight(spec)
    assert "NotADirectoryError" in check_writable(str(blocker / "x"))
    assert check_writable(str(tmp_path / "new")) is None


def test_the_sweep_is_the_product_and_a_new_factor_plugs_in(tmp_path):
    faults = Factor("faults", ("none", "gps drift"), "--faults")
    specs = plan_flights({"paper": "paper", "dead_ahead": "dead_ahead"}, [1, 2], tmp_path,
                         [faults], ("--report-if-failed",))  # fmt: skip
    assert len(specs) == 2 * 2 * 2 and len({s.key for s in specs}) == 8
    s = specs[3]  # paper, faults "gps drift", seed 2
    assert s.key == "paper faults=gps drift seed 2"
    assert s.fly_args == ("--report-if-failed", "--faults", "gps drift")
    assert s.run_dir == str(tmp_path.resolve() / "paper" / "faults_gps-drift" / "seed_2")
    assert dict(s.factors) == {"scenario": "paper", "faults": "gps drift", "seed": "2"}
    # without further factors the directories and keys are the campaign's of old
    plain = plan_flights({"paper": "paper"}, [3], tmp_path)
    assert plain[0].key == "paper seed 3" and plain[0].run_dir.endswith("paper/seed_3")
    # the plan round-trips through plan.json
    write_plan(tmp_path, specs, ["visavoid-sim", "campaign"])
    assert read_plan(tmp_path) == (specs, ["visavoid-sim", "campaign"])
    # and the pass rate is broken down by each factor
    rows = [
        {"factors": dict(x.factors), "passed": x.seed == 1 or "gps" not in x.key} for x in specs
    ]
    by = pass_rates_by_factor(rows)
    assert list(by) == ["scenario", "faults", "seed"]
    assert by["faults"]["none"]["pass_rate"] == 1.0
    assert by["faults"]["gps drift"]["flights_passed"] == 2
    assert by["faults"]["gps drift"]["pass_rate"] == 0.5
    lo, hi = by["faults"]["gps drift"]["pass_rate_interval"]
    assert lo < 0.5 < hi


def test_campaign_flights_block_for_their_setpoint_unless_told_to_poll(tmp_path):
    """A campaign's flights share the cores: each simulator blocks at once for its
    setpoint (serve's default polls for 3 ms first); --lockstep-spin-ms still sets it."""

    def fly_args(*opts):
        args = campaign.build_parser().parse_args(["paper", "--out", str(tmp_path), *opts])
        specs = campaign._new_plan(args, [], tmp_path)
        assert not isinstance(specs, int), specs
        return specs[0].fly_args

    assert fly_args()[-2:] == ("--lockstep-spin-ms", "0.0")
    assert fly_args("--lockstep-spin-ms", "3")[-2:] == ("--lockstep-spin-ms", "3.0")


def test_resume_takes_its_plan_and_a_new_campaign_does_not_overwrite_one(tmp_path, capsys):
    out = tmp_path / "c"
    assert campaign.main(["--out", str(out), "--resume"]) == 2
    assert "no campaign to resume" in capsys.readouterr().err
    out.mkdir()
    write_plan(out, plan_flights({"paper": "paper"}, [1], out), [])
    assert campaign.main(["paper", "--out", str(out), "--resume"]) == 2
    assert "drop SCENARIO" in capsys.readouterr().err
    assert campaign.main(["--out", str(out), "--seeds", "2", "--resume"]) == 2
    assert "drop --seeds" in capsys.readouterr().err
    assert campaign.main(["paper", "--out", str(out)]) == 2
    assert "holds a campaign already" in capsys.readouterr().err
    assert campaign.main(["paper", "--out", str(tmp_path / "d"), "--scheduler", "tcp://x:1"]) == 2
    assert "--scheduler needs --executor dask" in capsys.readouterr().err


def test_resume_runs_as_the_campaign_was_started_unless_told_otherwise():
    """A campaign started with --jobs 2 --warm and resumed with --resume alone goes on two
    at a time, warm (it went on one at a time, cold: twice as long); what is given again
    is kept; an executor option the campaign did not set stays the default."""
    started = ["visavoid-sim", "campaign", "a.toml", "--faults", "all", "--seeds", "1",
               "--jobs", "2", "--warm", "--out", "C"]  # fmt: skip

    def resumed(*given):
        argv = ["--out", "C", "--resume", *given]
        args = campaign.build_parser().parse_args(argv)
        taken = campaign.resumed_options(args, argv, started)
        return (args.executor, args.scheduler, args.jobs, args.warm), taken

    assert resumed() == (("local", None, 2, True), ["--jobs 2", "--warm"])
    assert resumed("--jobs", "1") == (("local", None, 1, True), ["--warm"])
    assert resumed("--jobs=3", "--warm") == (("local", None, 3, True), [])
    dask = ["visavoid-sim", "campaign", "a.toml", "--executor", "dask",
            "--scheduler", "tcp://127.0.0.1:8786", "--out", "C"]  # fmt: skip
    argv = ["--out", "C", "--resume"]
    args = campaign.build_parser().parse_args(argv)
    assert campaign.resumed_options(args, argv, dask) == [
        "--executor dask",
        "--scheduler tcp://127.0.0.1:8786",
    ]
    assert (args.executor, args.jobs, args.warm) == ("dask", 1, False)
    args = campaign.build_parser().parse_args(argv)
    older = ["visavoid-sim", "campaign", "a.toml", "--gone-option", "--jobs", "2", "--out", "C"]
    assert campaign.resumed_options(args, argv, older) == ["--jobs 2"]


def test_progress_plain_lines_and_the_bar():
    plain = io.StringIO()
    p = Progress(4, done=1, passed=1, judged=1, stream=plain, tty=False)
    p.flight(True, True, "a seed 2: PASSED")
    p.flight(False, False, "a seed 3: INFRASTRUCTURE FAILURE")
    lines = plain.getvalue().splitlines()
    assert lines[0].startswith("  [2/4] a seed 2: PASSED  (pass 2/2 (100.0 %), ETA ")
    assert lines[1].startswith("  [3/4] a seed 3: INFRASTRUCTURE FAILURE  (pass 2/2 (100.0 %)")
    term = io.StringIO()
    p = Progress(3, stream=term, tty=True)
    p.flight(True, True, "x seed 1: PASSED")
    p.flight(False, True, "x seed 2: FAILED min_separation_m")
    p.close()
    text = term.getvalue()
    assert "x seed 2: FAILED" in text and "x seed 1: PASSED" not in text  # failures only
    assert "2/3" in text and "pass 1/2 (50.0 %)" in text and "<" in text  # tqdm's ETA


def test_a_local_clusters_worker_takes_a_group_signal_as_a_stop_its_children_do_not(tmp_path):
    """The campaign's own LocalCluster: a SIGINT or SIGTERM to a worker (sent with the
    campaign's process group) stops the flights flying there and leaves the worker alive
    for the campaign's questions. The worker catches them rather than ignoring them, so
    the fly, simulator and companion it starts keep the default: an ignored SIGTERM
    would be inherited, and a cancelled fly would shrug off its SIGTERM."""
    from sim.campaign.dask_worker import worker_flights_stopped
    from sim.campaign.executors import DaskExecutor

    probe = "import signal as s; print(*(int(s.getsignal(g) == s.SIG_IGN) for g in (2, 15)))"
    ex = DaskExecutor(None, 1, tmp_path)
    try:
        (pid,) = ex.client.run(os.getpid).values()
        # a child of the worker, as fly is: neither SIGINT (2) nor SIGTERM (15) ignored
        (child,) = ex.client.run(subprocess.check_output, [sys.executable, "-c", probe]).values()
        assert child.split() == [b"0", b"0"], f"a worker's child ignores SIGINT, SIGTERM: {child!r}"
        assert not any(ex.client.run(worker_flights_stopped).values())
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 30.0
        while not all(ex.client.run(worker_flights_stopped).values()):
            assert time.monotonic() < deadline, "the worker's flights were not told to stop"
            time.sleep(0.05)
        assert list(ex.client.run(os.getpid).values()) == [pid], "the worker did not live on"
    finally:
        ex.close()
