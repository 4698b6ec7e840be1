"""The companion's answers to faults, in process (each fails without its answer): it
coasts tracks through dropped frames, refuses frames out of order or too late (counted),
fuses a noisy attitude stream with the body rates and carries what is left as pixel
noise, re-engages after the offboard-loss failsafe or hands over as the mission says, and
a restarted companion rejoins the leg the vehicle is on (no take-off flown again)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.link import MavUdp
from visavoid.companion.mission import load_mission
from visavoid.companion.mission_runner import Phase, rejoin_leg
from visavoid.companion.ownship import OwnShipHistory, _angle_between, _integrate_rates
from visavoid.companion.run import EXIT_PILOT, FRAME_MAX_AGE_S, Companion, make_avoider
from visavoid.core.camera import CameraModel
from visavoid.core.types import OwnShipState, PixelMeasurement
from visavoid.vision.sources import Frame

MISSIONS = Path(__file__).resolve().parents[2] / "sim" / "scenarios" / "missions"


class _NoSource:
    def fileno(self):
        return None

    def poll(self):
        return []

    def drops(self):
        return {"corrupt": 0}


@pytest.fixture
def companion():
    mission = load_mission(MISSIONS / "paper.toml")
    camera = CameraModel.from_file(mission.calibration)
    link = MavUdp("udpin:127.0.0.1:0", source_system=1, source_component=191)
    c = Companion(
        mission, link, _NoSource(), camera, lambda img: [], make_avoider(mission, camera), None
    )
    yield c
    link.close()


def _frame(seq: int, t: float) -> Frame:
    return Frame(seq, t, np.zeros((4, 4, 3), np.uint8), 0.0)


def test_frames_out_of_order_or_too_late_are_refused_and_counted(companion):
    c = companion
    c.vehicle_time_s = 1.05
    assert c.accept_frame(_frame(30, 1.0))
    assert c.accept_frame(_frame(32, 1.0667))
    assert not c.accept_frame(_frame(31, 1.0333))  # arrived after a newer one
    c.vehicle_time_s = 2.0
    assert not c.accept_frame(_frame(40, 2.0 - FRAME_MAX_AGE_S - 0.01))  # too late
    assert c.accept_frame(_frame(41, 2.0 - 0.02))
    drops = c.camera_drops()
    assert drops["frames_out_of_order"] == 1 and drops["frames_too_late"] == 1
    assert drops["corrupt"] == 0


def _rotating(history: OwnShipHistory, sigma_rad: float, rng, n: int = 300):
    """Feed n attitude samples at 50 Hz of a body turning smoothly, each with Gaussian
    noise of sigma_rad per axis; returns the rms raw and fused errors after the first 100
    samples (NaN for fewer)."""
    q = (1.0, 0.0, 0.0, 0.0)
    w_prev = None
    errs_raw, errs = [], []
    for k in range(n):
        t = k * 0.02
        w = (0.3 * math.sin(t), 0.2 * math.cos(2 * t), 0.1)
        if w_prev is not None:
            q = _integrate_rates(
                q, tuple(0.5 * (a + b) for a, b in zip(w, w_prev, strict=True)), 0.02
            )
        w_prev = w
        d = rng.normal(0.0, sigma_rad, 3)
        qn = _integrate_rates(q, tuple(d / 0.02), 0.02) if sigma_rad > 0 else q
        history.add_position(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        history.add_attitude(t, qn, w)
        if k > 100:
            errs_raw.append(_angle_between(qn, q))
            errs.append(_angle_between(history._q[-1], q))
    if not errs:  # too few samples for the statistics
        return math.nan, math.nan
    return np.sqrt(np.mean(np.square(errs_raw))), np.sqrt(np.mean(np.square(errs)))


def test_noisy_attitude_is_fused_with_rates_and_a_clean_one_kept():
    rng = np.random.default_rng(3)
    h = OwnShipHistory()
    raw, fused = _rotating(h, math.radians(0.5), rng)
    assert fused < 0.35 * raw
    assert math.degrees(h.attitude_noise_rad) == pytest.approx(0.5, rel=0.2)
    assert 0 < h.attitude_error_rad < 0.35 * h.attitude_noise_rad
    clean = OwnShipHistory()
    raw0, fused0 = _rotating(clean, 0.0, rng)
    assert fused0 < 1e-6 and raw0 < 1e-6 and clean.attitude_error_rad == 0.0


def test_attitude_error_and_mount_uncertainty_become_pixel_noise(companion):
    """The attitude error always; the mount's stated σ only when not carried as states."""
    c = companion
    assert c.extra_sigma_px() == 0.0
    _rotating(c.history, math.radians(0.5), np.random.default_rng(1))
    px = c.extra_sigma_px()
    assert px == pytest.approx(c.camera.fx * c.history.attitude_error_rad)
    assert px > 0.5
    dets = [type("D", (), {"u_px": c.camera.cx, "v_px": c.camera.cy, "sigma_px": 2.0})()]
    c.detect = lambda img: dets
    (m,) = c._measurements(np.zeros((4, 4, 3), np.uint8))
    assert m.sigma_px == pytest.approx(math.hypot(2.0, px))
    import dataclasses

    c.m = dataclasses.replace(c.m, camera_mount_sigma_rad=math.radians(1.0))
    # the avoider carries the mount as track states (AvoiderConfig.mount_states): no noise
    assert c.avoider.config.mount_states
    assert c.extra_sigma_px() == pytest.approx(c.camera.fx * c.history.attitude_error_rad)
    # carried as white noise instead
    c.avoider.config = dataclasses.replace(c.avoider.config, mount_states=False)
    assert c.extra_sigma_px() == pytest.approx(
        c.camera.fx * math.hypot(math.radians(1.0), c.history.attitude_error_rad)
    )


