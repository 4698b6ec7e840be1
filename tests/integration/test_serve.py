"""``visavoid-sim serve`` as a process: prints where to connect, streams at PX4's rates
paced to the wall clock, sends camera frames, stops cleanly on SIGTERM / Ctrl-C."""

from __future__ import annotations

import itertools
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.framestream import unpack_datagram
from sim.autopilot.shim import ONBOARD_RATES_HZ
from sim.flights.serve import main as serve_main
from tests.shim_helpers import Client, write_scenario

REPO = Path(__file__).resolve().parents[2]


class Serve:
    """``python -m sim.cli serve ARGS`` from the repo root; stdout read by a thread."""

    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "serve", *args],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.out: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.out.append(line)
            self.lines.put(line.rstrip("\n"))

    def read_until(self, needle: str, timeout_s: float) -> list[str]:
        """stdout lines up to and including the first containing ``needle``."""
        got: list[str] = []
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            got.append(line)
            if needle in line:
                return got
        raise AssertionError(f"{needle!r} not printed; got {got}")

    def stop(self, sig: int) -> tuple[int, str, str]:
        """Send ``sig``; wait for exit -> (returncode, stdout, stderr)."""
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError("serve did not stop on the signal") from None
        self.reader.join(5)
        err = self.proc.stderr.read()
        self._close()
        return self.proc.returncode, "".join(self.out), err

    def _close(self) -> None:
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None and not f.closed:
                f.close()

    def kill(self) -> None:
        """Make sure the process is gone and its pipes closed."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.reader.join(5)
        self._close()


def test_serve_rates_pacing_camera_and_sigterm(tmp_path):
    path = write_scenario(tmp_path, model="jsbsim", velocity_m_s=(5.0, 0.0, 0.0))
    client = Client()
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    cam.bind(("127.0.0.1", 0))
    gcs = Client()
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
            f"127.0.0.1:{gcs.address[1]}",
            "--camera-to",
            f"127.0.0.1:{cam.getsockname()[1]}",
        ]
    )
    try:
        lines = srv.read_until("GCS link", 20.0)
        text = "\n".join(lines)
        assert "offboard link: bound 127.0.0.1:" in text
        assert f"sending to 127.0.0.1:{client.address[1]}" in text
        assert f"udpin:0.0.0.0:{client.address[1]}" in text
        assert "real time" in text and "jsbsim" in text
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
        client.pump(0.5)
        client.log.clear()
        frames: list[tuple[float, int]] = []
        t0 = time.monotonic()
        window = 6.5
        while time.monotonic() - t0 < window:
            for m in client.link.recv(0.005):
                client.record(m)
            while select.select([cam], [], [], 0)[0]:
                data = cam.recv(65535)
                h, _ = unpack_datagram(data)
                if h.frag_index == 0:
                    frames.append((time.monotonic(), h.time_usec))
        # each stream's rate on the vehicle's clock (PX4's rates are its own): a message is
        # stamped with its time_boot_ms, or that of the last message before it (ATTITUDE's
        # come at 100 Hz); receive times on a busy machine bunch after a stall (seen: a
        # 0.5 Hz stream measured at 0.55 Hz over its four messages)
        times: dict[str, list[float]] = {}
        wall_sim: list[tuple[float, float]] = []
        sim_s = None
        for t, m in client.log:
            if hasattr(m, "time_boot_ms"):
                sim_s = m.time_boot_ms / 1000.0
                wall_sim.append((t, sim_s))
            if sim_s is not None:
                times.setdefault(m.get_type(), []).append(sim_s)
        for name, hz in ONBOARD_RATES_HZ.items():
            ts = times.get(name, [])
            assert len(ts) >= 3, (name, len(ts))
            rate = (len(ts) - 1) / (ts[-1] - ts[0])
            assert abs(rate / hz - 1.0) <= 0.10, f"{name}: {rate:.2f} Hz, PX4 {hz} Hz"
        # the sim clock runs with the wall clock (within 5 %): the median over the stamps one
        # second of sim time apart, which one stall of the host (the sim's, which it gives
        # up past REALTIME_MAX_LAG_S, or this client's) does not move
        wall, sim = np.array(wall_sim).T
        k = int(np.searchsorted(sim, sim[0] + 1.0))
        ratios = (sim[k:] - sim[:-k]) / np.maximum(wall[k:] - wall[:-k], 1e-3)
        sim_rate = float(np.median(ratios))
        assert abs(sim_rate - 1.0) <= 0.05, sim_rate
        # camera frames at the scenario's 30 Hz of sim time (stamped on the sim clock)
        assert len(frames) > 100
        f_rate = (len(frames) - 1) / ((frames[-1][1] - frames[0][1]) / 1e6)
        assert abs(f_rate / 30.0 - 1.0) <= 0.10, f_rate
        # capture times are whole frame periods of sim time apart (UDP may drop a frame)
        dt_us = [b[1] - a[1] for a, b in itertools.pairwise(frames)]
        assert all(abs(d - round(d / 33333.33) * 33333.33) <= 1 for d in dt_us), dt_us
        assert sum(d <= 33334 for d in dt_us) >= 0.95 * len(dt_us)
        # the GCS link sees the vehicle too
        assert gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
        rc, out, err = srv.stop(signal.SIGTERM)
        assert rc == 0, err
        assert "serve done:" in out
    finally:
        srv.kill()
        client.close()
        gcs.close()
        cam.close()


def test_serve_lockstep_waits_and_ctrl_c_stops(tmp_path):
    path = write_scenario(tmp_path, lockstep=True)
    client = Client()
    srv = Serve(
        [
            str(path),
            "--offboard-port",
            "0",
            "--offboard-to",
            f"127.0.0.1:{client.address[1]}",
            "--no-gcs",
            "--no-camera",
        ]
    )
    try:
        text = "\n".join(srv.read_until("camera", 20.0))
        assert "lockstep" in text and "camera: off" in text
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 5.0)
        assert hb is not None
        rc, out, err = srv.stop(signal.SIGINT)
        assert rc == 0, err
        assert "serve done: sim 0.00 s" in out  # never started: no packet arrived
        assert "Traceback" not in err
    finally:
        srv.kill()
        client.close()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["no_such_scenario"], "unknown scenario"),
        (["paper", "--latency-s", "nan"], "--latency-s"),
        (["paper", "--com-of-loss-t", "0"], "--com-of-loss-t"),
    ],
)
def test_serve_bad_arguments_fail_clearly(args, needle, capsys):
    assert serve_main(args) == 2
    assert needle in capsys.readouterr().err


def test_serve_bad_signing_key_file_fails_clearly(tmp_path, capsys):
    key = tmp_path / "key.txt"
    key.write_text("not a key")
    assert serve_main(["paper", "--signing-key", str(key), "--no-camera"]) == 2
    assert "signing key" in capsys.readouterr().err


def test_serve_reports_a_failing_simulation_and_exits_1(tmp_path, monkeypatch, capsys):
    """A vehicle that fails mid-flight (e.g. a diverged FDM) stops serve with a clear
    message and exit code 1, links closed, summary printed."""
    import sim.vehicle.factory

    real = sim.vehicle.factory.make_vehicle

    class Failing:
        def __init__(self, v):
            self.v, self.n = v, 0
            self.physics_hz = v.physics_hz

        def __getattr__(self, name):
            return getattr(self.v, name)

        def step(self):
            self.n += 1
            if self.n > 30:
                raise FloatingPointError("state went non-finite")
            return self.v.step()

    monkeypatch.setattr(sim.vehicle.factory, "make_vehicle", lambda sc: Failing(real(sc)))
    path = write_scenario(tmp_path)
    args = [str(path), "--realtime", "--speed", "10", "--offboard-port", "0"]
    args += ["--offboard-to", "127.0.0.1:9", "--no-gcs", "--no-camera"]
    assert serve_main(args) == 1
    cap = capsys.readouterr()
    assert "stopped: FloatingPointError: state went non-finite" in cap.err
    assert "serve done:" in cap.out and "30 steps" in cap.out


def test_serve_defaults_are_px4_sitl_ports_and_scenario_lockstep():
    """Defaults parsed only (no socket bound: other runs may own these ports)."""
    from sim.flights.serve import build_parser, options_from_args
    from sim.scenarios.scenario import load_scenario

    sc = load_scenario("paper")
    o = options_from_args(build_parser().parse_args(["paper"]), sc)
    assert o.offboard_bind_port == 14580 and o.offboard_remote == ("127.0.0.1", 14540)
    assert o.gcs_bind_port == 18570 and o.gcs_remote == ("127.0.0.1", 14550)
    assert o.lockstep is sc.sim.lockstep is True and o.latency_s is None
    assert (
        options_from_args(build_parser().parse_args(["paper", "--realtime"]), sc).lockstep is False
    )
    o = options_from_args(build_parser().parse_args(["paper", "--no-gcs"]), sc)
    assert o.gcs_bind_port is None
    assert o.lockstep_spin_s == 0.003
    o = options_from_args(build_parser().parse_args(["paper", "--lockstep-spin-ms", "0"]), sc)
    assert o.lockstep_spin_s == 0.0
    for bad in ("-1", "nan", "inf"):
        with pytest.raises(ValueError, match=f"--lockstep-spin-ms must be .* got {bad}"):
            options_from_args(build_parser().parse_args(["paper", "--lockstep-spin-ms", bad]), sc)
