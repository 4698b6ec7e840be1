"""The tracks' checkpoint across a companion restart (visavoid.companion.checkpoint).

A tracker fed measurements of two static spheres from a vehicle flying one leg is
written at one vehicle position and read back into another leg's frame at another
position: each obstacle's NED position and covariance come back to rounding, for the
static, constant-velocity and mount-state (inverse-depth) tracks alike; files that must
not be used say why.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.scenarios.scenario import DATA_DIR
from visavoid.companion.checkpoint import (
    CHECKPOINT_MAX_AGE_S,
    CheckpointError,
    read_checkpoint,
    restore,
    snapshot,
    write_checkpoint,
)
from visavoid.core.camera import CameraModel
from visavoid.core.legs import LegFrame
from visavoid.core.tracker import Tracker

CAMERA = CameraModel.from_file(DATA_DIR / "cameras" / "default_640x480.yaml")
#: two static obstacles, NED m
OBSTACLES_NED_M = np.array([[150.0, 8.0, -2.0], [220.0, -12.0, 3.0]])
DIGEST = "ab" * 32


def _tracker(**kw) -> Tracker:
    return Tracker(CAMERA, ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=60.0, r0_guess_m=200.0, **kw)


def _fly(tracker: Tracker, frame: LegFrame, n: int = 40) -> np.ndarray:
    """Step ``tracker`` through n frames of the vehicle flying ``frame``'s leg at 15 m/s,
    the camera along the leg; returns the vehicle's final NED position."""
    R_LN = frame.R_NL.T
    V_L = np.array([15.0, 0.0, 0.0])
    for k in range(n):
        t = k / 30.0
        p_ned = frame.origin_ned_m + frame.R_NL @ (V_L * t)
        z = []
        for X in OBSTACLES_NED_M:
            x_L = R_LN @ (X - p_ned)
            z.append(CAMERA.project_point(*x_L))  # R_CL = I: the camera looks along the leg
        tracker.step(t, 1 / 30.0 if k else 0.0, V_L, np.zeros(3), np.array(z),
                     np.full(len(z), 1.0), np.eye(3))  # fmt: skip
    return frame.origin_ned_m + frame.R_NL @ (V_L * (n - 1) / 30.0)


def _ned(tracker: Tracker, frame: LegFrame, p_ned: np.ndarray):
    return [(p_ned + frame.R_NL @ t.x, frame.R_NL @ t.P @ frame.R_NL.T) for t in tracker.tracks]


@pytest.mark.parametrize(
    "kind",
    [
        {},
        {"motion_model": "constant_velocity", "sigma_v_m_s": 2.0, "sigma_accel": 0.1},
        {"mount_sigma_rad": math.radians(1.0)},
    ],
    ids=["static", "constant_velocity", "mount_states"],
)
def test_tracks_come_back_in_another_leg_frame_at_another_place(tmp_path, kind):
    leg_a = LegFrame.between(np.zeros(3), np.array([400.0, 0.0, 0.0]))
    tr = _tracker(**kind)
    p_a = _fly(tr, leg_a)
    assert len(tr.tracks) == 2
    before = _ned(tr, leg_a, p_a)
    path = tmp_path / "state.json"
    write_checkpoint(path, DIGEST, 1.3, 0, tr, leg_a, p_a)
    # the restarted companion: a leg turned 40 deg and climbing, the vehicle 12 m away
    p_b = p_a + np.array([3.0, 11.0, -4.0])
    leg_b = LegFrame.between(p_b, p_b + 300.0 * np.array([math.cos(0.7), math.sin(0.7), -0.1]))
    fresh = _tracker(**kind)
    ck = read_checkpoint(path, DIGEST, 3.3)
    assert ck.leg_origin_ned_m == pytest.approx(tuple(leg_a.origin_ned_m)), "leg origin"
    n = restore(ck, fresh, leg_b, p_b, 1.3)
    assert n == 2 and fresh.n_created == tr.n_created
    for (X0, P0), (X1, P1), t0, t1 in zip(before, _ned(fresh, leg_b, p_b), tr.tracks,
                                         fresh.tracks, strict=True):  # fmt: skip
        assert np.allclose(X1, X0, atol=1e-9), f"track {t0.track_id} position {X1} vs {X0}"
        assert np.allclose(P1, P0, rtol=1e-9, atol=1e-9), f"track {t0.track_id} covariance"
        assert (t1.track_id, t1.n_updates, t1.r0_m) == (t0.track_id, t0.n_updates, t0.r0_m)
    # and the restored tracks take the next frame's measurements
    frame_p = p_b
    z = np.array([CAMERA.project_point(*(leg_b.R_NL.T @ (X - frame_p))) for X in OBSTACLES_NED_M])
    res = fresh.step(1.4, 0.0, np.zeros(3), np.zeros(3), z, np.full(2, 1.0), np.eye(3))
    assert sorted(res.updated_ids) == sorted(t.track_id for t in tr.tracks), res


