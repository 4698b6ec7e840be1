"""Determinism: the same inputs in fresh instances give bit-identical truth logs."""

import numpy as np

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import Setpoint
from sim.vehicle.jsbsim_model import JSBSimVehicle
from sim.vehicle.point_mass import PointMassVehicle

HOME = HomePoint(32.3589, -84.9485, 100.0)
P0 = (200 * FT_TO_M, 0.0, -400 * FT_TO_M)
V0 = (50 * FT_TO_M, 0.0, 0.0)


def _script(veh, n=1200):
    rows = []
    for k in range(n):
        if k == 100:
            veh.set_setpoint(
                Setpoint(velocity_ned_m_s=(V0[0], 1.0, -0.5), accel_ned_m_s2=(0.0, 1.5, -0.9))
            )
        if k == 400:
            veh.set_setpoint(Setpoint(accel_ned_m_s2=(0.2, -1.0, 0.3), yaw_rate_rad_s=0.2))
        if k == 700:
            veh.hold()
        if k == 900:
            veh.set_setpoint(Setpoint(position_ned_m=(P0[0] + 200, 5.0, P0[2]), yaw_rad=1.0))
        tr = veh.step()
        rows.append(
            np.concatenate(
                [
                    [tr.time_s, float(tr.on_ground)],
                    tr.position_ned_m,
                    tr.velocity_ned_m_s,
                    tr.accel_ned_m_s2,
                    tr.q_LB,
                    tr.rates_frd_rad_s,
                ]
            )
        )
    return np.array(rows)


def test_jsbsim_fresh_instances_bit_identical():
    a = _script(JSBSimVehicle(HOME, P0, V0, 0.0))
    b = _script(JSBSimVehicle(HOME, P0, V0, 0.0))
    assert np.all(np.isfinite(a))
    assert a.tobytes() == b.tobytes()
    # and the script really moved the vehicle
    assert np.ptp(a[:, 3]) > 1.0


def test_jsbsim_instance_interleaving_does_not_leak_state():
    """Two instances stepped alternately match one stepped alone."""
    alone = _script(JSBSimVehicle(HOME, P0, V0, 0.0), 300)
    x, y = JSBSimVehicle(HOME, P0, V0, 0.0), JSBSimVehicle(HOME, P0, (0, 0, 0), 0.0)
    rows = []
    for k in range(300):
        if k == 100:
            x.set_setpoint(
                Setpoint(velocity_ned_m_s=(V0[0], 1.0, -0.5), accel_ned_m_s2=(0.0, 1.5, -0.9))
            )
        tr = x.step()
        y.step()
        rows.append(tr)
    got = np.array([r.position_ned_m for r in rows])
    np.testing.assert_array_equal(got, alone[:, 2:5])


def test_point_mass_fresh_instances_bit_identical():
    a = _script(PointMassVehicle(P0, V0, 0.0))
    b = _script(PointMassVehicle(P0, V0, 0.0))
    assert a.tobytes() == b.tobytes()
