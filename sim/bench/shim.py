"""``visavoid-sim bench shim``: what the autopilot shim costs, on loopback UDP.

1. Shim overhead per physics step: the serve loop's work around ``vehicle.step()``
   (reading the links, applying setpoints, mode logic, packing and sending every
   due stream message to a real UDP socket), timed step by step with the vehicle
   step itself timed separately for reference. The loop runs unpaced, in POSCTL
   and then in OFFBOARD with a setpoint arriving every 4th step.
2. MAVLink round trips against ``visavoid-sim serve --realtime`` (its own process)
   from a pymavlink client on 127.0.0.1: COMMAND_LONG -> COMMAND_ACK; TIMESYNC request ->
   reply; and setpoint in -> telemetry out (SET_POSITION_TARGET_LOCAL_NED followed by
   REQUEST_MESSAGE(POSITION_TARGET_LOCAL_NED), until the echo shows the new setpoint).

Prints median and p99 of each, in microseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import CommandClient, MavUdp
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from mavlink_bridge.units import US_PER_S
from sim.flights.serve import ServeOptions, Server
from sim.scenarios.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]


def _stats(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * US_PER_S
    return {
        "n": len(a),
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(np.mean(a)),
    }


def bench_overhead(scenario_name: str, steps: int) -> dict[str, dict[str, float]]:
    """Shim overhead per physics step (see module doc); returns stats by phase."""
    sc = load_scenario(scenario_name)
    # the telemetry goes to a real socket nobody reads (the kernel drops what
    # overflows), so no reader thread competes with the loop for the GIL
    sink = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191)
    opts = ServeOptions(
        lockstep=False,
        offboard_bind_port=0,
        offboard_remote=sink.local_address,
        gcs_bind_port=None,
    )
    server = Server(sc, opts, log=lambda s: None)
    sender = MavUdp(
        f"udpout:127.0.0.1:{server.offboard.local_address[1]}",
        source_system=1,
        source_component=191,
    )
    shim, veh = server.shim, server.vehicle
    out: dict[str, dict[str, float]] = {}
    try:
        for phase in ("posctl", "offboard"):
            shim_t, veh_t = [], []
            for k in range(steps):
                if phase == "offboard" and k % 4 == 0:
                    t_ms = shim.time_boot_ms
                    v = tuple(float(x) for x in veh.truth().velocity_ned_m_s)
                    sender.send(encode_setpoint(PositionTarget(t_ms, velocity_m_s=v)))
                    if k == 0:
                        time.sleep(0.001)
                        server.service()
                        shim.request_mode(px4.OFFBOARD)
                t0 = time.perf_counter()
                server.service()
                shim.before_step()
                t1 = time.perf_counter()
                truth = veh.step()
                t2 = time.perf_counter()
                shim.after_step(truth)
                t3 = time.perf_counter()
                shim_t.append((t1 - t0) + (t3 - t2))
                veh_t.append(t2 - t1)
            if phase == "offboard":
                assert shim.mode == px4.OFFBOARD, shim.mode
            out[f"shim_overhead_{phase}"] = _stats(shim_t)
            out[f"vehicle_step_{phase}"] = _stats(veh_t)
    finally:
        server.close()
        sender.close()
        sink.close()
    return out


def bench_round_trips(scenario_name: str, n: int) -> dict[str, dict[str, float]]:
    """Round trips against ``visavoid-sim serve --realtime`` as its own process."""
    sc = load_scenario(scenario_name)
    client = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim.cli",
            "serve",
            str(sc.source),
            "--realtime",
            "--offboard-port",
            "0",
            "--offboard-to",
            f"127.0.0.1:{client.local_address[1]}",
            "--no-gcs",
            "--no-camera",
        ],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out: dict[str, dict[str, float]] = {}
    try:
        if client.recv_match("HEARTBEAT", 20.0) is None:
            raise RuntimeError("no heartbeat from the server")
        cmd = CommandClient(client, timeout_s=1.0, retries=0)
        rtt = []
        for _ in range(n):
            t0 = time.perf_counter()
            cmd.command_long(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            rtt.append(time.perf_counter() - t0)
        out["command_to_ack"] = _stats(rtt)
        rtt = []
        for i in range(n):
            t0 = time.perf_counter()
            client.send(mavlink2.MAVLink_timesync_message(0, 1000 + i))
            m = client.recv_match("TIMESYNC", 1.0, lambda t, i=i: t.tc1 != 0 and t.ts1 == 1000 + i)
            if m is None:
                raise RuntimeError("TIMESYNC not answered")
            rtt.append(time.perf_counter() - t0)
        out["timesync_round_trip"] = _stats(rtt)
        v0 = (float(sc.start.velocity_ned_m_s[0]), 0.0, 0.0)
        for _ in range(5):
            client.send(encode_setpoint(PositionTarget(0, velocity_m_s=v0)))
            client.recv(0.02)
        if cmd.start_offboard().result != px4.MAV_RESULT_ACCEPTED:
            raise RuntimeError("OFFBOARD refused")
        rtt = []
        req = mavlink2.MAVLink_command_long_message(
            1, 1, px4.MAV_CMD_REQUEST_MESSAGE, 0, 85, 0, 0, 0, 0, 0, 0
        )
        for i in range(n):
            vx = v0[0] + 0.001 * (i % 100)
            t0 = time.perf_counter()
            client.send(encode_setpoint(PositionTarget(0, velocity_m_s=(vx, 0.0, 0.0))))
            client.send(req)
            m = client.recv_match(
                "POSITION_TARGET_LOCAL_NED", 1.0, lambda p, vx=vx: abs(p.vx - vx) < 1e-4
            )
            if m is None:
                raise RuntimeError("setpoint echo not seen")
            rtt.append(time.perf_counter() - t0)
        out["setpoint_to_telemetry"] = _stats(rtt)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        client.close()
    return out


def main(argv: list[str] | None = None) -> int:
    """``visavoid-sim bench shim [--scenario paper] [--steps N] [--round-trips N]``."""
    ap = argparse.ArgumentParser(prog="visavoid-sim bench shim", description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper", help="scenario name or file (vehicle model)")
    ap.add_argument("--steps", type=int, default=6000, help="physics steps per phase")
    ap.add_argument("--round-trips", type=int, default=500, help="samples per round trip")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.steps < 10 or args.round_trips < 10:
        print("bench shim: --steps and --round-trips must be >= 10")
        return 2
    res = bench_overhead(args.scenario, args.steps)
    res.update(bench_round_trips(args.scenario, args.round_trips))
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    sc = load_scenario(args.scenario)
    print(
        f"bench shim: scenario {sc.name!r} ({sc.vehicle_model}), physics {sc.sim.physics_hz:g} Hz, "
        "loopback UDP"
    )
    print(f"{'what':34s} {'n':>6s} {'median us':>10s} {'p99 us':>10s}")
    for k, s in res.items():
        print(f"{k:34s} {s['n']:6d} {s['median_us']:10.1f} {s['p99_us']:10.1f}")
    return 0
