"""JSBSim rotorcraft + PX4-like cascade: issue 3's acceptance flights.

Units: the acceptance figures are in ft, ft/s, ft/s^2 (the paper's); the vehicle
is SI, so every figure is converted with FT_TO_M here, once.
"""

import math

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import HomePoint, load_scenario
from sim.vehicle.base import Setpoint, SetpointError
from sim.vehicle.factory import make_vehicle
from sim.vehicle.jsbsim_model import JSBSimVehicle
from sim.vehicle.point_mass import PointMassVehicle

HZ = 120.0
HOME = HomePoint(32.3589, -84.9485, 100.0)
P0 = (200 * FT_TO_M, 0.0, -400 * FT_TO_M)
V0 = (50 * FT_TO_M, 0.0, 0.0)


def _fly(veh, seconds):
    return [veh.step() for _ in range(round(seconds * HZ))]


def _companion_step(veh, axis, a_ft, seconds, with_velocity=True):
    """Fly a constant acceleration the companion's way: velocity reference = V0 +
    integral of the acceleration, sent with the acceleration as feed-forward."""
    a = a_ft * FT_TO_M
    vref = list(V0)
    acc, fwd = [], []
    for _ in range(round(seconds * HZ)):
        vref[axis] += a / HZ
        ff = [0.0, 0.0, 0.0]
        ff[axis] = a
        if with_velocity:
            veh.set_setpoint(Setpoint(velocity_ned_m_s=tuple(vref), accel_ned_m_s2=tuple(ff)))
        else:
            veh.set_setpoint(Setpoint(accel_ned_m_s2=tuple(ff)))
        tr = veh.step()
        acc.append(tr.accel_ned_m_s2[axis] / FT_TO_M)
        fwd.append(tr.velocity_ned_m_s[0] / FT_TO_M)
    return np.array(acc), np.array(fwd)


def _metrics(acc, a_ft):
    y = acc / a_ft
    t90 = np.argmax(y >= 0.9) / HZ
    overshoot = y.max() - 1.0
    steady_err = np.abs(acc[-round(0.5 * HZ) :] - a_ft).max()
    return t90, overshoot, steady_err


def test_trimmed_start_then_60s_straight_flight_from_the_paper_scenario():
    veh = make_vehicle(load_scenario("paper"))
    assert isinstance(veh, JSBSimVehicle) and veh.mode == "setpoint" and veh.armed
    assert max(abs(x) for x in veh.trim.residual_accel_m_s2) < 0.01 * FT_TO_M
    assert -2.5 < math.degrees(veh.trim.euler_rad[1]) < -1.5  # ~2 deg nose down at 50 ft/s
    log = _fly(veh, 60.0)
    t = np.array([x.time_s for x in log])
    pos = np.array([x.position_ned_m for x in log])
    vel = np.array([x.velocity_ned_m_s for x in log])
    ref = np.array(P0) + np.outer(t, V0)
    assert t[-1] == pytest.approx(60.0)
    assert np.linalg.norm(pos - ref, axis=1).max() < 1.0 * FT_TO_M
    assert np.abs(np.linalg.norm(vel, axis=1) - V0[0]).max() < 0.2 * FT_TO_M


def test_hover_held_60s():
    veh = JSBSimVehicle(HOME, P0, (0.0, 0.0, 0.0), 0.7)
    log = _fly(veh, 60.0)
    pos = np.array([x.position_ned_m for x in log])
    vel = np.array([x.velocity_ned_m_s for x in log])
    assert np.linalg.norm(pos - np.array(P0), axis=1).max() < 1.0 * FT_TO_M
    assert np.linalg.norm(vel, axis=1).max() < 0.2 * FT_TO_M
    assert log[-1].euler_rad[2] == pytest.approx(0.7, abs=1e-3)


@pytest.mark.parametrize("axis, a_ft", [(1, 5.0), (1, -5.0), (2, 3.0), (2, -3.0)])
def test_velocity_plus_feedforward_steps(axis, a_ft):
    veh = JSBSimVehicle(HOME, P0, V0, 0.0)
    acc, fwd = _companion_step(veh, axis, a_ft, 3.0)
    t90, overshoot, steady_err = _metrics(acc, a_ft)
    assert t90 < 0.6
    assert overshoot < 0.15
    assert steady_err < 0.2
    assert np.abs(fwd - 50.0).max() < 1.0


