"""The simulator process of ``visavoid-sim fly``: ``serve`` plus recording.

    python -m sim.flights.fly_serve SCENARIO --record DIR [--seed N] [every serve option]

Runs exactly :class:`sim.flights.serve.Server` (the same vehicle, shim, links, camera
and lockstep as ``visavoid-sim serve``) and records, into DIR:

- ``truth.csv``: vehicle truth after every physics step (time s on the vehicle
  clock; position/velocity/acceleration in F_L NED, SI; roll/pitch/yaw rad;
  the shim's mode name; the wind at the vehicle, steady + turbulence, F_L NED m/s:
  zero for the point mass, which has no aerodynamics);
- ``camera_truth.csv``: per camera frame and obstacle (scenario order), what the
  renderer drew: the true distorted pixel projection of the centre, its image
  radius (px), whether it was drawn, occluded or cut by the border;
- ``obstacles.csv``: one row per sphere (obstacles in scenario order, ``index`` as in
  ``camera_truth.csv``'s ``obstacle``, then distractors): kind, name, radius (m), its
  centre at t = 0 of the vehicle clock and its constant velocity (F_L NED, m and m/s;
  zeros for a static one), so a moving obstacle's true trajectory, position + t *
  velocity, is known from the run directory alone (:func:`sim.flights.metrics.read_obstacles`);
- ``flight.tlog``: every MAVLink packet of the offboard link in both directions,
  each prefixed by its wall-clock time in µs (big-endian uint64), the format
  MAVProxy and pymavlink's ``mavlogdump.py`` read;
- ``flight.ulg``: the vehicle side as a PX4 ULog (:mod:`sim.flights.ulog`: PX4's topics
  vehicle_local_position, vehicle_global_position, vehicle_attitude, vehicle_status,
  trajectory_setpoint, vehicle_command, battery_status), readable by pyulog,
  PlotJuggler and Flight Review; vehicle_local_position is the truth at every step;
- ``faults.csv``: what was injected and when ([wind], [faults], presets; sim time s,
  fault, detail): the wind, each dropped or delayed frame, the exposure step, the mount
  error, the distractor boxes, the own-ship noise and bias, each dropped telemetry
  message, the offboard outage's start and end, the companion's kill and restart;
- ``serve_stats.json``: the run's counters (sim and wall time, frames, stalls), and each
  MAVLink link's (``links``: messages in/out, drops by reason).

Rows are written as they happen and flushed whenever the simulator waits (for
the companion in lockstep, for the wall clock in real time; at least once a
frame) and at exit, so a killed run leaves readable logs up to its last wait
without a write system call per physics step and MAVLink packet.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np

from sim.flights.fault_inject import FaultEvents
from sim.flights.faults import RESTART_REQUEST, parse_preset_list
from sim.flights.serve import CameraFrameSink, Server, build_parser, options_from_args
from sim.flights.ulog import VehicleULog
from sim.scenarios.scenario import ScenarioError, load_scenario
from sim.vehicle.base import VehicleTruth

TRUTH_COLUMNS = (
    "t_s", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s",
    "acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2", "roll_rad", "pitch_rad", "yaw_rad", "mode",
    "wind_n_m_s", "wind_e_m_s", "wind_d_m_s",
)  # fmt: skip
CAMERA_COLUMNS = (
    "seq", "t_s", "obstacle", "name", "u_px", "v_px", "radius_px", "range_m", "drawn",
    "occluded", "edge_cut", "in_front",
)  # fmt: skip

OBSTACLE_COLUMNS = (
    "index", "kind", "name", "radius_m", "pos_n_m", "pos_e_m", "pos_d_m",
    "vel_n_m_s", "vel_e_m_s", "vel_d_m_s",
)  # fmt: skip

FAULT_COLUMNS = ("t_s", "fault", "detail")

LOG_BUFFER_BYTES = 1 << 20  # rows between two flushes never fill it (no torn rows)


class _Csv:
    def __init__(self, path: Path, columns: tuple[str, ...]):
        self.f = open(path, "w", newline="", buffering=LOG_BUFFER_BYTES)  # closed in close()
        self.w = csv.writer(self.f)
        self.w.writerow(columns)
        self.f.flush()

    def row(self, values) -> None:
        self.w.writerow(values)

    def text_row(self, fields: list[str]) -> None:
        """A row of fields that need no CSV quoting (numbers, plain names): the bytes
        ``row`` writes, without the csv module's per-field work."""
        self.f.write(",".join(fields) + "\r\n")

    def flush(self) -> None:
        if not self.f.closed:
            self.f.flush()

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()


