"""Own-ship history: interpolation at a frame's capture time on the vehicle clock."""

import math

import numpy as np
import pytest

from mavlink_bridge.rotations import quat_to_R
from visavoid.companion.ownship import OwnShipHistory, StaleOwnShipError


def yaw_quat(psi):
    return np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])


A = np.array([0.5, -1.0, 0.3])
V0 = np.array([15.0, 1.0, -0.5])
P0 = np.array([60.0, 2.0, -120.0])
YAW_RATE = 0.2


def truth(t):
    return P0 + V0 * t + 0.5 * A * t * t, V0 + A * t, yaw_quat(YAW_RATE * t)


def filled(pos_hz=30.0, att_hz=50.0, t_end=2.0):
    h = OwnShipHistory()
    # interleave the two streams in time order, as they arrive
    events = [(k / pos_hz, "p") for k in range(int(t_end * pos_hz) + 1)]
    events += [(k / att_hz, "q") for k in range(int(t_end * att_hz) + 1)]
    for t, kind in sorted(events):
        p, v, q = truth(t)
        if kind == "p":
            h.add_position(t, p, v)
        else:
            h.add_attitude(t, q, (0.0, 0.0, YAW_RATE))
    return h


def test_interpolation_exact_for_constant_acceleration_and_rate():
    h = filled()
    for t in (0.51, 1.0, 1.2345, 1.99):
        s = h.at(t)
        p, v, q = truth(t)
        np.testing.assert_allclose(s.position_ned_m, p, atol=1e-9)
        np.testing.assert_allclose(s.velocity_ned_m_s, v, atol=1e-9)
        np.testing.assert_allclose(s.accel_ned_m_s2, A, atol=1e-9)
        np.testing.assert_allclose(s.R_LB, quat_to_R(q), atol=1e-9)
        assert s.time_s == t


def test_extrapolation_and_strict_mode():
    h = filled(t_end=1.0)
    t = 1.05  # past the newest samples
    s = h.at(t)
    p, _, q = truth(t)
    np.testing.assert_allclose(s.position_ned_m, p, atol=1e-9)
    np.testing.assert_allclose(s.R_LB, quat_to_R(q), atol=1e-9)  # integrated rates
    # strict: ignore the sample stamped exactly at t, extrapolate from earlier ones
    s_strict = h.at(1.0, strict=True)
    p1, _, q1 = truth(1.0)
    np.testing.assert_allclose(s_strict.position_ned_m, p1, atol=1e-9)
    np.testing.assert_allclose(s_strict.R_LB, quat_to_R(q1), atol=1e-9)
    # and strict does not change when the sample at t is missing
    h2 = filled(t_end=1.0 - 1e-3)
    np.testing.assert_allclose(h2.at(1.0, strict=True).position_ned_m, s_strict.position_ned_m)


def test_stale_and_empty():
    h = OwnShipHistory(max_extrapolation_s=0.2)
    with pytest.raises(StaleOwnShipError, match="no position"):
        h.at(0.0)
    h.add_position(1.0, P0, V0)
    with pytest.raises(StaleOwnShipError, match="no attitude"):
        h.at(1.0)
    h.add_attitude(1.0, yaw_quat(0.0))
    assert h.ready()
    h.at(1.1)
    with pytest.raises(StaleOwnShipError, match="older"):
        h.at(1.3)
    with pytest.raises(StaleOwnShipError, match="before"):
        h.at(0.5)


def test_bad_samples_ignored_and_reboot_clears():
    h = filled(t_end=1.0)
    n = len(h._pt)
    h.add_position(1.5, [math.nan, 0, 0], V0)
    h.add_attitude(1.5, [0.0, 0.0, 0.0, 0.0])
    assert len(h._pt) == n and h.latest_time_s == pytest.approx(1.0)
    h.add_position(0.9, P0, V0)  # slightly out of order: dropped
    assert len(h._pt) == n
    h.add_position(-5.0 + 0.0, P0, V0)  # far back in time: vehicle rebooted
    assert len(h._pt) == 1 and not h._qt


def test_horizon_trims_old_samples():
    h = OwnShipHistory(horizon_s=0.5)
    for k in range(100):
        h.add_position(k * 0.1, P0, V0)
    assert h._pt[0] >= 9.9 - 0.5 - 1e-9