@pytest.mark.parametrize("axis, a_ft", [(1, 5.0), (2, 3.0), (2, -3.0)])
def test_acceleration_only_setpoints_tracked(axis, a_ft):
    """No velocity loop (PX4 semantics); the drag/damping feed-forward keeps the
    steady error small (measured: ~0.02 ft/s^2 lateral, ~0.005 ft/s^2 vertical)."""
    veh = JSBSimVehicle(HOME, P0, V0, 0.0)
    acc, fwd = _companion_step(veh, axis, a_ft, 3.0, with_velocity=False)
    t90, overshoot, steady_err = _metrics(acc, a_ft)
    assert t90 < 0.6 and overshoot < 0.15
    assert steady_err < 0.1
    assert np.abs(fwd - 50.0).max() < 1.0


def test_lateral_s_manoeuvre_position_error():
    """Lane change: +5 ft/s^2 for 1 s, -5 ft/s^2 for 1 s (5 ft offset), then 2 s
    straight; position stays within 2 ft of the commanded double integral."""
    veh = JSBSimVehicle(HOME, P0, V0, 0.0)
    a = 5.0 * FT_TO_M
    vy = y = 0.0
    err = []
    for k in range(round(4 * HZ)):
        t = k / HZ
        ay = a if t < 1.0 else (-a if t < 2.0 else 0.0)
        y += vy / HZ + 0.5 * ay / HZ**2
        vy += ay / HZ
        veh.set_setpoint(Setpoint(velocity_ned_m_s=(V0[0], vy, 0.0), accel_ned_m_s2=(0, ay, 0)))
        err.append(veh.step().position_ned_m[1] - y)
    err = np.abs(np.array(err)) / FT_TO_M
    assert y / FT_TO_M == pytest.approx(5.0, abs=0.05)
    assert err.max() < 2.0
    assert err[-1] < 0.2


def _tilt_deg(tr):
    return math.degrees(math.acos(max(-1.0, min(1.0, tr.R_LB[2, 2]))))


def test_tilt_limit_under_saturating_velocity_command():
    veh = JSBSimVehicle(HOME, P0, V0, 0.0)
    veh.set_setpoint(Setpoint(velocity_ned_m_s=(V0[0], 15.0, 0.0)))
    log = _fly(veh, 4.0)
    tilt = [_tilt_deg(x) for x in log]
    assert max(tilt) > 44.0  # the command does saturate
    assert max(tilt) < 45.5  # 45 deg limit (+ transient)
    down = np.array([x.position_ned_m[2] for x in log])
    assert np.abs(down - P0[2]).max() < 3.0  # vertical kept first


def test_closed_loop_attitude_mode_is_well_damped():
    """Short lateral/longitudinal acceleration pulses; the free roll / pitch rate
    oscillation afterwards decays with a damping ratio >= 0.4 (log decrement of
    successive half cycles)."""
    for axis, rate_index in ((1, 0), (0, 1)):
        veh = JSBSimVehicle(HOME, P0, (0.0, 0.0, 0.0), 0.0)
        rates = []
        for k in range(round(3 * HZ)):
            a = [0.0, 0.0, 0.0]
            a[axis] = 5 * FT_TO_M if k < 0.2 * HZ else 0.0
            veh.set_setpoint(Setpoint(accel_ned_m_s2=tuple(a)))
            rates.append(veh.step().rates_frd_rad_s[rate_index])
        r = np.array(rates)
        ext = [abs(r[i]) for i in range(1, len(r) - 1) if (r[i] - r[i - 1]) * (r[i + 1] - r[i]) < 0]
        ext = [e for e in ext if e > 1e-4]
        assert len(ext) >= 3
        ratio = max(ext[k + 1] / ext[k] for k in range(2, len(ext) - 1))
        delta = math.log(1.0 / ratio)
        zeta = delta / math.sqrt(math.pi**2 + delta**2)
        assert zeta >= 0.4, (axis, zeta)


def test_takeoff_to_400ft_hold_and_land():
    veh = JSBSimVehicle(HOME, (10.0, 5.0, 0.0), (0.0, 0.0, 0.0), 0.5, airborne=False)
    assert not veh.armed
    log = _fly(veh, 1.0)
    assert log[-1].on_ground
    veh.set_armed(True)
    veh.takeoff(400 * FT_TO_M)
    log = _fly(veh, 70.0)
    assert veh.mode == "hold" and not log[-1].on_ground
    assert log[-1].position_ned_m[2] == pytest.approx(-400 * FT_TO_M, abs=0.3)
    np.testing.assert_allclose(log[-1].position_ned_m[:2], (10.0, 5.0), atol=0.3)
    assert max(-x.velocity_ned_m_s[2] for x in log) < 1.15 * veh.ctrl.limits.takeoff_speed_m_s
    veh.land()
    log = _fly(veh, 100.0)
    assert log[-1].on_ground and veh.mode == "idle"
    first = next(x for x in log if x.on_ground)
    assert first.velocity_ned_m_s[2] < 1.0  # touchdown at the slow landing speed
    np.testing.assert_allclose(log[-1].position_ned_m[:2], (10.0, 5.0), atol=0.5)
    veh.hold()  # hold while landed: stays landed (idle)
    assert veh.mode == "idle"
    assert _fly(veh, 1.0)[-1].on_ground
    veh.set_armed(False)
    assert _fly(veh, 2.0)[-1].on_ground


