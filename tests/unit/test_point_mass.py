"""Point-mass vehicle: eqs. (1)-(2) with a first-order lag behind the Vehicle seam."""

import math

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import load_scenario
from sim.vehicle.base import Setpoint, SetpointError
from sim.vehicle.factory import make_vehicle
from sim.vehicle.point_mass import PointMassVehicle

HZ = 120.0
V0 = (50 * FT_TO_M, 0.0, 0.0)
P0 = (200 * FT_TO_M, 0.0, -400 * FT_TO_M)


def _fly(veh, seconds):
    return [veh.step() for _ in range(round(seconds * HZ))]


def test_airborne_start_flies_straight_and_level_uncommanded():
    veh = PointMassVehicle(P0, V0, 0.0, airborne=True, physics_hz=HZ)
    assert veh.mode == "setpoint" and veh.armed
    tr = _fly(veh, 10.0)[-1]
    assert tr.time_s == pytest.approx(10.0)
    np.testing.assert_allclose(tr.position_ned_m, np.array(P0) + 10.0 * np.array(V0), atol=1e-9)
    np.testing.assert_allclose(tr.velocity_ned_m_s, V0, atol=1e-12)
    roll, pitch, yaw = tr.euler_rad
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and abs(yaw) < 1e-12
    assert not tr.on_ground


def test_acceleration_only_follows_first_order_lag_and_double_integral():
    veh = PointMassVehicle(P0, V0, 0.0, physics_hz=HZ, tau_s=0.25)
    a_c = 5 * FT_TO_M
    veh.set_setpoint(Setpoint(accel_ned_m_s2=(0.0, a_c, 0.0)))
    log = _fly(veh, 3.0)
    t = np.array([x.time_s for x in log])
    ay = np.array([x.accel_ned_m_s2[1] for x in log])
    y = np.array([x.position_ned_m[1] for x in log])
    tau = 0.25
    np.testing.assert_allclose(ay, a_c * (1 - np.exp(-t / tau)), atol=1e-9)
    y_exact = a_c * (t**2 / 2 - tau * t + tau**2 * (1 - np.exp(-t / tau)))
    np.testing.assert_allclose(y, y_exact, atol=1e-9)
    # north speed untouched, attitude rolls right (positive) for an eastward push
    assert log[-1].velocity_ned_m_s[0] == pytest.approx(V0[0])
    roll = log[-1].euler_rad[0]
    assert roll == pytest.approx(math.atan2(ay[-1], 9.80665), abs=1e-6)
    assert log[-1].rates_frd_rad_s[0] > 0 or abs(log[-1].rates_frd_rad_s[0]) < 1e-3


def test_velocity_plus_feedforward_step_the_companions_way():
    veh = PointMassVehicle(P0, V0, 0.0, physics_hz=HZ)
    a_c = 5 * FT_TO_M
    vy = 0.0
    acc = []
    for _ in range(round(3 * HZ)):
        vy += a_c / HZ
        veh.set_setpoint(Setpoint(velocity_ned_m_s=(V0[0], vy, 0.0), accel_ned_m_s2=(0, a_c, 0)))
        acc.append(veh.step().accel_ned_m_s2[1])
    acc = np.array(acc)
    t90 = np.argmax(acc >= 0.9 * a_c) / HZ
    assert t90 < 0.6
    assert acc.max() < 1.15 * a_c
    assert abs(acc[-1] - a_c) < 0.2 * FT_TO_M


def test_position_setpoint_converges_and_respects_velocity_limit():
    veh = PointMassVehicle(P0, (0, 0, 0), 0.0, physics_hz=HZ)
    target = (P0[0] + 100.0, P0[1] - 50.0, P0[2] + 5.0)
    veh.set_setpoint(Setpoint(position_ned_m=target))
    log = _fly(veh, 40.0)
    vmax = max(math.hypot(x.velocity_ned_m_s[0], x.velocity_ned_m_s[1]) for x in log)
    # the velocity target is clipped; the lagged vehicle overshoots it a little (as PX4)
    assert vmax <= 1.15 * veh.ctrl.limits.vel_xy_max_m_s
    np.testing.assert_allclose(log[-1].position_ned_m, target, atol=0.05)


def test_tilt_limit_honoured_under_saturating_command():
    veh = PointMassVehicle(P0, V0, 0.0, physics_hz=HZ)
    veh.set_setpoint(Setpoint(accel_ned_m_s2=(0.0, 60.0, 0.0)))
    log = _fly(veh, 3.0)
    tilt = [math.acos(max(-1, min(1, x.R_LB[2, 2]))) for x in log]
    assert max(tilt) <= math.radians(45.0) + 1e-9
    assert max(tilt) > math.radians(44.0)  # the command really saturates
    assert abs(log[-1].accel_ned_m_s2[2]) < 1e-6  # vertical priority: height kept


