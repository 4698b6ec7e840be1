"""`visavoid-sim fly`: the paper flight end to end over real UDP between two processes.

The acceptance figures of the flight issue are asserted on the real flight's
metrics.json; a second flight with the same seed must give identical figures.
"""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from sim.flights import fly as fly_mod
from sim.flights.faults import RESTART_REQUEST

FT = 0.3048
ROOT = Path(__file__).resolve().parents[2]


def fly(out: Path, *args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", "fly", *args, "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    a = tmp_path_factory.mktemp("paper_a")
    b = tmp_path_factory.mktemp("paper_b")
    ra = fly(a, "paper")
    rb = fly(b, "paper", "--no-report")
    return (a, ra), (b, rb)


def test_paper_flight_meets_the_acceptance_figures(paper_runs):
    (out, r), _ = paper_runs
    m = json.loads((out / "metrics.json").read_text())
    # every pass criterion but the real-time factor, which is a timing figure of this
    # machine's load (reported by `visavoid-sim bench companion`, not asserted in a test)
    timing = {"min_realtime_factor"}
    failed = [k for k, c in m["criteria"].items() if not c["ok"] and k not in timing]
    assert not failed, (failed, r.stdout, r.stderr)
    assert r.returncode == (0 if m["criteria"]["min_realtime_factor"]["ok"] else 1)
    assert len(m["min_separation_m"]) == 2
    assert min(m["min_separation_m"]) >= 100 * FT
    assert m["waypoint_miss_m"] <= 5 * FT
    assert m["final_position_error_m"] <= 5 * FT
    assert max(m["estimation_error_at_closest_m"]) < 10 * FT
    assert m["association_errors"] == 0
    assert m["realtime_factor"] > 0
    assert m["mission_completed"] is True and m["final_mode"] == "AUTO.LOITER"
    assert m["lockstep_stalls"] == 0
    assert m["min_separation_ft"][0] == pytest.approx(m["min_separation_m"][0] / FT)
    assert set(m["companion_latency_ms"]) == {"median", "p99"}
    for key in ("seed", "versions", "units"):
        assert key in m


def test_paper_flight_leaves_logs_figures_and_report(paper_runs):
    (out, _), _ = paper_runs
    for name in ("truth.csv", "camera_truth.csv", "flight.tlog", "report.html"):
        assert (out / name).stat().st_size > 0, name
    for name in ("frames", "measurements", "tracks", "ztest", "events"):
        assert (out / "companion" / f"{name}.csv").stat().st_size > 0, name
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert [f[:5] for f in figs] == [f"fig{n:02d}" for n in (6, 7, 8, 9, 10, 11, 12, 13, 14, 15)]
    page = (out / "report.html").read_text()
    for f in figs:
        assert f"figures/{f}" in page
    # the tlog is a real MAVLink log: setpoints out, heartbeats and positions in
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(out / "flight.tlog"))
    seen = set()
    while (msg := mlog.recv_match()) is not None:
        seen.add(msg.get_type())
    mlog.close()
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"} <= seen


def test_same_seed_same_figures(paper_runs):
    (a, _), (b, rb) = paper_runs
    ma = json.loads((a / "metrics.json").read_text())
    mb = json.loads((b / "metrics.json").read_text())
    assert (b / "metrics.json").exists(), rb.stdout + rb.stderr
    assert ma["lockstep_stalls"] == mb["lockstep_stalls"] == 0
    for key in ("min_separation_m", "waypoint_miss_m", "estimation_error_at_closest_m"):
        assert ma[key] == mb[key], (key, _first_difference(a, b))