@pytest.mark.parametrize(
    "bad",
    [
        Setpoint(velocity_ned_m_s=(math.nan, 0.0, 0.0)),
        Setpoint(accel_ned_m_s2=(0.0, math.inf, 0.0)),
        Setpoint(velocity_ned_m_s=(500.0, 0.0, 0.0)),
        Setpoint(position_ned_m=(0, 0, -10), accel_ned_m_s2=(0, 1, 0)),
    ],
)
def test_bad_setpoint_rejected_previous_kept(bad):
    veh = JSBSimVehicle(HOME, P0, V0, 0.0)
    good = Setpoint(velocity_ned_m_s=(V0[0], 1.0, 0.0))
    veh.set_setpoint(good)
    with pytest.raises(SetpointError):
        veh.set_setpoint(bad)
    assert veh.ctrl.setpoint is good
    tr = _fly(veh, 6.0)[-1]
    assert tr.velocity_ned_m_s[1] == pytest.approx(1.0, abs=0.1)
    assert np.all(np.isfinite(tr.position_ned_m))


def test_point_mass_and_jsbsim_agree_on_the_double_integral():
    """Same companion-style manoeuvre (lateral 5 ft/s^2 and vertical -3 ft/s^2 for
    2 s, then straight on): each vehicle stays within its lag's error of the
    commanded double integral, and so of the other. A first-order lag tau leaves
    the position tau * (velocity change) behind; the largest lag here is the
    point mass's 0.25 s (JSBSim: reference model 0.27 s lateral, 0.1 s vertical),
    so the bound is 0.3 s * dv."""
    vehicles = [
        JSBSimVehicle(HOME, P0, V0, 0.0),
        PointMassVehicle(P0, V0, 0.0, physics_hz=HZ),
    ]
    a_cmd = np.array([0.0, 5.0, -3.0]) * FT_TO_M
    logs = []
    for veh in vehicles:
        v = np.array(V0)
        p = np.array(P0)
        dev = []
        for k in range(round(5 * HZ)):
            a = a_cmd if k < 2 * HZ else np.zeros(3)
            p = p + v / HZ + 0.5 * a / HZ**2
            v = v + a / HZ
            veh.set_setpoint(Setpoint(velocity_ned_m_s=tuple(v), accel_ned_m_s2=tuple(a)))
            dev.append(veh.step().position_ned_m - p)
        logs.append(np.array(dev))
    lag_error = 0.3 * np.abs(a_cmd) * 2.0 + 0.02  # per axis, m
    for dev in logs:
        assert np.all(np.abs(dev) < lag_error)
    assert np.all(np.abs(logs[0] - logs[1]) < lag_error)
    # the offsets they settle at are their own lags times the velocity change
    dv = a_cmd * 2.0
    np.testing.assert_allclose(logs[1][-1], -0.25 * dv, atol=0.05)  # point mass, tau 0.25 s
    np.testing.assert_allclose(logs[0][-1][1:], -np.array([0.27, 0.1]) * dv[1:], atol=0.1)


def test_validate_setpoint_accepts_exactly_the_px4_combinations():
    from mavlink_bridge.messages import AXIS_COMBINATIONS
    from sim.autopilot.cascade import validate_setpoint

    vec = (1.0, 2.0, -3.0)
    nan3 = (math.nan,) * 3
    for (p, v, a), name in AXIS_COMBINATIONS.items():
        sp = Setpoint(
            position_ned_m=vec if p else nan3,
            velocity_ned_m_s=vec if v else nan3,
            accel_ned_m_s2=vec if a else nan3,
        )
        assert validate_setpoint(sp) == name
    assert len(AXIS_COMBINATIONS) == 6
    # per axis as PX4 flies it: velocity north/east, hold the height by position
    hold_z = Setpoint(
        position_ned_m=(math.nan, math.nan, -30.0), velocity_ned_m_s=(2.0, 1.0, math.nan)
    )
    assert validate_setpoint(hold_z) == "north/east velocity, down position"
    for bad, why in [
        (Setpoint(position_ned_m=(1.0, math.nan, -3.0), velocity_ned_m_s=(math.nan, 1.0, math.nan)),
         "north .position. and east .velocity."),
        (Setpoint(velocity_ned_m_s=(1.0, 2.0, math.nan)), "axis down has no setpoint"),
        (Setpoint(position_ned_m=vec, accel_ned_m_s2=vec), "position.acceleration"),
        (Setpoint(), "all setpoint groups ignored"),
    ]:  # fmt: skip
        with pytest.raises(SetpointError, match=why):
            validate_setpoint(bad)
    with pytest.raises(SetpointError, match="not a Setpoint"):
        validate_setpoint((1.0, 2.0, 3.0))  # type: ignore[arg-type]
    with pytest.raises(SetpointError, match="velocity_ned_m_s"):
        validate_setpoint(Setpoint(velocity_ned_m_s=(1.0, 2.0)))  # type: ignore[arg-type]


