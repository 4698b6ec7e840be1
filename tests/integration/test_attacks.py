"""Issue 15, hardened links: the five attacks of the probe replayed against real flights.

Each flight is ``visavoid-sim fly paper`` (lockstep, two processes over loopback UDP); the
attacker is this test process, sending from its own sockets on 127.0.0.1 to the ports the
flight printed (``serve.out``, ``companion.out``). In lockstep the flight's figures do not
depend on wall time, so a defended attack leaves them exactly at the golden reference.
"""

from __future__ import annotations

import json
import os
import re
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.framestream import DROP_REASONS, HEADER_LEN, Encoding, pack_frame
from mavlink_bridge.link import heartbeat_msg
from visavoid.companion.run import FRAME_REFUSALS

ROOT = Path(__file__).resolve().parents[2]
STARTUP_S = 60.0
FLIGHT_TIMEOUT_S = 300.0
#: wall-clock limit handed to `fly` (a broken defence stalls the lockstep flight), s
FLIGHT_WALL_LIMIT_S = 90.0
#: the paper camera's image size (sim/data calibration), px
CAM_W, CAM_H = 640, 480
#: the flood of the probe: 65 kB datagrams of HEARTBEATs, 40 a second for 6 s
FLOOD_BYTES = 65_000
FLOOD_HZ = 40.0
FLOOD_S = 6.0
#: the longest telemetry silence allowed under the flood, s
MAX_SILENCE_S = 0.1
SPOOF_HZ = 200.0
FUZZ_N = 1_000
FUZZ_N_SLOW = 10_000
MSGID_LOCAL_POSITION_NED = 32


def _golden_moved(run: Path) -> list[str]:
    from sim.flights.golden import compare, reference_path

    m = json.loads((run / "metrics.json").read_text())
    ref = json.loads(reference_path("paper").read_text())
    return [d.describe() for d in compare(m, ref) if d.moved]