def test_paper_flight_matches_its_golden_reference(paper_runs):
    """The checked-in figures of the paper flight (sim/data/golden/paper.json) still hold;
    the failure names each metric that moved. An intended change of behaviour records
    new figures with `visavoid-sim golden update RUN_DIR`."""
    from sim.flights.golden import compare, reference_path

    (out, _), _ = paper_runs
    m = json.loads((out / "metrics.json").read_text())
    ref = json.loads(reference_path("paper").read_text())
    moved = [d.describe() for d in compare(m, ref) if d.moved]
    assert not moved, "golden paper flight moved:\n" + "\n".join(moved)


def _first_difference(a: Path, b: Path) -> str:
    """Where two flights' companion logs first differ (for the failure message)."""
    with open(a / "companion" / "frames.csv") as fa, open(b / "companion" / "frames.csv") as fb:
        ra, rb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    skip = {"latency_ms", "decode_ms", "detect_ms", "avoid_ms"}
    for x, y in zip(ra, rb, strict=False):
        diff = [k for k in x if k not in skip and x[k] != y[k]]
        if diff:
            return f"frame {x['seq']} t={x['t_s']}: {diff[:6]}"
    return f"no frame differs ({len(ra)} vs {len(rb)} frames)"


def test_companion_killed_vehicle_holds_and_logs_stay_readable(tmp_path):
    r = fly(tmp_path, "paper", "--realtime", "--no-report", "--kill-companion-at-s", "3")
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["companion_killed"] is True
    assert r.returncode != 0  # a mission that did not finish is not a pass
    with open(tmp_path / "truth.csv") as f:
        rows = list(csv.DictReader(f))
    modes = [(float(row["t_s"]), row["mode"]) for row in rows]
    t_off = [t for t, mode in modes if mode == "OFFBOARD"]
    t_hold = [t for t, mode in modes if mode == "AUTO.LOITER"]
    assert t_off and t_hold, "flew offboard, then fell back to hold"
    assert min(t_hold) > max(t_off)
    # every companion table reads to its last complete row
    for name in ("frames", "measurements", "tracks", "events"):
        with open(tmp_path / "companion" / f"{name}.csv") as f:
            table = list(csv.reader(f))
        assert len(table) > 1
        assert all(len(row) == len(table[0]) for row in table[:-1])
    with open(tmp_path / "companion" / "frames.csv") as f:
        frames = list(csv.DictReader(f))
    t_last = float(frames[-2]["t_s"])  # the last complete row: the last setpoint's frame
    assert t_last >= 2.5
    # Hold by the offboard-loss rule: COM_OF_LOSS_T (1 s) after the last setpoint
    assert 0.9 <= min(t_hold) - t_last <= 1.0 + 0.25


