"""The flight recorder's flight.ulg: PX4 ULog read back with pyulog.

The recorder (``python -m sim.flights.fly_serve``, what ``visavoid-sim fly`` runs) flies a short
point-mass flight in real time at 4x; a pymavlink client on loopback sends it one
command. pyulog must read the file, find PX4's topics, and vehicle_local_position must
be truth.csv to 1 mm at the same timestamps.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from pyulog import ULog

from mavlink_bridge import px4
from sim.flights.ulog import TOPICS
from tests.shim_helpers import Client, write_scenario

REPO = Path(__file__).resolve().parents[2]


def test_flight_ulg_reads_back_with_pyulog_and_matches_truth(tmp_path):
    path = write_scenario(tmp_path, velocity_m_s=(3.0, -1.0, 0.5), position_m=(0.0, 0.0, -30.0))
    out = tmp_path / "run"
    client = Client()
    cmd = [
        sys.executable, "-m", "sim.flights.fly_serve", str(path), "--realtime", "--speed", "4",
        "--duration-s", "6", "--offboard-port", "0",
        "--offboard-to", f"127.0.0.1:{client.address[1]}", "--no-gcs", "--no-camera",
        "--record", str(out),
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 20.0)
        assert hb is not None, "no heartbeat from the recorder"
        ack = client.cmd.command_long(px4.MAV_CMD_REQUEST_MESSAGE, 148.0)  # AUTOPILOT_VERSION
        assert ack is not None
        _, err = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
        client.close()
    assert proc.returncode == 0, err
    ulog = ULog(str(out / "flight.ulg"))
    topics = {d.name: d.data for d in ulog.data_list}
    assert set(TOPICS) - {"trajectory_setpoint"} <= set(topics), sorted(topics)
    vc = topics["vehicle_command"]
    assert px4.MAV_CMD_REQUEST_MESSAGE in vc["command"].tolist()
    assert topics["vehicle_status"]["arming_state"][-1] == 2  # armed (airborne start)
    # vehicle_local_position = truth.csv at the same timestamps, to 1 mm
    with open(out / "truth.csv") as f:
        rows = list(csv.DictReader(f))
    truth = {round(float(r["t_s"]) * 1e6): r for r in rows}
    lp = topics["vehicle_local_position"]
    assert len(lp["timestamp"]) == len(rows) and len(rows) > 500
    err_m = 0.0
    for k, t_us in enumerate(lp["timestamp"].tolist()):
        r = truth[t_us]
        got = np.array([lp["x"][k], lp["y"][k], lp["z"][k]], dtype=float)
        want = np.array([float(r["pos_n_m"]), float(r["pos_e_m"]), float(r["pos_d_m"])])
        err_m = max(err_m, float(np.abs(got - want).max()))
    assert err_m < 1e-3, err_m
    # it moved: the comparison is not of a vehicle at rest
    assert lp["x"][-1] - lp["x"][0] > 10.0
    gp = topics["vehicle_global_position"]
    assert abs(gp["alt"][-1] - (100.0 - lp["z"][-1])) < 1.0