def test_a_moving_track_is_carried_along_its_velocity_over_the_gap(tmp_path):
    leg = LegFrame.between(np.zeros(3), np.array([400.0, 0.0, 0.0]))
    tr = _tracker(motion_model="constant_velocity", sigma_v_m_s=2.0, sigma_accel=0.1)
    p = _fly(tr, leg)
    tr.tracks[0].v = np.array([0.0, 5.0, 0.0])  # F_L = NED here
    doc = snapshot(tr, leg, p)
    assert doc[0]["velocity_ned_m_s"] == [0.0, 5.0, 0.0]
    path = tmp_path / "s.json"
    write_checkpoint(path, DIGEST, 2.0, 0, tr, leg, p)
    fresh = _tracker(motion_model="constant_velocity", sigma_v_m_s=2.0, sigma_accel=0.1)
    restore(read_checkpoint(path, DIGEST, 4.0), fresh, leg, p, 4.0)
    moved = leg.R_NL @ (fresh.tracks[0].x - tr.tracks[0].x)
    assert np.allclose(moved, [0.0, 10.0, 0.0]), moved


def test_checkpoints_that_must_not_be_used_say_why(tmp_path):
    leg = LegFrame.between(np.zeros(3), np.array([400.0, 0.0, 0.0]))
    tr = _tracker()
    p = _fly(tr, leg, 10)
    path = tmp_path / "state.json"
    with pytest.raises(CheckpointError, match="no checkpoint"):
        read_checkpoint(path, DIGEST, 1.0)
    write_checkpoint(path, DIGEST, 10.0, 0, tr, leg, p)
    assert not (tmp_path / "state.json.tmp").exists()  # written whole, then renamed
    with pytest.raises(CheckpointError, match="another mission"):
        read_checkpoint(path, "cd" * 32, 11.0)
    with pytest.raises(CheckpointError, match="s old"):
        read_checkpoint(path, DIGEST, 10.0 + CHECKPOINT_MAX_AGE_S + 1.0)
    with pytest.raises(CheckpointError, match="s old"):
        read_checkpoint(path, DIGEST, 9.0)  # from the future: another flight's
    good = path.read_text()
    path.write_text(good[: len(good) // 2])  # cut short
    with pytest.raises(CheckpointError, match="unreadable"):
        read_checkpoint(path, DIGEST, 11.0)
    doc = json.loads(good)
    doc["tracks"][0]["P_ned_m2"] = [[math.nan] * 3] * 3
    path.write_text(json.dumps(doc))
    fresh = _tracker()
    with pytest.raises(CheckpointError, match="not finite"):
        restore(read_checkpoint(path, DIGEST, 11.0), fresh, leg, p, 11.0)
    assert fresh.tracks == []  # unchanged
    doc = json.loads(good)
    doc["leg_origin_ned_m"] = [0.0, math.inf, 0.0]
    path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="leg_origin_ned_m"):
        read_checkpoint(path, DIGEST, 11.0)
    del doc["leg_origin_ned_m"]  # a file of before the field: its tracks still come back
    path.write_text(json.dumps(doc))
    assert read_checkpoint(path, DIGEST, 11.0).leg_origin_ned_m is None
    path.write_text(good)
    with pytest.raises(CheckpointError, match="another kind"):
        restore(read_checkpoint(path, DIGEST, 11.0), _tracker(mount_sigma_rad=0.01), leg, p, 11)
