"""Trim: own Newton solve on controls and attitude; residuals far below 0.01 ft/s^2."""

import math

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import HomePoint
from sim.vehicle.fdm import GTMaxFdm
from sim.vehicle.trim import trim_flight

HOME = HomePoint(32.3589, -84.9485, 100.0)
P0 = (200 * FT_TO_M, 0.0, -400 * FT_TO_M)
TOL_M_S2 = 0.01 * FT_TO_M  # acceptance: residual body accelerations < 0.01 ft/s^2


@pytest.mark.parametrize(
    "v, yaw, pitch_deg",
    [((50 * FT_TO_M, 0.0, 0.0), 0.0, (-2.5, -1.5)), ((0.0, 0.0, 0.0), 1.0, (-0.1, 0.1))],
)
def test_trim_400ft_residuals_and_attitude(v, yaw, pitch_deg):
    f = GTMaxFdm(HOME, 120.0)
    tr = trim_flight(f, P0, v, yaw)
    assert max(abs(x) for x in tr.residual_accel_m_s2) < TOL_M_S2
    assert max(abs(x) for x in tr.residual_ang_accel_rad_s2) < 1e-6
    roll, pitch, yaw_out = tr.euler_rad
    assert pitch_deg[0] < math.degrees(pitch) < pitch_deg[1]
    assert -5.0 < math.degrees(roll) < -2.0  # leans left against the tail-rotor side force
    assert yaw_out == yaw
    assert all(-1.0 < c < 1.0 for c in tr.controls)


def test_trimmed_state_stays_put_open_loop():
    f = GTMaxFdm(HOME, 120.0)
    v = (50 * FT_TO_M, 0.0, 0.0)
    trim_flight(f, P0, v, 0.0)
    for _ in range(600):  # 5 s with the controls frozen
        f.run()
    s = f.state()
    np.testing.assert_allclose(s.velocity_ned_m_s, v, atol=0.01)
    np.testing.assert_allclose(s.position_ned_m, np.array(P0) + 5.0 * np.array(v), atol=0.02)