class Tlog:
    """A MAVLink telemetry log: [uint64 big-endian µs][raw packet] per packet."""

    def __init__(self, path: Path):
        self.f = open(path, "wb", buffering=LOG_BUFFER_BYTES)  # closed in close()

    def write(self, data: bytes) -> None:
        """Append one packet (or a datagram of packets) stamped with the wall clock
        (buffered: see :meth:`flush`)."""
        if self.f.closed:
            return
        self.f.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(data))

    def flush(self) -> None:
        """Write what is buffered to the file."""
        if not self.f.closed:
            self.f.flush()

    def close(self) -> None:
        """Close the file."""
        if not self.f.closed:
            self.f.close()


def record_link(link, tlog: Tlog) -> None:
    """Make ``link`` (a MavUdp) copy every packet it sends and receives to ``tlog``."""
    send, parse = link.send, link.parse_datagram

    def send_rec(msg) -> bool:
        ok = send(msg)
        if ok:
            tlog.write(link._sink.buf)
        return ok

    def parse_rec(data: bytes, addr=None):
        msgs = parse(data, addr)
        if msgs:
            tlog.write(data)
        return msgs

    link.send = send_rec
    link.parse_datagram = parse_rec


def write_obstacles(path: Path, scenario) -> None:
    """``obstacles.csv`` (module doc): each sphere's kind, name, radius (m), centre at t = 0
    of the vehicle clock (NED, m) and constant velocity (NED, m/s)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(OBSTACLE_COLUMNS)
        rows = [("obstacle", j, o) for j, o in enumerate(scenario.obstacles)]
        rows += [("distractor", j, o) for j, o in enumerate(scenario.distractors)]
        for kind, j, o in rows:
            p = [repr(float(x)) for x in o.position_ned_m]
            v = [repr(float(x)) for x in o.velocity_ned_m_s]
            w.writerow((j, kind, o.name, repr(float(o.radius_m)), *p, *v))


class RecordingCameraSink(CameraFrameSink):
    """The serve camera, also writing what each frame shows to ``camera_truth.csv``."""

    def __init__(self, scenario, addr, rng, table: _Csv, events: FaultEvents | None = None):
        super().__init__(scenario, addr, rng, events)
        self.table = table
        self.fx = float(self.cam.calibration.camera_matrix[0, 0])

    def rendered(self, seq: int, frame) -> None:
        """Record what rendered frame ``seq`` shows (before it is encoded and sent)."""
        t = frame.time_usec / 1e6
        for j, st in enumerate(frame.obstacle_truth()):
            r_px = math.tan(min(st.angular_radius_rad, 1.5)) * self.fx
            self.table.row(
                (seq, repr(t), j, st.name, repr(float(st.u_px)), repr(float(st.v_px)),
                 repr(r_px), repr(float(st.range_m)), int(st.drawn), int(st.occluded),
                 int(st.edge_cut), int(st.in_front))
            )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 after a clean stop, 2 on bad input."""
    ap = build_parser()
    ap.prog = "python -m sim.flights.fly_serve"
    ap.add_argument("--record", required=True, help="directory for the truth logs and tlog")
    ap.add_argument("--seed", type=int, help="override the scenario's seed")
    ap.add_argument("--faults", help="fault presets laid over the scenario (PRESET[,PRESET])")
    ap.add_argument(
        "--companion-pid",
        type=int,
        help="[faults] companion_kill_at_s: the companion process to kill (fly.py's)",
    )
    args = ap.parse_args(argv)
    try:
        presets = parse_preset_list(args.faults) if args.faults else ()
        scenario = load_scenario(args.scenario, faults=presets)
        if args.vehicle_model:
            scenario = dataclasses.replace(scenario, vehicle_model=args.vehicle_model)
        if args.seed is not None:
            scenario = dataclasses.replace(scenario, seed=int(args.seed))
        if args.home is not None:
            scenario = dataclasses.replace(scenario, home=args.home)
        opts = options_from_args(args, scenario)
    except (ScenarioError, ValueError) as e:
        print(f"fly_serve: {e}", file=sys.stderr)
        return 2
    out = Path(args.record)
    out.mkdir(parents=True, exist_ok=True)
    write_obstacles(out / "obstacles.csv", scenario)
    truth_t = _Csv(out / "truth.csv", TRUTH_COLUMNS)
    cam_t = _Csv(out / "camera_truth.csv", CAMERA_COLUMNS)
    faults_t = _Csv(out / "faults.csv", FAULT_COLUMNS)
    events = FaultEvents(lambda t, kind, detail: faults_t.row((repr(float(t)), kind, detail)))
    if scenario.wind.active:
        w = scenario.wind
        events.emit(
            0.0,
            "wind",
            f"{w.speed_m_s:.3f} m/s from {w.from_deg:g} deg, turbulence {w.turbulence}",
        )
    tlog = Tlog(out / "flight.tlog")
    rng = np.random.default_rng(scenario.seed)
    sink = (
        None
        if args.no_camera
        else RecordingCameraSink(scenario, args.camera_to, rng, cam_t, events)
    )
    try:
        server = Server(scenario, opts, frame_sink=sink, fault_events=events)
    except OSError as e:
        print(f"fly_serve: cannot bind: {e}", file=sys.stderr)
        return 1
    record_link(server.offboard, tlog)
    ulog = VehicleULog(out / "flight.ulg", server.shim)
    server.shim.on_command = ulog.command

    wind_of = getattr(server.vehicle, "wind_ned_m_s", None)
    still = ["0.0", "0.0", "0.0"]

    def on_step(tr: VehicleTruth) -> None:
        # once per physics step: plain floats (tolist) and repr, no per-field csv work
        vals = [tr.time_s, *tr.position_ned_m.tolist(), *tr.velocity_ned_m_s.tolist(),
                *tr.accel_ned_m_s2.tolist(), *tr.euler_rad]  # fmt: skip
        wind = list(map(repr, wind_of())) if wind_of is not None else still
        truth_t.text_row([*map(repr, vals), server.shim.mode.name, *wind])
        ulog.step(tr)

    on_step(server.vehicle.truth())
    server.step_hook = on_step

    def flush_logs() -> None:
        truth_t.flush()
        cam_t.flush()
        tlog.flush()
        ulog.flush()

    server.wait_hook = flush_logs
    server.companion_pid = args.companion_pid
    restart_request = out / RESTART_REQUEST

    def restart_hook() -> None:
        flush_logs()
        faults_t.flush()
        restart_request.write_text(f"{server.shim.now_s!r}\n")

    server.restart_hook = restart_hook
    print(server.describe(), flush=True)

    def on_signal(signum, _frame):
        server.stop()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    try:
        stats = server.run()
    finally:
        server.close()
        truth_t.close()
        cam_t.close()
        tlog.close()
        ulog.close()
        faults_t.close()
    record = dataclasses.asdict(stats)
    record["faults_injected"] = dict(events.counts)
    # each link's counters (messages in/out, every drop by reason)
    record["links"] = {n: dataclasses.asdict(lk.stats) for n, lk in server.links.items()}
    (out / "serve_stats.json").write_text(json.dumps(record, indent=1))
    print(server.summary(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