def test_limit_tilt_keeps_vertical_and_caps_the_angle():
    from mavlink_bridge.units import G_M_S2
    from sim.autopilot.cascade import limit_tilt

    ax, ay, az = limit_tilt((30.0, 40.0, -2.0), math.radians(45.0))
    up = G_M_S2 + 2.0
    assert az == -2.0
    assert math.hypot(ax, ay) == pytest.approx(up)  # tan 45 = 1
    assert ay / ax == pytest.approx(40.0 / 30.0)  # direction kept
    assert limit_tilt((1.0, 0.0, 0.0), math.radians(45.0)) == (1.0, 0.0, 0.0)
    # a push downwards harder than gravity keeps 10 % of hover thrust upwards
    assert limit_tilt((0.0, 0.0, 30.0), math.radians(45.0))[2] == pytest.approx(0.9 * G_M_S2)


def test_yaw_setpoint_and_yaw_rate_setpoint_in_hover():
    veh = JSBSimVehicle(HOME, P0, (0.0, 0.0, 0.0), 0.0)
    veh.set_setpoint(Setpoint(position_ned_m=P0, yaw_rad=math.pi / 2))
    log = _fly(veh, 6.0)
    yaw = np.unwrap([x.euler_rad[2] for x in log])
    rate = np.diff(yaw) * HZ
    assert yaw[-1] == pytest.approx(math.pi / 2, abs=math.radians(1.0))
    assert rate.max() < math.radians(45.0) * 1.1  # yaw-rate limit
    assert np.linalg.norm(log[-1].position_ned_m - np.array(P0)) < 0.1
    veh.set_setpoint(Setpoint(position_ned_m=P0, yaw_rate_rad_s=0.2))
    log = _fly(veh, 4.0)
    yaw = np.unwrap([x.euler_rad[2] for x in log])
    assert np.mean(np.diff(yaw[-240:])) * HZ == pytest.approx(0.2, abs=0.01)


def test_position_setpoint_and_full_trajectory_from_the_paper_pre_mission():
    """The paper's pre-mission (Sec. VI.B): from a 400 ft hover, fly forward to
    reach X0 = (200, 0, -400) ft at V0 = 50 ft/s along a smooth
    position + velocity + acceleration trajectory, then a plain position setpoint."""
    start = (0.0, 0.0, -400 * FT_TO_M)
    veh = JSBSimVehicle(HOME, start, (0.0, 0.0, 0.0), 0.0)
    # constant-acceleration ramp: 0 -> 50 ft/s over 200 ft takes 8 s at 6.25 ft/s^2
    a = 6.25 * FT_TO_M
    err = []
    for k in range(round(8 * HZ)):
        t = (k + 1) / HZ
        sp = Setpoint(
            position_ned_m=(0.5 * a * t * t, 0.0, start[2]),
            velocity_ned_m_s=(a * t, 0.0, 0.0),
            accel_ned_m_s2=(a, 0.0, 0.0),
        )
        veh.set_setpoint(sp)
        tr = veh.step()
        err.append(np.linalg.norm(tr.position_ned_m - np.array(sp.position_ned_m)))
    assert tr.position_ned_m[0] == pytest.approx(200 * FT_TO_M, abs=2 * FT_TO_M)
    assert tr.velocity_ned_m_s[0] == pytest.approx(50 * FT_TO_M, abs=1 * FT_TO_M)
    assert max(err) < 2 * FT_TO_M
    # then stop at a point 100 m further on with a position-only setpoint
    target = (tr.position_ned_m[0] + 100.0, 0.0, start[2])
    veh.set_setpoint(Setpoint(position_ned_m=target))
    log = _fly(veh, 30.0)
    np.testing.assert_allclose(log[-1].position_ned_m, target, atol=0.2)
    assert max(np.linalg.norm(x.velocity_ned_m_s) for x in log) < 1.15 * 20.0
