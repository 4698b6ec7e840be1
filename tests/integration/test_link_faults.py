"""Link and camera faults on the vehicle side, against the real shim over loopback UDP:
the offboard outage reproduces PX4's offboard-loss failsafe (times checked), telemetry
faults reach only the companion's link, a dropped frame is not waited for in lockstep.

PX4 (src/modules/commander/failsafe/failsafe.cpp, fromOffboardLossActParam): after
COM_OF_LOSS_T (1.0 s) without an offboard setpoint the vehicle takes COM_OBL_RC_ACT;
without RC the position-mode fallback cannot run and the vehicle holds position.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from sim.flights.fault_inject import FaultEvents
from tests.shim_helpers import Client, ServedVehicle, write_scenario

VEL_SP = PositionTarget(0, velocity_m_s=(4.0, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 0.0))


def _with_faults(path, text: str):
    path.write_text(path.read_text() + "\n[faults]\n" + text)
    return path


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def test_offboard_outage_takes_px4s_loss_action_after_com_of_loss_t(tmp_path, client):
    at, dur = 1.0, 1.6
    path = _with_faults(
        write_scenario(tmp_path, velocity_m_s=(4.0, 0.0, 0.0)),
        f"offboard_outage_at_s = {at}\noffboard_outage_s = {dur}\n",
    )
    with ServedVehicle(path, client, speed=2.0) as sv:
        events: list[tuple[float, str, str]] = []
        sv.server.fault_events.sink = lambda t, k, d: events.append((t, k, d))
        modes: list[tuple[float, px4.Px4Mode, np.ndarray, np.ndarray]] = []
        accepted: list[float] = []
        on_sp = sv.shim._on_setpoint

        def record_sp(msg):
            accepted.append(sv.shim.now_s)
            on_sp(msg)

        sv.shim._on_setpoint = record_sp
        sv.server.step_hook = lambda tr: modes.append(
            (tr.time_s, sv.shim.mode, tr.velocity_ned_m_s.copy(), tr.position_ned_m.copy())
        )
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0) is not None
        client.link.send(encode_setpoint(VEL_SP))
        client.pump(0.1)
        deadline = time.monotonic() + 10.0
        offboard_asked = False
        # stream setpoints at 20 Hz (wall) throughout, OFFBOARD asked once at the start
        while time.monotonic() < deadline and (not modes or modes[-1][0] < at + dur + 1.5):
            client.link.send(encode_setpoint(VEL_SP))
            if not offboard_asked:
                assert client.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
                offboard_asked = True
            client.pump(0.05)
    t_on = next(t for t, m, *_ in modes if m == px4.OFFBOARD)
    assert t_on < at
    t_fs = next(t for t, m, *_ in modes if t > t_on and m != px4.OFFBOARD)
    mode_fs = next(m for t, m, *_ in modes if t == t_fs)
    last_rx = max(t for t in accepted if t < at + 1e-9)
    dt = 1.0 / 120.0
    # COM_OF_LOSS_T after the last setpoint that got through, to the step
    assert 1.0 < t_fs - last_rx <= 1.0 + dt + 1e-9, (t_fs, last_rx)
    assert at + 1.0 - 0.25 <= t_fs <= at + 1.0 + dt + 1e-9
    assert mode_fs == px4.AUTO_LOITER  # no RC: hold position
    # it holds position: it stops near where the failsafe took it (at 4 m/s it overshoots
    # by its stopping distance and comes back) and stays in Hold (nobody asked again)
    p_fs = next(p for t, _, _, p in modes if t >= t_fs)
    d = [float(np.linalg.norm(p - p_fs)) for t, _, _, p in modes if t >= t_fs]
    assert max(d) < 4.0 and d[-1] < 0.6 * max(d)
    assert all(m == px4.AUTO_LOITER for t, m, *_ in modes if t >= t_fs)
    # the setpoints sent during the outage never reached the shim, the later ones did
    assert not [t for t in accepted if at + 1e-6 < t < at + dur - 1e-6]
    assert [t for t in accepted if t >= at + dur]
    kinds = [(k, d) for _, k, d in events]
    assert ("offboard_outage", "ends") in kinds and kinds[0][0] == "offboard_outage"
    assert sv.shim.counters.offboard_losses == 1


def test_telemetry_faults_on_the_companions_link(tmp_path, client):
    path = _with_faults(
        write_scenario(tmp_path),
        "position_noise_m = 0.5\nposition_bias_m = 2.0\nattitude_noise_deg = 0.5\n"
        "telemetry_drop_prob = 0.2\n",
    )
    with ServedVehicle(path, client, speed=4.0) as sv:
        # 6 s of sim time (a deadline, not a duration: a busy machine serves it slower)
        assert client.pump_until(lambda: bool(sv.truths) and sv.truths[-1].time_s >= 6.0, 60.0)
        truths = {round(tr.time_s * 1000): tr for tr in sv.truths}
    pos = [m for _, m in client.log if m.get_type() == "LOCAL_POSITION_NED"]
    att = [m for _, m in client.log if m.get_type() == "ATTITUDE_QUATERNION"]
    # a 30 Hz stream over ~6 sim s: about 180 sent, 20 % dropped
    sim_s = sv.truths[-1].time_s
    assert 0.65 * 30 * sim_s < len(pos) < 0.92 * 30 * sim_s
    err = np.array([
        [m.x, m.y, m.z] - truths[m.time_boot_ms].position_ned_m
        for m in pos if m.time_boot_ms in truths
    ])  # fmt: skip
    assert len(err) > 50
    bias = err.mean(axis=0)
    assert np.hypot(bias[0], bias[1]) == pytest.approx(2.0, abs=0.25) and abs(bias[2]) < 0.25
    assert err.std(axis=0) == pytest.approx([0.5, 0.5, 0.5], rel=0.3)
    ang = []
    for m in att:
        tr = truths.get(m.time_boot_ms)
        if tr is not None:
            dot = abs(float(np.dot([m.q1, m.q2, m.q3, m.q4], tr.q_LB)))
            ang.append(2 * math.degrees(math.acos(min(1.0, dot))))
    # the angle of 3 axes of 0.5 deg noise: RMS 0.5 * sqrt(3)
    assert np.sqrt(np.mean(np.square(ang))) == pytest.approx(0.5 * math.sqrt(3), rel=0.3)


def test_camera_fault_fates_are_seeded_and_bursty():
    from sim.flights.fault_inject import CameraFaults
    from sim.flights.faults import FaultSpec

    spec = FaultSpec(frame_drop_prob=0.1, frame_drop_burst=3, frame_latency_jitter_s=0.02)

    def fates(seed):
        cf = CameraFaults(spec, seed, FaultEvents())
        return [cf.fate(k, k / 30.0) for k in range(3000)]

    a, b, c = fates(4), fates(4), fates(5)
    assert a == b and a != c
    dropped = np.array([f is None for f in a])
    # runs of drops come in whole bursts of 3 (or several back to back)
    runs, n = [], 0
    for d in dropped:
        if d:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    assert runs and all(r % 3 == 0 for r in runs)
    # a drop starts on 10 % of the frames that draw: lost fraction 0.3 / 1.2
    assert dropped.mean() == pytest.approx(0.25, abs=0.04)
    delays = np.array([f for f in a if f is not None])
    assert (
        delays.min() >= 0
        and delays.max() <= 0.02
        and delays.mean() == pytest.approx(0.01, abs=2e-3)
    )


def test_exposure_step_and_motion_blur_change_the_image_as_specified():
    from sim.camera.render import Calibration
    from sim.flights.fault_inject import CameraFaults
    from sim.flights.faults import FaultSpec
    from sim.scenarios.scenario import DATA_DIR

    cal = Calibration.from_file(DATA_DIR / "cameras" / "default_640x480.yaml")
    img = np.full((480, 640, 3), 60, np.uint8)
    img[240, 320] = 255
    ev = FaultEvents()
    cf = CameraFaults(FaultSpec(exposure_step=2.0, exposure_step_at_s=5.0), 1, ev)
    assert cf.apply(img, 4.9, np.zeros(3), np.eye(3), cal)[0, 0, 0] == 60
    assert cf.apply(img, 5.0, np.zeros(3), np.eye(3), cal)[0, 0, 0] == 120
    assert ev.counts == {"exposure_step": 1}
    # a yaw rate smears a point sideways (u), a pitch rate up/down (v): f x rate x exposure
    blur = CameraFaults(FaultSpec(motion_blur=True, exposure_s=0.02), 1, ev)
    w = np.array([0.0, 0.0, 1.0])  # 1 rad/s yaw, camera along body x
    out = blur.apply(img, 0.0, w, np.eye(3), cal)
    row = out[240, :, 0].astype(int)
    lit = np.flatnonzero(row > 61)
    length = cal.camera_matrix[0, 0] * 1.0 * 0.02
    assert lit.size == pytest.approx(length, abs=3) and np.all(out[235, :, 0] == 60)
    still = blur.apply(img, 0.0, np.zeros(3), np.eye(3), cal)
    assert np.array_equal(still, img)


def test_distractor_boxes_are_drawn_red_on_the_ground(tmp_path):
    from mavlink_bridge.rotations import euler_to_quat
    from sim.camera.in_loop import SimCamera
    from sim.scenarios.scenario import load_scenario
    from sim.vehicle.base import VehicleTruth

    path = _with_faults(write_scenario(tmp_path, position_m=(0.0, 0.0, -60.0)), "distractors = 8\n")
    sc = load_scenario(path)
    ev = FaultEvents()
    cam = SimCamera(sc, np.random.default_rng(0), ev)
    assert ev.counts["distractor"] == 8
    # looking 30 deg down from 60 m: the ground ahead, where the boxes are
    tr = VehicleTruth(
        0.0, np.array([0.0, 0.0, -60.0]), np.zeros(3), np.zeros(3),
        euler_to_quat(0.0, math.radians(-30.0), 0.0), np.zeros(3),
    )  # fmt: skip
    img = cam.render(tr).image_bgr
    red = (img[:, :, 2] > 150) & (img[:, :, 0] < 90) & (img[:, :, 1] < 90)
    assert red.sum() > 50
    plain = SimCamera(
        load_scenario(write_scenario(tmp_path, name="plain")), np.random.default_rng(0)
    )
    img0 = plain.render(tr).image_bgr
    assert ((img0[:, :, 2] > 150) & (img0[:, :, 0] < 90) & (img0[:, :, 1] < 90)).sum() == 0


def test_distractor_row_spans_hold_every_pixel_the_boxes_draw():
    """The rows DistractorBoxes.row_spans names (the bands the renderer then paints and
    does not reuse) hold every pixel the boxes change, over random poses around the route,
    near, above and among the boxes."""
    from mavlink_bridge.rotations import euler_to_quat, quat_to_R
    from sim.camera.in_loop import SimCamera
    from sim.flights.fault_inject import DistractorBoxes
    from sim.scenarios.scenario import load_scenario

    cam = SimCamera(load_scenario("paper", ("distractors",)), np.random.default_rng(0))
    rng = np.random.default_rng(3)
    drawn = 0
    for i in range(600):
        p = np.array([rng.uniform(0, 800), rng.uniform(-80, 80), -rng.uniform(0.5, 150)])
        R_LB = quat_to_R(euler_to_quat(*rng.uniform([-0.6, -1.2, -3.1], [0.6, 0.4, 3.1])))
        R_CL = (R_LB @ cam.R_BC).T
        img = np.full((480, 640, 3), 90, np.uint8)
        hulls = cam.boxes.hulls(R_CL, p, cam.calibration)
        DistractorBoxes.fill(img, hulls)
        rows = np.zeros(480, bool)
        for y0, y1 in DistractorBoxes.row_spans(hulls, 480):
            rows[y0:y1] = True
        changed = (img != 90).any(axis=(1, 2))
        assert not (changed & ~rows).any(), f"pose {i}: a box drew outside its rows"
        drawn += len(hulls)
    assert drawn > 200, drawn
