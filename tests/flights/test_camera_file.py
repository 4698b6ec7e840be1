"""The companion on a video file as its camera, against the simulator in real time: the
real-camera path (VideoCapture, playback on the vehicle clock, detection, OFFBOARD) end to
end, over real UDP. The video is the paper scenario's camera along its start line."""

from __future__ import annotations

import csv
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from sim.camera.in_loop import SimCamera
from sim.camera.render_cli import straight_line_truth
from sim.flights.fly import free_udp_port
from sim.scenarios.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
FPS = 30.0
VIDEO_S = 6.0
#: frames the companion must have processed for the checks below to have data. How many
#: it keeps up with is a figure of the machine's load, for the benchmarks (seen: 104 of
#: 180 with the two cores three times over-committed; 24 of 180 beside three campaign
#: flights and the suite's other worker, some eight busy processes on two cores)
MIN_PROCESSED = 10


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _last_seq(path: Path) -> int:
    """The sequence number of the last complete row of a companion frames.csv (-1: none)."""
    if not path.exists():
        return -1
    lines = path.read_text().splitlines()
    for line in reversed(lines[1:]):
        head = line.split(",", 1)[0]
        if head.isdigit() and line.count(",") == lines[0].count(","):
            return int(head)
    return -1


def _write_video(path: Path) -> list[list[tuple[float, float]]]:
    """The paper camera along the start line at FPS, as MJPG; per frame the true pixel
    centres of the obstacles in view."""
    sc = load_scenario("paper")
    cam = SimCamera(sc, np.random.default_rng(5))
    w, h = cam.calibration.width_px, cam.calibration.height_px
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    assert vw.isOpened()
    truth = []
    for k in range(int(VIDEO_S * FPS)):
        fr = cam.render(straight_line_truth(sc, k / FPS))
        vw.write(fr.image_bgr)
        truth.append([(t.u_px, t.v_px) for t in fr.truth if t.kind == "obstacle" and t.drawn])
    vw.release()
    return truth


def test_companion_flies_on_a_video_file_as_its_camera(tmp_path):
    video = tmp_path / "paper_start.avi"
    truth = _write_video(video)
    p_sim, p_comp = free_udp_port(), free_udp_port()
    log = tmp_path / "log"
    serve_cmd = [
        sys.executable, "-m", "sim.cli", "serve", "paper", "--realtime",
        "--offboard-port", str(p_sim), "--offboard-to", f"127.0.0.1:{p_comp}",
        "--no-gcs", "--no-camera", "--duration-s", "60",
    ]  # fmt: skip
    comp_cmd = [
        sys.executable, "-m", "visavoid.cli", "run",
        "--mavlink", f"udpin:127.0.0.1:{p_comp}",
        "--camera", str(video),
        "--mission", str(ROOT / "sim/scenarios/missions/paper.toml"),
        "--log", str(log),
    ]  # fmt: skip
    pipe = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True, "cwd": ROOT}
    serve = subprocess.Popen(serve_cmd, **pipe)
    comp = None
    try:
        assert "visavoid-sim serve:" in serve.stdout.readline()
        # the vehicle clock runs a few seconds ahead of the file's media clock, so that
        # frames stamped by media position would miss the own-ship history
        time.sleep(4.0)
        comp = subprocess.Popen(comp_cmd, **pipe)
        deadline = time.monotonic() + 90
        # the file plays once, at its frame rate: wait until the companion has processed
        # its last frames (a busy companion skips frames for newer ones, never the last)
        while time.monotonic() < deadline and comp.poll() is None:
            if _last_seq(log / "frames.csv") >= len(truth) - 3:
                break
            time.sleep(0.2)
    finally:
        for p in (comp, serve):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (comp, serve):
            if p is not None:
                try:
                    p.communicate(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
    rows = _rows(log / "frames.csv")
    assert int(rows[-1]["seq"]) >= len(truth) - 3, "the file did not play to its end"
    # enough frames must be processed to check detection (MIN_PROCESSED), and every frame
    # not processed must be accounted for
    assert len(rows) >= MIN_PROCESSED, f"{len(rows)} of {len(truth)} video frames processed"
    # played back as a live camera: the frames in order, stamped on the vehicle clock at
    # their arrival, 1/FPS apart. A live camera's reader keeps only the newest frame, so a
    # companion descheduled for a frame period (a busy machine) skips one: allowed, but
    # every gap in the sequence must be one the companion counted and reported.
    seqs = np.array([int(r["seq"]) for r in rows])
    assert np.all(np.diff(seqs) > 0), "frames reordered or repeated"
    gaps = int(seqs[-1] - seqs[0] + 1 - len(seqs))
    events = (log / "events.csv").read_text()
    said = re.search(r"(\d+) frames processed, (\d+) skipped for newer ones", events)
    assert said is not None, events
    assert int(said.group(1)) >= len(rows), "exit line's processed count < frames.csv rows"
    assert gaps <= int(said.group(2)), f"{gaps} frames missing, {said.group(2)} reported skipped"
    t = np.array([float(r["t_s"]) for r in rows])
    dt_per_seq = np.diff(t) / np.diff(seqs)
    assert abs(float(np.median(dt_per_seq)) - 1.0 / FPS) < 0.005, dt_per_seq[:10]
    wall = np.array([float(r["received_s"]) for r in rows])
    pace = (wall[-1] - wall[0]) / float(seqs[-1] - seqs[0])
    assert abs(pace - 1.0 / FPS) < 0.003, f"read every {pace * 1e3:.1f} ms, not at the file's rate"
    # on the vehicle clock, the own-ship state is known at each frame's stamp
    pos = np.array([float(r["pos_n_m"]) for r in rows])
    assert np.isfinite(pos).mean() > 0.9, f"own-ship unknown at {np.isnan(pos).sum()} frames"
    # each measurement is on a true sphere centre of its video frame
    meas = _rows(log / "measurements.csv")
    assert len(meas) >= 0.6 * len(rows), f"{len(meas)} measurements in {len(rows)} frames"
    errs = []
    for m in meas:
        u, v = float(m["u_px"]), float(m["v_px"])
        errs.append(min(math.hypot(u - tu, v - tv) for tu, tv in truth[int(m["seq"])]))
    assert max(errs) < 2.0, f"detections off the true centres by up to {max(errs):.2f} px"
    # and it flew: the vehicle was switched to OFFBOARD on this camera
    assert "OFFBOARD" in events, events
