"""Leg frames (visavoid.core.legs): the paper's F_L for a leg in any direction."""

import math

import numpy as np
import pytest

from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.legs import LegFrame
from visavoid.core.types import InputError, OwnShipState, PixelMeasurement


def _R_yaw(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("heading_deg", [0.0, 45.0, 90.0, 180.0, 270.0, 333.0])
@pytest.mark.parametrize("climb_deg", [0.0, 10.0, -20.0])
def test_axes_along_right_and_below_the_leg(heading_deg, climb_deg):
    psi, gam = math.radians(heading_deg), math.radians(climb_deg)
    start = np.array([10.0, -20.0, -100.0])
    L = 350.0
    x = np.array([math.cos(gam) * math.cos(psi), math.cos(gam) * math.sin(psi), -math.sin(gam)])
    f = LegFrame.between(start, start + L * x)
    R = f.R_NL
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12, err_msg="R_NL not orthonormal")
    assert np.linalg.det(R) == pytest.approx(1.0), "R_NL not right-handed"
    np.testing.assert_allclose(R[:, 0], x, atol=1e-12, err_msg="x is not along the leg")
    # y: horizontal, to the right of the heading (east for a leg to the north)
    np.testing.assert_allclose(R[:, 1], [-math.sin(psi), math.cos(psi), 0.0], atol=1e-12)
    assert R[2, 2] > 0.0, "z must point below the leg"
    assert f.length_m == pytest.approx(L)
    assert math.degrees(f.heading_rad) % 360.0 == pytest.approx(heading_deg % 360.0)
    assert math.degrees(f.climb_rad) == pytest.approx(climb_deg)
    np.testing.assert_allclose(f.point_to_leg(f.waypoint_ned_m), [L, 0.0, 0.0], atol=1e-9)
    p = np.array([3.0, 4.0, -5.0])
    np.testing.assert_allclose(f.point_to_ned(f.point_to_leg(p)), p, atol=1e-12)


def test_own_ship_in_the_leg_frame():
    f = LegFrame.between([0.0, 0.0, -50.0], [0.0, 300.0, -50.0])  # east
    own = OwnShipState(
        2.0, [1.0, 100.0, -52.0], [0.0, 15.0, 0.5], [0.0, 0.0, 0.1], _R_yaw(math.pi / 2)
    )
    L = f.own_to_leg(own)
    np.testing.assert_allclose(L.position_ned_m, [100.0, -1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(L.velocity_ned_m_s, [15.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(L.R_LB, np.eye(3), atol=1e-12, err_msg="facing the leg: body = F_L")
    assert f.along_track_m([0.0, 300.1, -40.0]) > f.length_m  # the waypoint plane crossed


def test_a_leg_without_direction_or_heading_is_refused():
    with pytest.raises(InputError, match="no direction"):
        LegFrame.between([1.0, 2.0, 3.0], [1.0, 2.0, 3.5])
    with pytest.raises(InputError, match="from horizontal"):
        LegFrame.between([0.0, 0.0, 0.0], [1.0, 0.0, -50.0])


def test_tracks_keep_their_ned_position_when_the_avoider_moves_to_the_next_leg():
    cam = CameraModel.from_hfov(640, 480, 60.0)
    av = Avoider(AvoiderConfig(r0_guess_m=150.0), cam)
    north = LegFrame.between([0.0, 0.0, -100.0], [500.0, 0.0, -100.0])
    own = OwnShipState(0.0, [0.0, 0.0, -100.0], [15.0, 0.0, 0.0], [0.0] * 3, np.eye(3))
    av.step(north.own_to_leg(own), [PixelMeasurement(400.0, 250.0, 2.0)], north.waypoint_leg_m)
    tr = av.tracker.tracks[0]
    x_ned, P_ned = north.to_ned(tr.x), north.R_NL @ tr.P @ north.R_NL.T
    east = LegFrame.between([0.0, 0.0, -100.0], [0.0, 400.0, -80.0])  # east, climbing
    av.rotate_frame(east.R_NL.T @ north.R_NL)
    tr = av.tracker.tracks[0]
    np.testing.assert_allclose(east.to_ned(tr.x), x_ned, atol=1e-9, err_msg="track position")
    np.testing.assert_allclose(east.R_NL @ tr.P @ east.R_NL.T, P_ned, atol=1e-9, err_msg="P")
    np.testing.assert_allclose(east.to_ned(av._prev.velocity_ned_m_s), [15.0, 0.0, 0.0], atol=1e-9)
