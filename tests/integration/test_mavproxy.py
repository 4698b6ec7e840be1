"""MAVProxy (PyPI) on serve's GCS link sees the vehicle and its mode, run
non-interactively: it exits by itself (``repeat add 2.5 exit`` with requireexit)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from mavlink_bridge import px4
from tests.integration.test_serve import Serve
from tests.shim_helpers import Client, write_scenario

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")


def test_mavproxy_sees_vehicle_and_mode_on_gcs_link(tmp_path):
    path = write_scenario(tmp_path, model="jsbsim", velocity_m_s=(2.0, 0.0, 0.0))
    client = Client()
    gcs_port = Client()  # just to reserve a free port number for MAVProxy
    port = gcs_port.address[1]
    gcs_port.close()
    srv = Serve(
        [
            str(path),
            "--realtime",
            "--offboard-port",
            "0",
            "--offboard-to",
            f"127.0.0.1:{client.address[1]}",
            "--gcs-port",
            "0",
            "--gcs-to",
            f"127.0.0.1:{port}",
            "--no-camera",
        ]
    )
    try:
        srv.read_until("GCS link", 20.0)
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 5.0)
        # the companion side puts the vehicle in Hold; the GCS must show it
        assert client.cmd.hold().result == px4.MAV_RESULT_ACCEPTED
        env = dict(os.environ, HOME=str(tmp_path))
        res = subprocess.run(
            [
                MAVPROXY,
                f"--master=udpin:127.0.0.1:{port}",
                "--non-interactive",
                f"--state-basedir={tmp_path / 'mavproxy'}",
                "--default-modules=mode,misc",
                "--cmd=set requireexit True; repeat add 2.5 exit",
            ],
            capture_output=True,
            text=True,
            timeout=30,
            env=env,
            cwd=tmp_path,
        )
        out = res.stdout + res.stderr
        assert "Detected vehicle 1:1" in out, out
        assert "ARMED" in out
        assert "Mode LOITER" in out, out  # PX4's AUTO.LOITER as pymavlink names it
        assert "Traceback" not in out
        rc, text, err = srv.stop(signal.SIGTERM)
        assert rc == 0, err
        assert "gcs: in " in text
    finally:
        srv.kill()
        client.close()