class Flight:
    """A ``visavoid-sim fly paper`` run in the background, with the ports it uses."""

    def __init__(self, out: Path, *args: str):
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "fly", "paper", "--no-report", "--out", str(out),
             "--timeout-s", str(FLIGHT_WALL_LIMIT_S), *args],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + STARTUP_S
        self.comp_port = self.cam_port = self.sim_port = None
        while time.monotonic() < deadline and self.proc.poll() is None:
            comp = _read(out / "companion.out")
            serve = _read(out / "serve.out")
            mc = re.search(r"MAVLink udpin:127\.0\.0\.1:(\d+), camera sim:127\.0\.0\.1:(\d+)", comp)
            ms = re.search(r"offboard link: bound 127\.0\.0\.1:(\d+)", serve)
            if mc and ms:
                self.comp_port, self.cam_port = int(mc[1]), int(mc[2])
                self.sim_port = int(ms[1])
                break
            time.sleep(0.01)
        assert self.sim_port is not None, "flight did not start: " + _read(out / "serve.out")

    def running(self) -> bool:
        return self.proc.poll() is None

    def sim_time_s(self) -> float:
        """The newest simulated time in the truth log (s), -1 before any."""
        try:
            with open(self.out / "truth.csv", "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 2048))
                lines = f.read().decode(errors="replace").splitlines()
        except OSError:
            return -1.0
        for line in reversed(lines[1:]):
            try:
                return float(line.split(",")[0])
            except ValueError:
                continue
        return -1.0

    def last_frame_seq(self) -> int:
        """The newest frame the simulator rendered (camera_truth.csv), -1 before any."""
        rows = _read(self.out / "camera_truth.csv").splitlines()
        for line in reversed(rows[1:]):
            try:
                return int(line.split(",")[0])
            except ValueError:
                continue
        return -1

    def wait_sim_time(self, t_s: float, timeout_s: float = STARTUP_S) -> None:
        end = time.monotonic() + timeout_s
        while self.running() and self.sim_time_s() < t_s and time.monotonic() < end:
            time.sleep(0.002)

    def finish(self) -> tuple[int, str, dict]:
        out, _ = self.proc.communicate(timeout=FLIGHT_TIMEOUT_S)
        m = json.loads((self.out / "metrics.json").read_text())
        return self.proc.returncode, out, m


def _read(p: Path) -> str:
    try:
        return p.read_text()
    except OSError:
        return ""


def _jpeg(w: int = CAM_W, h: int = CAM_H) -> bytes:
    img = np.full((h, w, 3), (228, 190, 150), np.uint8)
    cv2.circle(img, (w // 2, h // 2), 30, (30, 30, 220), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _assert_passed_unchanged(rc: int, out: str, m: dict, run: Path) -> None:
    failed = [k for k, c in m["criteria"].items() if not c["ok"] and k != "min_realtime_factor"]
    assert not failed, (failed, out, _read(run / "companion.out")[-2000:])
    assert m["mission_completed"] and m["lockstep_stalls"] == 0, out
    moved = _golden_moved(run)
    assert not moved, "figures moved under attack:\n" + "\n".join(moved)


# ---- 1. one far-future camera frame --------------------------------------------------


def test_one_far_future_frame_is_dropped_counted_and_the_flight_passes(tmp_path):
    f = Flight(tmp_path)
    f.wait_sim_time(10.0)
    assert f.running()
    seq = f.last_frame_seq()
    t_usec = round(f.sim_time_s() * 1e6)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for d in pack_frame(seq + 900, t_usec + 900 * 33_333, CAM_W, CAM_H, 1, _jpeg()):
            tx.sendto(d, ("127.0.0.1", f.cam_port))
    rc, out, m = f.finish()
    _assert_passed_unchanged(rc, out, m, tmp_path)
    assert m["camera_frames_dropped"]["outliers"] == 1, m["camera_frames_dropped"]
    assert set(m["camera_frames_dropped"]) == set(DROP_REASONS) | set(FRAME_REFUSALS)


# ---- 2. the datagram flood -------------------------------------------------------------


def _flood_datagram() -> bytes:
    packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    one = bytes(heartbeat_msg(px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4).pack(packer))
    return one * (FLOOD_BYTES // len(one))


def test_flood_never_silences_the_shims_telemetry(tmp_path):
    """Real time: a client on the offboard link takes the shim's peer; 65 kB datagrams of
    HEARTBEATs at 40/s for 6 s from another port must not silence its telemetry (any
    LOCAL_POSITION_NED gap) for more than 100 ms."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        sim_port = s.getsockname()[1]
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    serve = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "serve", "paper", "--realtime", "--no-camera",
         "--no-gcs", "--offboard-port", str(sim_port),
         "--offboard-to", f"127.0.0.1:{client.getsockname()[1]}",
         "--duration-s", str(FLOOD_S + 6.0)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        hello = bytes(
            heartbeat_msg(px4.MAV_TYPE_ONBOARD_CONTROLLER, px4.MAV_AUTOPILOT_INVALID).pack(packer)
        )
        # the shim takes us as its peer: it answers our TIMESYNC request (msgid 111)
        ping = bytes(mavlink2.MAVLink_timesync_message(0, 12345).pack(packer))
        end = time.monotonic() + STARTUP_S
        got_first = False
        while not got_first and time.monotonic() < end:
            client.sendto(hello, ("127.0.0.1", sim_port))
            client.sendto(ping, ("127.0.0.1", sim_port))
            if select.select([client], [], [], 0.1)[0]:
                d = client.recv(65536)
                got_first = len(d) > 10 and int.from_bytes(d[7:10], "little") == 111
        assert got_first, "no TIMESYNC answer from serve"
        while select.select([client], [], [], 0)[0]:
            client.recv(65536)
        data = _flood_datagram()
        t0 = time.monotonic()
        next_flood = t0
        pos_times: list[float] = []
        heartbeats = 0
        sent = 0
        while (now := time.monotonic()) < t0 + FLOOD_S:
            if now >= next_flood:
                flood.sendto(data, ("127.0.0.1", sim_port))
                sent += 1
                next_flood += 1.0 / FLOOD_HZ
            if not select.select([client], [], [], max(0.0, min(next_flood - now, 0.01)))[0]:
                continue
            while select.select([client], [], [], 0)[0]:
                d = client.recv(65536)
                t = time.monotonic()
                if len(d) > 10 and d[0] == 0xFD:
                    msgid = int.from_bytes(d[7:10], "little")
                    if msgid == MSGID_LOCAL_POSITION_NED:
                        pos_times.append(t)
                    elif msgid == 0:
                        heartbeats += 1
        gaps = np.diff([t0, *pos_times, time.monotonic()])
    finally:
        serve.terminate()
        serve_out, _ = serve.communicate(timeout=30)
        client.close()
        flood.close()
    assert sent >= FLOOD_HZ * FLOOD_S - 2
    assert heartbeats >= FLOOD_S - 1, (heartbeats, len(pos_times), serve_out[-2000:])
    assert gaps.max() <= MAX_SILENCE_S, f"telemetry silent for {gaps.max() * 1e3:.0f} ms"


def test_flood_leaves_the_lockstep_flight_unchanged(tmp_path):
    f = Flight(tmp_path)
    f.wait_sim_time(2.0)
    data = _flood_datagram()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        t0 = time.monotonic()
        next_flood = t0
        sent = 0
        while f.running() and time.monotonic() < t0 + FLOOD_S:
            if time.monotonic() >= next_flood:
                for port in (f.sim_port, f.comp_port):
                    tx.sendto(data, ("127.0.0.1", port))
                sent += 1
                next_flood += 1.0 / FLOOD_HZ
            time.sleep(0.001)  # pacing the sender, not a wait for a condition
    rc, out, m = f.finish()
    assert sent > 10
    _assert_passed_unchanged(rc, out, m, tmp_path)
    shim = m["vehicle_link_stats"]["offboard"]
    assert shim["over_budget"] >= 1  # the flood reached the shim and was cut to budget
    assert m["mavlink_datagrams_dropped"]["foreign"] >= 1


# ---- 3. spoofed heartbeats -----------------------------------------------------------------


def test_spoofed_heartbeats_get_no_setpoint_and_the_flight_passes(tmp_path):
    f = Flight(tmp_path)
    f.wait_sim_time(1.0)
    packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    offboard = px4.OFFBOARD
    hb = bytes(
        mavlink2.MAVLink_heartbeat_message(
            px4.MAV_TYPE_HELICOPTER, px4.MAV_AUTOPILOT_PX4, 129 | 8, offboard.custom_mode, 4, 3
        ).pack(packer)
    )
    got = 0
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoof:
        spoof.bind(("127.0.0.1", 0))
        next_t = time.monotonic()
        t_end = next_t + FLIGHT_WALL_LIMIT_S
        while f.running() and time.monotonic() < t_end:
            if time.monotonic() >= next_t:
                spoof.sendto(hb, ("127.0.0.1", f.comp_port))
                sent += 1
                next_t += 1.0 / SPOOF_HZ
            if select.select([spoof], [], [], 0.001)[0]:
                spoof.recv(65536)
                got += 1
    rc, out, m = f.finish()
    assert sent > 50
    assert got == 0, f"the companion sent {got} datagrams to the spoofer"
    _assert_passed_unchanged(rc, out, m, tmp_path)
    # spoofs sent after the companion exited (the simulator still running) are nobody's
    assert m["mavlink_datagrams_dropped"]["foreign"] >= sent // 2


# ---- 4. signing -------------------------------------------------------------------------


def test_signed_flight_passes(tmp_path):
    key = tmp_path / "key"
    key.write_text(os.urandom(32).hex())
    f = Flight(tmp_path / "run", "--signing-key", str(key))
    rc, out, m = f.finish()
    _assert_passed_unchanged(rc, out, m, tmp_path / "run")
    shim = m["vehicle_link_stats"]["offboard"]
    assert shim["unsigned_rejected"] == shim["bad_signature"] == 0
    assert shim["messages_in"] > 1000


def test_wrong_key_is_named(tmp_path):
    """A vehicle signing with another key is named on the companion's stderr: the
    companion says so SIGNING_ERROR_S after its first rejected packet. Waited for with a
    deadline, from the simulator's start (its start-up on a loaded machine took more than
    the 5 s this test once allowed in all)."""
    from sim.flights.fly import free_udp_port

    k1, k2 = tmp_path / "k1", tmp_path / "k2"
    k1.write_text(os.urandom(32).hex())
    k2.write_text(os.urandom(32).hex())
    pc, pcam, ps = free_udp_port(), free_udp_port(), free_udp_port()
    mission = ROOT / "sim/scenarios/missions/paper.toml"
    comp = subprocess.Popen(
        [sys.executable, "-m", "visavoid.cli", "run", "--mavlink", f"udpin:127.0.0.1:{pc}",
         "--camera", f"sim:127.0.0.1:{pcam}", "--mission", str(mission),
         "--signing-key", str(k2)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    serve = None
    try:
        end = time.monotonic() + STARTUP_S
        while comp.poll() is None and time.monotonic() < end:
            if select.select([comp.stdout], [], [], 0.05)[0]:
                if "visavoid run: mission" in comp.stdout.readline():
                    break
        serve = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "serve", "paper", "--lockstep", "--no-gcs",
             "--offboard-port", str(ps), "--offboard-to", f"127.0.0.1:{pc}",
             "--camera-to", f"127.0.0.1:{pcam}", "--signing-key", str(k1)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        end = time.monotonic() + STARTUP_S
        err = ""
        while time.monotonic() < end and "signing" not in err and comp.poll() is None:
            if select.select([comp.stderr], [], [], 0.05)[0]:
                err += comp.stderr.readline()
    finally:
        for p in (comp, serve):
            if p is not None:
                p.terminate()
                p.communicate(timeout=30)
    assert "signature check" in err and "another key" in err and "--signing-key" in err, err


# ---- 5. fuzz: mutated frames into every port -----------------------------------------------


def _camera_fuzz(rng: np.random.Generator, n: int) -> list[bytes]:
    """n mutated camera datagrams, none of which can be a frame of the real stream."""
    import struct
    import zlib

    base = pack_frame(5, 5_000, 64, 48, Encoding.JPEG, _jpeg(64, 48))[0]
    out = []
    for i in range(n):
        kind = i % 6
        d = bytearray(base)
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 300))))
            continue
        if kind == 1:  # 1-3 distinct bit flips anywhere past the magic: the CRC-32 sees them
            bits = rng.choice(np.arange(32, 8 * len(d)), int(rng.integers(1, 4)), replace=False)
            for b in bits.tolist():
                d[b // 8] ^= 1 << (b % 8)
        elif kind == 2:
            d = d[: int(rng.integers(1, len(d)))]
        else:  # well-formed, CRC recomputed, over random header fields
            seq = int(rng.integers(0, 2**32))
            t = int(rng.integers(0, 2**63))
            w, h = int(rng.integers(1, 65536)), int(rng.integers(1, 65536))
            ver = 1 if kind != 5 else int(rng.integers(2, 256))
            head = bytearray(d[:HEADER_LEN])
            struct.pack_into("<BBHIQHH", head, 4, ver, 1, HEADER_LEN, seq, t, w, h)
            if kind == 4:  # inconsistent fragment fields
                struct.pack_into("<HH", head, 24, int(rng.integers(0, 9)), int(rng.integers(0, 9)))
            body = bytes(d[HEADER_LEN:])
            crc = zlib.crc32(body, zlib.crc32(bytes(head[: HEADER_LEN - 4])))
            struct.pack_into("<I", head, HEADER_LEN - 4, crc)
            d = head + body
        out.append(bytes(d))
    return out


def _mavlink_fuzz(rng: np.random.Generator, n: int) -> list[bytes]:
    """n mutated MAVLink datagrams, none of which holds a valid message."""
    packer = mavlink2.MAVLink(None, srcSystem=200, srcComponent=1)
    bases = [
        bytes(m.pack(packer))
        for m in (
            heartbeat_msg(px4.MAV_TYPE_GCS, px4.MAV_AUTOPILOT_INVALID),
            mavlink2.MAVLink_timesync_message(0, 5),
            mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        )
    ]
    out = []
    for i in range(n):
        d = bytearray(bases[i % len(bases)])
        kind = i % 4
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 300))))
            continue
        if kind == 1:  # 1-3 distinct bit flips after the length byte: CRC-16 catches them
            bits = rng.choice(np.arange(16, 8 * len(d)), int(rng.integers(1, 4)), replace=False)
            for b in bits.tolist():
                d[b // 8] ^= 1 << (b % 8)
        elif kind == 2:
            d = d[: int(rng.integers(1, len(d)))]
        else:
            d[0] = int(rng.choice([0x00, 0x55, 0xFF]))
        out.append(bytes(d))
    return out


def _fuzz_flight(out_dir: Path, n: int) -> None:
    rng = np.random.default_rng(15)
    cam = _camera_fuzz(rng, n)
    mav_c = _mavlink_fuzz(rng, n)
    mav_s = _mavlink_fuzz(rng, n)
    f = Flight(out_dir)
    f.wait_sim_time(0.5)
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        burst = 20
        while sent < n and f.running():
            for d_c, d_m, d_s in zip(
                cam[sent : sent + burst],
                mav_c[sent : sent + burst],
                mav_s[sent : sent + burst],
                strict=True,
            ):
                tx.sendto(d_c, ("127.0.0.1", f.cam_port))
                tx.sendto(d_m, ("127.0.0.1", f.comp_port))
                tx.sendto(d_s, ("127.0.0.1", f.sim_port))
            sent += burst
            time.sleep(0.002)  # pacing the sender (a rate), so no socket buffer overflows
    rc, out, m = f.finish()
    assert sent >= n, f"the flight ended after {sent} of {n} fuzz datagrams"
    _assert_passed_unchanged(rc, out, m, out_dir)
    cam_drops = m["camera_frames_dropped"]
    assert sum(cam_drops.values()) == n, cam_drops
    assert m["mavlink_datagrams_dropped"]["foreign"] == n, m["mavlink_datagrams_dropped"]
    assert m["vehicle_link_stats"]["offboard"]["datagrams_dropped"] == n


def test_fuzz_into_every_port_during_a_flight(tmp_path):
    _fuzz_flight(tmp_path, FUZZ_N)


@pytest.mark.slow
def test_fuzz_10000_into_every_port_during_a_flight(tmp_path):
    _fuzz_flight(tmp_path, FUZZ_N_SLOW)