def test_detections_wait_until_the_attitude_streams_noise_is_known(companion):
    """Until ATT_NOISE_MIN_SAMPLES rate-predicted residuals, a noisy attitude stream is
    neither measured nor fused: a frame taken then carries its whole error (the paper
    flight under noisy_nav: a track born on such a frame failed every later z-test and the
    vehicle passed its sphere at 88 ft). Its detections are not used, and counted."""
    from visavoid.companion.ownship import ATT_NOISE_MIN_SAMPLES

    c = companion
    dets = [type("D", (), {"u_px": c.camera.cx, "v_px": c.camera.cy, "sigma_px": 2.0})()]
    c.detect = lambda img: dets
    img = np.zeros((4, 4, 3), np.uint8)
    _rotating(c.history, math.radians(0.5), np.random.default_rng(2), n=ATT_NOISE_MIN_SAMPLES)
    t_early = (ATT_NOISE_MIN_SAMPLES - 1) * 0.02
    assert math.isnan(c.history.attitude_error_at(t_early))
    assert c._measurements(img, t_early) == [] and c.frames_attitude_unsettled == 1
    c.history.clear()
    _rotating(c.history, math.radians(0.5), np.random.default_rng(2), n=ATT_NOISE_MIN_SAMPLES + 1)
    t_known = ATT_NOISE_MIN_SAMPLES * 0.02
    assert math.isfinite(c.history.attitude_error_at(t_known))
    assert len(c._measurements(img, t_known)) == 1 and c.frames_attitude_unsettled == 1
    # a clean stream is known as soon (its error then 0)
    c.history.clear()
    _rotating(c.history, 0.0, np.random.default_rng(2), n=ATT_NOISE_MIN_SAMPLES + 1)
    assert c.history.attitude_error_at(t_known) == 0.0


def _heartbeat(mode: px4.Px4Mode, status: int):
    msg = mavlink2.MAVLink_heartbeat_message(
        px4.MAV_TYPE_HELICOPTER, px4.MAV_AUTOPILOT_PX4,
        px4.base_mode_for(mode, True), mode.custom_mode, status, 3,
    )  # fmt: skip
    msg.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))
    return msg