@pytest.mark.parametrize(
    "bad",
    [
        Setpoint(velocity_ned_m_s=(1.0, math.nan, 0.0)),
        Setpoint(velocity_ned_m_s=(1.0, math.inf, 0.0)),
        Setpoint(accel_ned_m_s2=(1e3, 0.0, 0.0)),
        Setpoint(position_ned_m=(0.0, 0.0, -1e7)),
        Setpoint(position_ned_m=(0, 0, -10), accel_ned_m_s2=(0, 1, 0)),  # not accepted by PX4
        Setpoint(),  # nothing used
        Setpoint(velocity_ned_m_s=(1.0, 0.0, 0.0), yaw_rad=math.inf),
        Setpoint(velocity_ned_m_s=(1.0, 0.0, 0.0), yaw_rate_rad_s=100.0),
    ],
)
def test_bad_setpoints_rejected_previous_kept(bad):
    veh = PointMassVehicle(P0, V0, 0.0, physics_hz=HZ)
    good = Setpoint(velocity_ned_m_s=(V0[0], 1.0, 0.0))
    veh.set_setpoint(good)
    with pytest.raises(SetpointError):
        veh.set_setpoint(bad)
    assert veh.ctrl.setpoint is good
    tr = _fly(veh, 5.0)[-1]
    assert tr.velocity_ned_m_s[1] == pytest.approx(1.0, abs=0.1)


def test_takeoff_hold_and_land_from_the_ground():
    veh = PointMassVehicle((3.0, 4.0, 0.0), (0, 0, 0), 0.3, airborne=False, physics_hz=HZ)
    assert veh.truth().on_ground and not veh.armed
    _fly(veh, 1.0)
    assert veh.truth().on_ground and veh.truth().position_ned_m[2] == 0.0
    veh.set_armed(True)
    veh.takeoff(400 * FT_TO_M)
    log = _fly(veh, 70.0)
    assert not log[-1].on_ground and veh.mode == "hold"
    assert log[-1].position_ned_m[2] == pytest.approx(-400 * FT_TO_M, abs=0.1)
    assert max(-x.velocity_ned_m_s[2] for x in log) <= 1.4 * veh.ctrl.limits.takeoff_speed_m_s
    np.testing.assert_allclose(log[-1].position_ned_m[:2], (3.0, 4.0), atol=1e-6)
    assert log[-1].euler_rad[2] == pytest.approx(0.3, abs=1e-6)
    veh.land()
    log = _fly(veh, 120.0)
    assert log[-1].on_ground and veh.mode == "idle"
    np.testing.assert_allclose(log[-1].position_ned_m, (3.0, 4.0, 0.0), atol=1e-6)
    touchdown = next(x for x in log if x.on_ground)
    assert touchdown.time_s < log[-1].time_s


def test_disarmed_in_air_falls():
    veh = PointMassVehicle(P0, (0, 0, 0), 0.0, physics_hz=HZ)
    veh.set_armed(False)
    tr = _fly(veh, 2.0)[-1]
    assert tr.velocity_ned_m_s[2] > 15.0


def test_deterministic_fresh_instances():
    def run():
        veh = PointMassVehicle(P0, V0, 0.2, physics_hz=HZ)
        out = []
        for k in range(600):
            if k == 60:
                veh.set_setpoint(Setpoint(accel_ned_m_s2=(0.1, 1.0, -0.5), yaw_rate_rad_s=0.1))
            if k == 300:
                veh.hold()
            tr = veh.step()
            out.append(
                np.concatenate([[tr.time_s], tr.position_ned_m, tr.q_LB, tr.rates_frd_rad_s])
            )
        return np.array(out)

    assert run().tobytes() == run().tobytes()


def test_make_vehicle_point_mass_from_scenario(tmp_path):
    p = tmp_path / "pm.toml"
    p.write_text(
        '[vehicle]\nmodel = "point_mass"\n[home]\nlat_deg = 32.0\nlon_deg = -84.0\nalt_m = 100.0\n'
        "[start]\nposition_ft = [200.0, 0.0, -400.0]\nvelocity_ft_s = [50.0, 0.0, 0.0]\n"
        "attitude_deg = [0.0, 0.0, 90.0]\n[sim]\nphysics_hz = 100.0\n"
    )
    veh = make_vehicle(load_scenario(p))
    assert isinstance(veh, PointMassVehicle) and veh.physics_hz == 100.0
    tr = veh.step()
    assert tr.time_s == pytest.approx(0.01)
    np.testing.assert_allclose(tr.position_ned_m, np.array([200.0 + 0.5, 0, -400]) * FT_TO_M)
    assert tr.euler_rad[2] == pytest.approx(math.pi / 2)


def test_hold_on_the_ground_stays_landed():
    veh = PointMassVehicle((1.0, 2.0, 0.0), (0, 0, 0), 0.0, airborne=False, physics_hz=HZ)
    veh.set_armed(True)
    veh.hold()
    assert veh.mode == "idle"
    tr = _fly(veh, 2.0)[-1]
    assert tr.on_ground and tr.position_ned_m[2] == 0.0
