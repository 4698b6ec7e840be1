"""The companion process: stop profile, signals, and the frame-to-setpoint contract."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.rotations import R_to_euler, euler_to_R
from visavoid.companion.profiles import StopProfile, TransitProfile

ROOT = Path(__file__).resolve().parents[2]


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


@pytest.mark.parametrize(
    ("p1", "rate_name"),
    [((0.0, 0.0, -30.48), "climb"), ((40.0, -30.0, 0.0), None), ((5.0, 0.0, 20.0), "descent")],
)
def test_transit_profile_from_rest_to_rest_within_its_rates(p1, rate_name):
    p0, p1 = np.array([0.0, 0.0, -0.6]), np.array(p1)
    prof = TransitProfile(p0, p1, 3.0, speed_m_s=5.0, climb_rate_m_s=2.5, descent_rate_m_s=1.0)
    L = float(np.linalg.norm(p1 - p0))
    u = prof.peak_speed_m_s
    limit = {"climb": 2.5, "descent": 1.0, None: 5.0}[rate_name]
    dz = abs(p1[2] - p0[2]) / L
    # the binding limit is met exactly: the line speed, or the height rate
    assert (u * dz if rate_name else u) == pytest.approx(limit)
    assert prof.duration_s == pytest.approx(2 * L / u)
    for t, where in ((3.0, p0), (3.0 + prof.duration_s, p1), (3.0 + prof.duration_s + 9, p1)):
        pos, vel, acc = prof.at(t)
        np.testing.assert_allclose(pos, where, atol=1e-9, err_msg=f"position at t={t}")
        np.testing.assert_allclose(vel, 0.0, atol=1e-9, err_msg=f"velocity at t={t}")
        np.testing.assert_allclose(acc, 0.0, atol=1e-9, err_msg=f"acceleration at t={t}")
    h = 1e-4
    for t in np.linspace(3.01, 3.0 + prof.duration_s - 0.01, 11):
        pos, vel, acc = prof.at(t)
        dp = (prof.at(t + h)[0] - prof.at(t - h)[0]) / (2 * h)
        dv = (prof.at(t + h)[1] - prof.at(t - h)[1]) / (2 * h)
        np.testing.assert_allclose(dp, vel, atol=1e-5, err_msg="velocity is not d(position)/dt")
        np.testing.assert_allclose(dv, acc, atol=1e-4, err_msg="accel is not d(velocity)/dt")
        assert -vel[2] <= 2.5 + 1e-9 and vel[2] <= 1.0 + 1e-9, f"height rate {vel[2]} at {t}"
        assert np.linalg.norm(vel) <= 5.0 + 1e-9
    # a velocity left over at the start fades out, with no step in acceleration
    v0 = np.array([3.0, 0.0, 0.0])
    moving = TransitProfile(p0, p1, 0.0, 5.0, 2.5, 1.0, v0_m_s=v0)
    np.testing.assert_allclose(moving.at(0.0)[1], v0, atol=1e-12)
    np.testing.assert_allclose(moving.at(0.0)[2], 0.0, atol=1e-12)
    np.testing.assert_allclose(moving.at(moving.fade_s)[1], prof.at(3.0 + moving.fade_s)[1])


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


def _wait_loop_started(p: subprocess.Popen, log: Path, deadline_s: float = 60.0) -> None:
    """Wait until the companion's loop has begun: its ``start`` event is in the log (the
    log is opened after the imports and the warm-up, which a busy machine slows)."""
    events = log / "events.csv"
    deadline = time.monotonic() + deadline_s
    while not (events.exists() and ",start," in events.read_text()):
        assert p.poll() is None, f"companion exited {p.returncode}: {p.communicate()[1]}"
        assert time.monotonic() < deadline, f"companion loop not started in {deadline_s} s"
        time.sleep(0.05)


def _companion_alone(log: Path) -> subprocess.Popen:
    """`visavoid run` with no vehicle and no camera on its ports, once its loop has
    started."""
    cmd = [
        sys.executable, "-m", "visavoid.cli", "run",
        "--mavlink", f"udpin:127.0.0.1:{_free_port()}",
        "--camera", f"sim:127.0.0.1:{_free_port()}",
        "--mission", str(ROOT / "sim/scenarios/missions/paper.toml"),
        "--log", str(log),
    ]  # fmt: skip
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_loop_started(p, log)
    return p


def test_sigterm_stops_cleanly_and_closes_the_log(tmp_path):
    p = _companion_alone(tmp_path / "log")
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    events = (tmp_path / "log" / "events.csv").read_text()
    assert "start" in events and "exit" in events
    assert "visavoid run: exit 0" in out


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_waiting_for_a_vehicle_sleeps_instead_of_spinning(tmp_path):
    # no vehicle on the link and no frames: the loop must block in select between its
    # 1 Hz timers, not poll with a zero timeout (it once burned a whole core here)
    p = _companion_alone(tmp_path / "log")
    try:
        c0, t0 = _cpu_s(p.pid), time.monotonic()
        time.sleep(1.5)
        used, wall = _cpu_s(p.pid) - c0, time.monotonic() - t0
    finally:
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=10)
    assert used < 0.25 * wall, f"waiting companion used {used:.2f} s CPU in {wall:.2f} s"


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


class FakeAutopilot:
    """A scripted PX4 over real UDP: heartbeat, own-ship streams, camera frames, acks."""

    def __init__(self, companion_port: int, camera_port: int):
        from mavlink_bridge.link import MavUdp
        from sim.camera.in_loop import FrameSender

        self.link = MavUdp(
            "udpin:127.0.0.1:0",
            source_system=1,
            source_component=1,
            initial_peer=("127.0.0.1", companion_port),
        )
        self.frames = FrameSender(("127.0.0.1", camera_port))
        self.image = np.full((480, 640, 3), (235, 206, 135), np.uint8)  # sky, no obstacle
        self.t_s = 0.0
        self.seq = 0
        self.offboard = False
        self.armed = True
        self.arm_requests = 0
        #: arm requests to refuse first, as PX4 does before its preflight checks pass
        self.deny_arms = 0
        self.setpoints: list = []
        self.mode_requests: list[int] = []
        self.frame_stamps_ms: list[int] = []

    def tick(self, dt: float = 1 / 30) -> None:
        from pymavlink.dialects.v20 import common as m2

        from mavlink_bridge import px4

        ms = int(self.t_s * 1000)
        mode = px4.OFFBOARD if self.offboard else px4.POSCTL
        self.link.send(
            m2.MAVLink_heartbeat_message(
                px4.MAV_TYPE_HELICOPTER, px4.MAV_AUTOPILOT_PX4,
                px4.base_mode_for(mode, self.armed), mode.custom_mode, px4.MAV_STATE_ACTIVE, 3,
            )
        )  # fmt: skip
        n = 60.0 + 15.24 * self.t_s
        self.link.send(m2.MAVLink_local_position_ned_message(ms, n, 0, -121.92, 15.24, 0, 0))
        self.link.send(m2.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0, [0] * 4))
        usec = round(self.t_s * 1e6)
        self.frames.send(self.seq, usec, self.image, 80)
        self.frame_stamps_ms.append(-(-usec // 1000))  # ceil: the frame's capture time in ms
        self.seq += 1
        deadline = time.monotonic() + 0.2
        while time.monotonic() < deadline:  # lockstep by hand: wait for this frame's answer
            self._read()
            if self.setpoints and self.setpoints[-1].time_boot_ms >= ms:
                break
            time.sleep(0.002)
        self.t_s += dt

    def _read(self) -> None:
        from pymavlink.dialects.v20 import common as m2

        from mavlink_bridge import px4

        for msg in self.link.poll():
            t = msg.get_type()
            if t == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append(msg)
            elif t == "COMMAND_LONG" and msg.command == px4.MAV_CMD_COMPONENT_ARM_DISARM:
                self.arm_requests += 1
                if self.arm_requests <= self.deny_arms:
                    self.link.send(
                        m2.MAVLink_command_ack_message(
                            msg.command, px4.MAV_RESULT_TEMPORARILY_REJECTED
                        )
                    )
                    continue
                self.armed = msg.param1 == 1
                self.link.send(m2.MAVLink_command_ack_message(msg.command, 0))
            elif t == "COMMAND_LONG" and msg.command == px4.MAV_CMD_DO_SET_MODE:
                self.mode_requests.append(int(msg.param2))
                self.offboard = int(msg.param2) == px4.MAIN_OFFBOARD
                self.link.send(m2.MAVLink_command_ack_message(msg.command, 0))

    def close(self) -> None:
        self.link.close()
        self.frames.close()


def test_setpoint_per_frame_offboard_link_loss_and_reconnect(tmp_path):
    from mavlink_bridge import px4

    p_mav, p_cam = _free_port(), _free_port()
    cmd = [
        sys.executable, "-m", "visavoid.cli", "run",
        "--mavlink", f"udpin:127.0.0.1:{p_mav}", "--camera", f"sim:127.0.0.1:{p_cam}",
        "--mission", str(ROOT / "sim/scenarios/missions/paper.toml"),
        "--log", str(tmp_path / "log"), "--max-wall-s", "60",
    ]  # fmt: skip
    comp = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    ap = FakeAutopilot(p_mav, p_cam)
    try:
        _wait_loop_started(comp, tmp_path / "log")
        for _ in range(45):
            ap.tick()
        # one setpoint per frame, stamped with the frame's capture time (ceil to ms)
        stamps = sorted({sp.time_boot_ms for sp in ap.setpoints})
        assert len(stamps) >= 40
        assert set(stamps) <= set(ap.frame_stamps_ms)
        sp = ap.setpoints[-1]
        assert sp.type_mask & 0b111 == 0b111  # position ignored: velocity + acceleration
        assert sp.vx == pytest.approx(15.24, abs=1e-3)
        assert ap.mode_requests[:1] == [px4.MAIN_OFFBOARD] and ap.offboard
        # the vehicle goes silent: the companion stops commanding
        n_before = len(ap.setpoints)
        time.sleep(4.0)
        ap._read()
        silent = ap.setpoints[n_before:]
        assert len(silent) <= 12  # keep-alive repeats end 0.5 s after the last frame
        # the vehicle is back (its offboard-loss rule put it in hold): re-engage
        ap.offboard = False
        n_req = len(ap.mode_requests)
        for _ in range(30):
            ap.tick()
        assert len(ap.mode_requests) > n_req and ap.mode_requests[-1] == px4.MAIN_OFFBOARD
        assert ap.setpoints[-1].time_boot_ms >= int(ap.t_s * 1000) - 40
    finally:
        comp.send_signal(signal.SIGTERM)
        _, err = comp.communicate(timeout=10)
        ap.close()
    assert comp.returncode == 0, err
    events = (tmp_path / "log" / "events.csv").read_text()
    assert "link,lost" in events and events.count("link,up") == 2


@pytest.mark.parametrize("denied", [0, 2])
def test_arms_first_when_the_mission_asks(tmp_path, denied):
    """Arms before OFFBOARD; an arm PX4 refuses (preflight checks not passed yet) is
    asked again every OFFBOARD_RETRY_FRAMES frames until it takes."""
    from mavlink_bridge import px4

    text = (ROOT / "sim/scenarios/missions/paper.toml").read_text()
    mission = tmp_path / "m.toml"
    mission.write_text(
        text.replace('"../../data', f'"{ROOT}/sim/data').replace("arm = false", "arm = true")
    )
    p_mav, p_cam = _free_port(), _free_port()
    cmd = [
        sys.executable, "-m", "visavoid.cli", "run",
        "--mavlink", f"udpin:127.0.0.1:{p_mav}", "--camera", f"sim:127.0.0.1:{p_cam}",
        "--mission", str(mission), "--max-wall-s", "60", "--log", str(tmp_path / "log"),
    ]  # fmt: skip
    comp = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    ap = FakeAutopilot(p_mav, p_cam)
    ap.armed = False
    ap.deny_arms = denied
    try:
        _wait_loop_started(comp, tmp_path / "log")  # its sockets are bound
        for _ in range(30 + 15 * denied):
            ap.tick()
    finally:
        comp.send_signal(signal.SIGTERM)
        comp.communicate(timeout=10)
        ap.close()
    assert ap.arm_requests == 1 + denied and ap.armed
    assert ap.mode_requests and ap.mode_requests[0] == px4.MAIN_OFFBOARD and ap.offboard


def test_log_tables_write_what_the_csv_module_writes(tmp_path):
    """The numeric tables skip the csv module for speed: the bytes must be the ones
    csv.writer gives (floats, numpy's too, as repr; NaN/inf; bools as 0/1; a stray text
    field quoted), and read_table must read them back."""
    import csv
    import io
    import math

    from visavoid.companion.complog import _fmt, _Table, read_table

    values = [0.0, -0.0, 1.5, 1e-300, 1e300, math.nan, math.inf, -math.inf, 3, -1, True,
              False, np.float64(2.25), np.float32(0.1), np.int64(7), "a", "a,b", 'q"x']  # fmt: skip
    cols = tuple(f"c{i}" for i in range(len(values)))
    t = _Table(tmp_path / "t.csv", cols)
    t.row(dict(zip(cols, values, strict=True)))
    t.row({"c0": 1.0})  # missing keys are NaN
    t.close()
    want = io.StringIO(newline="")
    w = csv.writer(want)
    w.writerow(cols)
    w.writerow([_fmt(v) for v in values])
    w.writerow([_fmt(1.0)] + [_fmt(math.nan)] * (len(cols) - 1))
    assert (tmp_path / "t.csv").read_bytes().decode() == want.getvalue()
    numeric = tuple(c for c, v in zip(cols, values, strict=True) if not isinstance(v, str))
    t = _Table(tmp_path / "n.csv", numeric)
    t.row({c: v for c, v in zip(cols, values, strict=True) if c in numeric})
    t.close()
    back = read_table(tmp_path / "n.csv")
    assert len(back) == 1 and back["c2"][0] == 1.5 and math.isnan(back["c5"][0])
    assert back["c10"][0] == 1 and back["c12"][0] == 2.25