@pytest.mark.parametrize("answer", ["reengage", "hold"])
def test_offboard_loss_failsafe_reengages_or_hands_over_as_the_mission_says(companion, answer):
    import dataclasses

    c = companion
    c.m = dataclasses.replace(c.m, on_offboard_loss=answer)
    c.handle_messages([_heartbeat(px4.OFFBOARD, px4.MAV_STATE_ACTIVE)])
    c.link_up = True
    c.runner.phase = Phase.AVOID
    c.handle_messages([_heartbeat(px4.AUTO_LOITER, px4.MAV_STATE_CRITICAL)])
    if answer == "reengage":
        assert c.exit_code is None and c.reengagements == 1
        assert c.runner.phase == Phase.WAIT and not c.was_offboard  # will ask again
    else:
        assert c.exit_code == EXIT_PILOT


def test_pilot_taking_the_vehicle_is_respected_even_when_the_mission_reengages(companion):
    c = companion
    assert c.m.on_offboard_loss == "reengage"  # the paper mission's
    c.handle_messages([_heartbeat(px4.OFFBOARD, px4.MAV_STATE_ACTIVE)])
    c.link_up = True
    c.runner.phase = Phase.AVOID
    c.handle_messages([_heartbeat(px4.POSCTL, px4.MAV_STATE_ACTIVE)])  # no failsafe
    assert c.exit_code == EXIT_PILOT


def test_restart_rejoins_the_leg_the_vehicle_is_on(tmp_path):
    """A ground-start mission (take-off transit, then two avoiding legs): a companion that
    comes back with the vehicle holding half-way along the second leg resumes there, not
    at the take-off waypoint; one that finds it still climbing to it starts there."""
    from visavoid.companion.mission_runner import MissionRunner

    cal = MISSIONS.parent.parent / "data" / "cameras" / "default_640x480.yaml"
    p = tmp_path / "m.toml"
    p.write_text(
        f'name = "g"\ncalibration = "{cal}"\narm = true\ncruise_speed_m_s = 10.0\n'
        "[[waypoints]]\nposition_m = [0.0, 0.0, -30.0]\navoid = false\n"
        "[[waypoints]]\nposition_m = [200.0, 0.0, -30.0]\navoid = true\n"
        "[[waypoints]]\nposition_m = [200.0, 200.0, -30.0]\navoid = true\n"
        "[avoidance]\nd_m = 30.0\nr0_m = [100.0]\nsigma_r_m = 15.0\n"
    )
    m = load_mission(p)
    here = np.array([200.0, 90.0, -30.0])
    assert rejoin_leg(m, here) == 2
    assert rejoin_leg(m, np.array([0.0, 0.0, -10.0])) == 0  # still climbing to take-off
    assert rejoin_leg(m, np.array([1.0, 0.0, -29.5])) == 1  # at it: on to leg 1
    own = OwnShipState(20.0, here, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], np.eye(3))
    r = MissionRunner(m)
    r.begin(own, rejoin=True)
    assert r.leg == 2 and r.waypoint.position_ned_m[1] == 200.0
    r0 = MissionRunner(m)
    r0.begin(own)  # a first start: the mission from its first waypoint
    assert r0.leg == 0


def test_tracks_coast_through_dropped_frames():
    """A straight pass by a sphere with frames lost in bursts of 3 (10 % of starts): its
    track is predicted through each gap and picked up again, no second track is born."""
    mission = load_mission(MISSIONS / "paper.toml")
    cam = CameraModel.from_file(mission.calibration)
    av = make_avoider(mission, cam)
    rng = np.random.default_rng(7)
    obs = np.array([120.0, 8.0, 0.0])
    v = np.array([15.0, 0.0, 0.0])
    wp = np.array([500.0, 0.0, 0.0])
    seen, gaps, burst = set(), 0, 0
    for k in range(150):
        t = k / 30.0
        if burst > 0 or rng.random() < 0.1:
            burst = burst - 1 if burst > 0 else 2
            gaps += 1
            continue
        p = v * t
        own = OwnShipState(t, p, v, [0.0, 0.0, 0.0], np.eye(3))
        u, w = cam.project_point(*(obs - p))
        meas = [PixelMeasurement(u + rng.normal(0, 1), w + rng.normal(0, 1), 2.0)]
        step = av.step(own, meas, wp)
        seen.update(i for i in step.measurement_track_ids if i is not None)
    assert gaps > 20
    assert len(seen) == 1