def test_bad_scenario_key_is_named_before_flying(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (ROOT / "sim/scenarios/paper.toml").read_text()
    bad.write_text(
        text.replace(
            'mission = "missions/paper.toml"',
            f'mission = "{ROOT}/sim/scenarios/missions/paper.toml"',
        )
        .replace('"../data', f'"{ROOT}/sim/data')
        .replace("rate_hz = 30.0", "rate = 30.0")
    )
    r = fly(tmp_path / "out", str(bad), timeout=60)
    assert r.returncode == 2
    assert "camera.rate" in r.stderr
    assert not (tmp_path / "out" / "truth.csv").exists()


def test_bad_mission_unit_is_named_before_flying(tmp_path):
    mission = tmp_path / "m.toml"
    text = (ROOT / "sim/scenarios/missions/paper.toml").read_text()
    mission.write_text(
        text.replace('"../../data', f'"{ROOT}/sim/data').replace("d_ft = 100.0", "d_yd = 33.3")
    )
    r = fly(tmp_path / "out", "paper", "--mission", str(mission), timeout=60)
    assert r.returncode == 2
    assert "avoidance.d_yd" in r.stderr
    assert not (tmp_path / "out" / "truth.csv").exists()
    r = fly(tmp_path / "out", "paper", "--mission", str(tmp_path / "absent.toml"), timeout=60)
    assert r.returncode == 2 and "not found" in r.stderr


def test_bad_lockstep_spin_is_named_before_flying(tmp_path):
    for bad in ("-1", "nan"):
        r = fly(tmp_path / "out", "paper", "--lockstep-spin-ms", bad, timeout=60)
        assert r.returncode == 2 and "--lockstep-spin-ms" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_paper_flight_passes_with_its_camera_mount_1_deg_off(tmp_path):
    """The `miscalibrated` preset (the true mount 1 deg off in pitch and yaw); the paper
    mission states its 1 deg calibration uncertainty, which the tracks carry as states
    (visavoid.core.tracker). Carried as pixel noise, or not at all, the first sphere's
    estimate was 36 m off at closest and the flight failed (docs/performance.md)."""
    r = fly(tmp_path, "paper", "--faults", "miscalibrated", "--no-report")
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = [k for k, c in m["criteria"].items() if not c["ok"] and k != "min_realtime_factor"]
    assert not failed, (failed, r.stdout[-2000:], r.stderr[-2000:])
    # the estimates good to the paper's bound at both spheres, not only within its slack
    assert max(m["estimation_error_at_closest_m"]) < 10 * FT, m["estimation_error_at_closest_m"]
    faults = (tmp_path / "faults.csv").read_text()
    assert "mount_error" in faults
    with (tmp_path / "companion" / "tracks.csv").open() as f:
        tracks = list(csv.DictReader(f))
    # each sphere's track estimated the mount's error, (0, 1, 1) deg, to 0.2 deg per axis
    # (seen: within 0.03 deg)
    last = {row["track"]: row for row in tracks}
    assert len(last) == 2, sorted(last)
    for tid, row in last.items():
        for axis, truth in (("roll", 0.0), ("pitch", 1.0), ("yaw", 1.0)):
            est = math.degrees(float(row[f"mount_{axis}_rad"]))
            assert est == pytest.approx(truth, abs=0.2), f"track {tid} mount {axis}: {est:.3f} deg"


class _Stopped(Exception):
    """Raised by the test's spawn: the flight goes no further than its first process."""


def test_an_earlier_flights_restart_request_and_checkpoint_do_not_act_on_this_one(tmp_path):
    """A flight into a run directory an earlier flight used (a campaign's retry, a user
    flying again into one --out) must not find that flight's restart request (the
    simulator's, which makes fly restart the companion at once), its track checkpoint
    (a restarted companion would take its tracks back) or its restarted companion's log:
    they are gone before the first process starts."""
    out = tmp_path / "run"
    (out / fly_mod.RESTART_LOG).mkdir(parents=True)
    (out / fly_mod.RESTART_LOG / "frames.csv").write_text("of the earlier flight")
    for name in (RESTART_REQUEST, fly_mod.COMPANION_STATE):
        (out / name).write_text("of the earlier flight")
    left: list[str] = []

    def spawn(cmd, out_f, env):
        left.extend(p.name for p in out.iterdir())
        raise _Stopped

    argv = ["paper", "--out", str(out), "--faults", "companion_restart", "--no-report"]
    with pytest.raises(_Stopped):
        fly_mod.main(argv, spawn=spawn)
    stale = {RESTART_REQUEST, fly_mod.COMPANION_STATE, fly_mod.RESTART_LOG} & set(left)
    assert left and not stale, f"left for the new flight: {sorted(stale)}"


def test_a_simulator_that_cannot_start_leaves_no_companion_running(tmp_path):
    """Starting the simulator fails (here: its spawn raises, as Popen does for a missing
    interpreter): the companion started before it is stopped and the error goes on."""
    started = []

    def spawn(cmd, out_f, env):
        if started:
            raise _Stopped
        started.append(fly_mod.spawn_process(cmd, out_f, env))
        return started[0]

    with pytest.raises(_Stopped):
        fly_mod.main(["paper", "--out", str(tmp_path / "run"), "--no-report"], spawn=spawn)
    assert started and started[0].poll() is not None, "the companion is still running"
