"""The companion process: stop profile, signals, and the frame-to-setpoint contract."""

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from visavoid.companion import R_to_euler, StopProfile, euler_to_R

ROOT = Path(__file__).resolve().parents[1]


def test_stop_profile_decelerates_smoothly_to_the_end_point():
    p0, p1 = np.array([548.64, 1.0, -121.0]), np.array([609.6, 0.0, -121.92])
    prof = StopProfile(p0, p1, t0_s=30.0, speed0_m_s=15.24)
    L = float(np.linalg.norm(p1 - p0))
    assert prof.duration_s == pytest.approx(2 * L / 15.24)
    pos, vel, acc = prof.at(30.0)
    np.testing.assert_allclose(pos, p0)
    assert np.linalg.norm(vel) == pytest.approx(15.24)
    np.testing.assert_allclose(acc, 0.0, atol=1e-12)  # no step in the feed-forward
    end = 30.0 + prof.duration_s
    for t in (end, end + 5.0):
        pos, vel, acc = prof.at(t)
        np.testing.assert_allclose(pos, p1, atol=1e-9)
        np.testing.assert_allclose(vel, 0.0, atol=1e-9)
        np.testing.assert_allclose(acc, 0.0)
    # velocity and acceleration are the derivatives of position and velocity
    peak = 0.0
    for t in np.linspace(30.01, end - 0.01, 9):
        h = 1e-4
        dp = (prof.at(t + h)[0] - prof.at(t - h)[0]) / (2 * h)
        dv = (prof.at(t + h)[1] - prof.at(t - h)[1]) / (2 * h)
        np.testing.assert_allclose(dp, prof.at(t)[1], atol=1e-5)
        np.testing.assert_allclose(dv, prof.at(t)[2], atol=1e-4)
        peak = max(peak, float(np.linalg.norm(prof.at(t)[2])))
    assert peak <= prof.peak_decel_m_s2 + 1e-9
    assert prof.peak_decel_m_s2 == pytest.approx(np.pi * 15.24**2 / (4 * L))
    # no speed: a hold at the end point
    hold = StopProfile(p0, p1, t0_s=0.0, speed0_m_s=0.0)
    np.testing.assert_allclose(hold.at(1.0)[0], p1)


def test_euler_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        r, p, y = rng.uniform(-1.2, 1.2, 3)
        R = euler_to_R(r, p, y)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R_to_euler(R), (r, p, y), atol=1e-9)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sigterm_stops_cleanly_and_closes_the_log(tmp_path):
    cmd = [
        sys.executable, "-m", "visavoid.cli", "run",
        "--mavlink", f"udpin:127.0.0.1:{_free_port()}",
        "--camera", f"sim:127.0.0.1:{_free_port()}",
        "--mission", str(ROOT / "sim/scenarios/missions/paper.toml"),
        "--log", str(tmp_path / "log"),
    ]  # fmt: skip
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not (tmp_path / "log" / "events.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    events = (tmp_path / "log" / "events.csv").read_text()
    assert "start" in events and "exit" in events
    assert "visavoid run: exit 0" in out


def test_bad_calibration_and_camera_are_named(tmp_path):
    mission = ROOT / "sim/scenarios/missions/paper.toml"
    bad = tmp_path / "cal.yaml"
    bad.write_text("%YAML:1.0\n---\nimage_width: 640\n")
    base = [sys.executable, "-m", "visavoid.cli", "run", "--mission", str(mission)]
    r = subprocess.run([*base, "--calibration", str(bad), "--check"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "--calibration" in r.stderr
    r = subprocess.run([*base, "--camera", str(tmp_path / "none.mp4"), "--max-wall-s", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "--camera" in r.stderr
    r = subprocess.run([*base, "--mavlink", "tcp:1.2.3.4", "--max-wall-s", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "--mavlink" in r.stderr
