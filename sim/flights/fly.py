"""``visavoid-sim fly SCENARIO --out DIR [--seed N] [--realtime]``: one flight end to end.

Starts two processes that talk only over real UDP on 127.0.0.1, as a vehicle and
its companion computer would:

1. the simulator, ``python -m sim.flights.fly_serve`` (= ``visavoid-sim serve`` plus
   recording of the truth, the camera truth and the MAVLink .tlog), lockstep by
   default with the scenario's modelled processing latency (``sim.latency_s``);
2. the companion, ``python -m visavoid.cli run`` with the scenario's mission.

Ports are OS-assigned free ports, so flights can run side by side and never
touch PX4's 14540/14550/14580. The flight ends when the companion has handed
the vehicle back (mission done) or the scenario's ``sim.duration_s`` is flown;
both processes are then stopped (SIGTERM, a clean stop). Into DIR go
``metrics.json`` (``sim/flights/metrics.py``; units under its ``units`` key),
``truth.csv``, ``camera_truth.csv``, ``flight.tlog``, the companion log
``companion/*.csv``, both processes' output (``serve.out``, ``companion.out``),
the figures ``figures/*.png`` and ``report.html``.

The run-in (decision): the paper's vehicle flies to X0 at V0 and only then
switches avoidance on. A scenario here starts airborne, trimmed at X0 with V0
(the shim keeps that velocity in POSCTL); the companion's avoidance runs from
its first frame and it switches the vehicle to OFFBOARD two frames (67 ms) in
(in the pipelined lockstep the switch takes effect at the next frame, 100 ms),
so "avoidance on at X0" holds to within a few centimetres.

Before anything flies the scenario is loaded and the mission and calibration
are checked by the companion itself (``visavoid run --check``): a wrong key, a
missing file or a bad unit is reported naming it, and the exit code is 2.
Exit 0 iff every pass criterion of the scenario holds (and the mission completed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from mavlink_bridge.units import M_TO_FT
from sim.flights.faults import RESTART_REQUEST, PresetError, parse_preset_list
from sim.flights.procs import die_with_parent
from sim.scenarios.scenario import ScenarioError, load_scenario

EXIT_PASS, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
STARTUP_TIMEOUT_S = 30.0


def free_udp_port() -> int:
    """An OS-assigned free UDP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _versions() -> dict:
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    try:  # the project itself: from the installed metadata, else pyproject (source tree)
        out["project"] = metadata.version("visavoid")
    except metadata.PackageNotFoundError:
        import tomllib

        pp = Path(__file__).resolve().parents[2] / "pyproject.toml"
        out["project"] = (
            tomllib.loads(pp.read_text())["project"]["version"] if pp.exists() else None
        )
    for pkg in ("numpy", "opencv-python-headless", "pymavlink", "jsbsim"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _clean(x):
    """NaN/inf -> None so metrics.json is strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


def _stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return int(proc.returncode)


def build_parser() -> argparse.ArgumentParser:
    """The ``fly`` command line."""
    ap = argparse.ArgumentParser(prog="visavoid-sim fly", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="built-in name (e.g. paper) or a .toml path")
    ap.add_argument("--out", required=True, help="run directory (created)")
    ap.add_argument("--seed", type=int, help="override the scenario's seed")
    ap.add_argument("--realtime", action="store_true", help="pace to the wall clock")
    ap.add_argument("--vehicle-model", choices=("jsbsim", "point_mass"), help="override model")
    ap.add_argument("--mission", help="companion mission file (default: the scenario's)")
    ap.add_argument("--no-report", action="store_true", help="metrics only, no figures")
    ap.add_argument(
        "--report-if-failed",
        action="store_true",
        help="draw the report only if the flight failed (campaigns: a failed flight's page)",
    )
    ap.add_argument(
        "--kill-companion-at-s",
        type=float,
        help="(test) SIGKILL the companion after this much simulated time",
    )
    ap.add_argument(
        "--signing-key",
        help="MAVLink 2 signing key file for both sides (serve and run --signing-key)",
    )
    ap.add_argument("--timeout-s", type=float, default=900.0, help="wall-clock limit")
    ap.add_argument(
        "--lockstep-spin-ms",
        type=float,
        help="the simulator's poll before it blocks for a setpoint (serve --lockstep-spin-ms; "
        "default serve's): 0 leaves the core to other flights of a campaign",
    )
    ap.add_argument(
        "--faults",
        help="fault presets (sim/scenarios/faults/*.toml) laid over the scenario's [wind] "
        "and [faults]: PRESET[,PRESET]",
    )
    return ap


def spin_ms_error(spin_ms: float | None) -> str | None:
    """What is wrong with a ``--lockstep-spin-ms`` value (ms; None: not given), or None.
    ``fly`` and ``campaign`` both refuse a bad one before anything flies."""
    if spin_ms is None or (math.isfinite(spin_ms) and spin_ms >= 0):
        return None
    return f"--lockstep-spin-ms {spin_ms!r}: not a number >= 0"


def spawn_process(cmd: list[str], out, env: dict) -> subprocess.Popen:
    """Start one of the flight's two processes (``cmd``, output to the file ``out``); it
    dies with this process (sim.flights.procs). ``sim.flights.warm`` passes resident ones
    instead."""
    return subprocess.Popen(
        cmd, stdout=out, stderr=subprocess.STDOUT, env=env, preexec_fn=die_with_parent
    )


def run_check(cmd: list[str]) -> tuple[int, str]:
    """Run the companion's ``--check`` -> (exit code, its output)."""
    r = subprocess.run(cmd, capture_output=True, text=True)
    return r.returncode, r.stderr or r.stdout


def main(argv: list[str] | None = None, *, spawn=spawn_process, check=run_check) -> int:
    """``visavoid-sim fly``; returns 0 iff the scenario's pass criteria hold. ``spawn``,
    ``check``: how the two processes and the mission check run (default: fresh
    subprocesses; ``sim.flights.warm`` keeps resident interpreters across flights)."""
    args = build_parser().parse_args(argv)
    if (bad := spin_ms_error(args.lockstep_spin_ms)) is not None:
        print(f"visavoid-sim fly: {bad}", file=sys.stderr)
        return EXIT_USAGE
    try:
        # a campaign's arm "a+b" flies a and b together, as "a,b" does
        presets = parse_preset_list(args.faults.replace("+", ",")) if args.faults else ()
        scenario = load_scenario(args.scenario, faults=presets)
    except (ScenarioError, PresetError) as e:
        print(f"visavoid-sim fly: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.vehicle_model:
        scenario = dataclasses.replace(scenario, vehicle_model=args.vehicle_model)
    seed = scenario.seed if args.seed is None else int(args.seed)
    mission = Path(args.mission) if args.mission else scenario.mission
    if mission is None:
        print(f"visavoid-sim fly: {scenario.source}: key 'mission': missing", file=sys.stderr)
        return EXIT_USAGE
    if not mission.is_file():
        print(f"visavoid-sim fly: mission file not found: {mission}", file=sys.stderr)
        return EXIT_USAGE
    py = sys.executable
    chk_cmd = [py, "-m", "visavoid.cli", "run", "--check", "--mission", str(mission)]
    chk_rc, chk_text = check(chk_cmd)
    if chk_rc != 0:
        sys.stderr.write(chk_text)
        return EXIT_USAGE

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    clear_controls(out)
    comp_dir = out / "companion"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    key = ["--signing-key", str(Path(args.signing_key).resolve())] if args.signing_key else []
    restart = scenario.faults.companion_kill_at_s is not None
    t_wall0 = time.monotonic()
    # the ports are free when picked, but another flight may take one before our processes
    # bind it: then both are stopped and started again on new ports (START_ATTEMPTS)
    for attempt in range(1, START_ATTEMPTS + 1):
        p_sim, p_comp, p_cam = free_udp_port(), free_udp_port(), free_udp_port()
        comp_cmd = [
            py, "-m", "visavoid.cli", "run",
            "--mavlink", f"udpin:127.0.0.1:{p_comp}",
            "--camera", f"sim:127.0.0.1:{p_cam}",
            "--mission", str(mission),
            "--log", str(comp_dir),
            # the tracks' checkpoint: a restarted companion ([faults] companion_kill_at_s)
            # takes them back (visavoid.companion.checkpoint)
            "--state", str(out / COMPANION_STATE),
        ]  # fmt: skip
        comp_cmd += key
        sim_cmd = [
            py, "-m", "sim.flights.fly_serve", str(scenario.source),
            "--realtime" if args.realtime else "--lockstep",
            "--offboard-port", str(p_sim), "--offboard-to", f"127.0.0.1:{p_comp}",
            "--no-gcs", "--camera-to", f"127.0.0.1:{p_cam}",
            "--duration-s", str(scenario.sim.duration_s),
            "--vehicle-model", scenario.vehicle_model,
            "--seed", str(seed), "--record", str(out),
        ]  # fmt: skip
        sim_cmd += key
        if args.lockstep_spin_ms is not None:
            sim_cmd += ["--lockstep-spin-ms", repr(args.lockstep_spin_ms)]
        if presets:
            sim_cmd += ["--faults", ",".join(presets)]
        comp_out = open(out / "companion.out", "w")
        sim_out = open(out / "serve.out", "w")
        # both die with this process (sim.flights.procs): a killed campaign worker leaves
        # no orphans
        comp = sim = None
        try:
            comp = _start_companion(comp_cmd, comp_out, out / "companion.out", env, spawn)
            if not _port_was_taken(comp, out / "companion.out"):
                if restart:  # the simulator kills it at that sim time, and asks for it again
                    sim_cmd += ["--companion-pid", str(comp.pid)]
                sim = spawn(sim_cmd, sim_out, env)
                _wait_for_line(sim, out / "serve.out", SIM_BOUND)
                if not _port_was_taken(sim, out / "serve.out"):
                    break
        except BaseException:  # the simulator could not start: no companion left running
            _stop_and_close((sim, comp), (comp_out, sim_out))
            raise
        _stop_and_close((sim, comp), (comp_out, sim_out))
        if attempt == START_ATTEMPTS:
            print(f"visavoid-sim fly: no free ports in {attempt} attempts", file=sys.stderr)
            return EXIT_FAIL
        print(f"visavoid-sim fly: a port was taken; starting again ({attempt + 1})", flush=True)
    assert sim is not None
    print(f"visavoid-sim fly: {scenario.name} (seed {seed}) -> {out}", flush=True)
    killed = False
    restarted: subprocess.Popen | None = None
    comp2_out = None
    first_rc: int | None = None
    try:
        while time.monotonic() - t_wall0 < args.timeout_s:
            if restart and restarted is None and (out / RESTART_REQUEST).exists():
                first_rc = _stop(comp)
                comp2_out = open(out / "companion_restart.out", "w")
                cmd2 = [*comp_cmd]
                cmd2[cmd2.index("--log") + 1] = str(out / RESTART_LOG)
                restarted = _start_companion(
                    cmd2, comp2_out, out / "companion_restart.out", env, spawn
                )
                comp = restarted
            if sim.poll() is not None:
                break
            # the first companion killed by the simulator ([faults]): wait for its restart;
            # one that ended by itself (mission done, handed over) ends the flight as usual
            rc = comp.poll()
            awaiting_restart = restart and restarted is None and rc == -signal.SIGKILL
            if rc is not None and not awaiting_restart:
                break
            if args.kill_companion_at_s is not None and not killed:
                t_now = _last_truth_time(out / "truth.csv")
                if t_now >= args.kill_companion_at_s:
                    comp.kill()
                    killed = True
                    # let the vehicle fly on without its companion: the offboard-loss rule
                    _run_on(sim, out / "truth.csv", t_now + 3.0, deadline_s=60.0)
                    break
            time.sleep(0.02)
    finally:
        comp_rc = _stop(comp)
        sim_rc = _stop(sim)
        comp_out.close()
        sim_out.close()
        if comp2_out is not None:
            comp2_out.close()
    wall = time.monotonic() - t_wall0
    if restarted is not None:  # one companion log for the metrics: the restart's appended
        merge_restart_log(comp_dir, out / RESTART_LOG)

    from mavlink_bridge.complog_schema import read_csv_columns as read_csv
    from sim.flights.metrics import METRIC_UNITS, compute_metrics

    truth = read_csv(out / "truth.csv")
    cam_truth = read_csv(out / "camera_truth.csv") if (out / "camera_truth.csv").exists() else {}
    if not truth or len(truth.get("t_s", ())) < 2:
        print("visavoid-sim fly: the simulator recorded no flight; see serve.out", file=sys.stderr)
        return EXIT_FAIL
    try:
        stats = json.loads((out / "serve_stats.json").read_text())
        flight_wall = float(stats["flight_wall_s"])
        stalls = int(stats["lockstep_stalls"])
        waited = float(stats["flight_lockstep_wait_s"])
    except (OSError, ValueError, KeyError):
        stats, flight_wall, stalls, waited = {}, wall, -1, math.nan
    m = compute_metrics(scenario, truth, cam_truth, comp_dir, mission, flight_wall)
    if args.realtime:  # paced to the wall clock: the real-time factor is 1 by design
        m["criteria"].pop("min_realtime_factor", None)
    m["mission_completed"] = comp_rc == 0 and not killed
    if not killed:
        m["criteria"]["mission_completed"] = {
            "limit": True,
            "value": m["mission_completed"],
            "ok": m["mission_completed"],
        }
    m["passed"] = all(c["ok"] for c in m["criteria"].values())
    m.update(
        seed=seed,
        scenario=scenario.name,
        vehicle_model=scenario.vehicle_model,
        lockstep=not args.realtime,
        latency_s=scenario.sim.latency_s,
        lockstep_stalls=stalls,
        lockstep_wait_s=waited,
        companion_exit_code=comp_rc,
        vehicle_link_stats=stats.get("links", {}),
        serve_exit_code=sim_rc,
        companion_killed=killed,
        companion_restarted=restarted is not None,
        first_companion_exit_code=first_rc,
        fault_presets=list(presets),
        faults_injected=stats.get("faults_injected", {}),
        wind={
            "speed_m_s": scenario.wind.speed_m_s,
            "from_deg": scenario.wind.from_deg,
            "turbulence": scenario.wind.turbulence,
        },
        final_mode=str(truth["mode"][-1]) if "mode" in truth else None,
        versions=_versions(),
        units=METRIC_UNITS,
    )
    m["ztest_threshold"] = _mission_ztest(mission)
    (out / "metrics.json").write_text(json.dumps(_clean(m), indent=1))
    if not args.no_report and (not args.report_if_failed or not m["passed"]):
        from sim.flights.report import write_report

        page = write_report(out, scenario, truth, cam_truth, m, mission)
        print(f"visavoid-sim fly: report {page}", flush=True)
    _summary(m, out)
    return EXIT_PASS if m["passed"] else EXIT_FAIL


def _stop_and_close(procs, files) -> None:
    """Stop each process of ``procs`` that was started (None: not), close ``files``."""
    for proc in procs:
        if proc is not None:
            _stop(proc)
    for f in files:
        f.close()


def _start_companion(
    cmd: list[str], out_f, out_path: Path, env: dict, spawn=None
) -> subprocess.Popen:
    """Start the companion (with ``spawn``, default :func:`spawn_process`); return once it
    has bound its ports (its 'mission' line)."""
    proc = (spawn or spawn_process)(cmd, out_f, env)
    # the companion binds its MAVLink and camera ports before the simulator sends
    _wait_for_line(proc, out_path, "visavoid run: mission")
    return proc


def _wait_for_line(proc, out_path: Path, line: str) -> None:
    """Return once ``proc``'s output ``out_path`` says ``line`` or ``proc`` has ended,
    STARTUP_TIMEOUT_S at most."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        if line in out_path.read_text():
            return
        time.sleep(0.05)


#: tries at starting the two processes, each on newly picked ports (fly's main)
START_ATTEMPTS = 3
#: the simulator's line once its offboard port is bound (Server.describe)
SIM_BOUND = "offboard link: bound"
#: what a process that could not bind its port says (errno EADDRINUSE)
PORT_TAKEN = "Address already in use"


def _port_was_taken(proc, out_path: Path) -> bool:
    """Whether ``proc`` ended at start-up because a port it was given was taken (its
    output ``out_path`` says PORT_TAKEN)."""
    return proc.poll() is not None and PORT_TAKEN in out_path.read_text()


#: the restarted companion's log directory ([faults] companion_kill_at_s)
RESTART_LOG = "companion_restart"
#: the companion's track checkpoint in a run directory (``visavoid run --state``)
COMPANION_STATE = "companion_state.json"
#: track ids of the restarted companion are shifted by this in the merged log
RESTART_TRACK_OFFSET = 1000


def clear_controls(out: Path) -> None:
    """Remove what an earlier flight into the run directory ``out`` left for the
    processes to act on: its restart request (RESTART_REQUEST, which would restart this
    flight's companion at once), its track checkpoint (COMPANION_STATE) and its restarted
    companion's log (RESTART_LOG)."""
    (out / RESTART_REQUEST).unlink(missing_ok=True)
    (out / COMPANION_STATE).unlink(missing_ok=True)
    shutil.rmtree(out / RESTART_LOG, ignore_errors=True)


def merge_restart_log(comp_dir: Path, restart_dir: Path) -> None:
    """Append the restarted companion's log tables to the first one's (same columns), its
    track ids shifted by RESTART_TRACK_OFFSET so that they name other tracks."""
    import csv

    for src in sorted(restart_dir.glob("*.csv")):
        dst = comp_dir / src.name
        with open(src, newline="") as f:
            rows = list(csv.reader(f))
        if not rows or not dst.exists():
            continue
        header, body = rows[0], rows[1:]
        with open(dst, newline="") as f:
            if next(csv.reader(f), None) != header:
                continue
        cols = [i for i, c in enumerate(header) if c in ("track", "critical_track")]
        for r in body:
            for i in cols:
                if i < len(r):
                    try:
                        v = int(float(r[i]))
                    except ValueError:
                        continue
                    if v >= 0:
                        r[i] = str(v + RESTART_TRACK_OFFSET)
        with open(dst, "a", newline="") as f:
            csv.writer(f).writerows(body)


def _mission_ztest(mission: Path) -> float:
    import tomllib

    try:
        return float(
            tomllib.loads(mission.read_text()).get("avoidance", {}).get("ztest_threshold", 3.0)
        )
    except (OSError, ValueError):
        return 3.0


def _last_truth_time(path: Path) -> float:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            n = f.tell()
            f.seek(max(0, n - 4096))
            lines = f.read().decode(errors="replace").strip().splitlines()
        for line in reversed(lines):
            try:
                return float(line.split(",")[0])
            except ValueError:
                continue
    except OSError:
        pass
    return -math.inf


def _run_on(sim: subprocess.Popen, truth_path: Path, until_s: float, deadline_s: float) -> None:
    t0 = time.monotonic()
    while sim.poll() is None and time.monotonic() - t0 < deadline_s:
        if _last_truth_time(truth_path) >= until_s:
            return
        time.sleep(0.05)


def _summary(m: dict, out: Path) -> None:
    ft = M_TO_FT
    seps = ", ".join(f"{x:.1f} m ({x * ft:.0f} ft)" for x in m["min_separation_m"])
    est = ", ".join(
        "—" if x is None or not math.isfinite(x) else f"{x:.2f} m ({x * ft:.1f} ft)"
        for x in m["estimation_error_at_closest_m"]
    )
    print(
        f"  min separation: {seps}\n"
        f"  waypoint miss: {m['waypoint_miss_m']:.2f} m; final error: "
        f"{m['final_position_error_m']:.2f} m\n"
        f"  estimation error at closest: {est}\n"
        f"  association errors: {m['association_errors']}; real-time factor: "
        f"{m['realtime_factor']:.1f}; companion latency median "
        f"{m['companion_latency_ms']['median']:.2f} ms\n"
        f"  {'PASSED' if m['passed'] else 'FAILED'} "
        f"({', '.join(k for k, c in m['criteria'].items() if not c['ok']) or 'all criteria'})"
        f"; metrics {out / 'metrics.json'}",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
