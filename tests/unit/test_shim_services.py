"""The shim's PX4 services beyond offboard: orbit, geofence + rally points, attitude
offboard. The shim is driven step by step on a point-mass vehicle (sim time, no wall
clock), its messages collected, so these run in a fraction of a second each."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.rotations import euler_to_quat, quat_to_euler
from sim.autopilot.fence import GEOFENCE_CHECK_INTERVAL_S, FenceCircle, FencePolygon, Geofence
from sim.autopilot.shim import AutopilotShim, ShimConfig
from sim.scenarios.scenario import PX4_SITL_HOME
from sim.vehicle.point_mass import PointMassVehicle
from tests.shim_helpers import MessageSink


def _shim(position_m=(0.0, 0.0, -20.0)):
    veh = PointMassVehicle(position_m, airborne=True)
    sink = MessageSink()
    shim = AutopilotShim(
        veh, ShimConfig(home=PX4_SITL_HOME), {"offboard": sink}, airborne_start=True
    )
    shim.request_mode(px4.AUTO_LOITER)
    return shim, veh, sink


def _run(shim, veh, seconds: float, until=None, stream=None) -> float:
    """Step for up to ``seconds`` of sim time (or until ``until()``), sending ``stream``
    (a setpoint) every 0.1 s; returns the sim time."""
    every = round(0.1 * veh.physics_hz)
    for k in range(round(seconds * veh.physics_hz)):
        if stream is not None and k % every == 0:
            shim.handle("offboard", stream)
        shim.before_step()
        shim.after_step(veh.step())
        if until is not None and until():
            break
    return shim.now_s


def _cmd(shim, cmd: int, *p: float) -> int:
    sink = shim.links["offboard"].sink
    n = len(sink.msgs)
    params = list(p) + [math.nan] * (7 - len(p))
    shim.handle("offboard", mavlink2.MAVLink_command_long_message(1, 1, cmd, 0, *params))
    acks = [m for m in sink.msgs[n:] if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    assert acks, f"no COMMAND_ACK for {cmd}"
    return acks[-1].result


def _upload(shim, kind: int, items: list[tuple]) -> int:
    """Upload (command, frame, p1, lat, lon, alt) items as plan ``kind``; the MISSION_ACK."""
    sink = shim.links["offboard"].sink
    shim.handle("offboard", mavlink2.MAVLink_mission_count_message(1, 1, len(items), kind))
    for seq, (cmd, frame, p1, lat, lon, alt) in enumerate(items):
        msg = mavlink2.MAVLink_mission_item_int_message(
            1, 1, seq, frame, cmd, 0, 1, p1, 0, 0, 0,
            round(lat * 1e7), round(lon * 1e7), alt, kind,
        )  # fmt: skip
        shim.handle("offboard", msg)
    return sink.of("MISSION_ACK")[-1].type


def _geo(shim, n: float, e: float) -> tuple[float, float]:
    return shim.ned_to_geodetic((n, e, 0.0))


# ---- orbit -------------------------------------------------------------------------


def test_orbit_flies_the_circle_at_speed_facing_the_centre_reported_as_posctl_orbit():
    shim, veh, sink = _shim()
    lat, lon = _geo(shim, 30.0, -20.0)
    alt = PX4_SITL_HOME.alt_m + 25.0
    yaw_b = px4.ORBIT_YAW_HOLD_FRONT_TO_CENTER
    r = _cmd(shim, px4.MAV_CMD_DO_ORBIT, 10.0, 2.0, yaw_b, 0, lat, lon, alt)
    assert r == px4.MAV_RESULT_ACCEPTED
    hb = sink.of("HEARTBEAT")[-1]
    assert px4.decode_custom_mode(hb.custom_mode) == (px4.MAIN_POSCTL, px4.SUB_POSCTL_ORBIT)
    assert shim.mode == px4.POSCTL_ORBIT
    _run(shim, veh, 60.0, until=lambda: shim.orbit.phase == "circle")
    assert shim.orbit.phase == "circle"
    t0 = _run(shim, veh, 8.0)  # settle on the circle
    samples = []
    for _ in range(20):
        _run(shim, veh, 0.5)
        tr = veh.truth()
        p, v = tr.position_ned_m, tr.velocity_ned_m_s
        rad = math.hypot(p[0] - 30.0, p[1] + 20.0)
        to_centre = math.atan2(-20.0 - p[1], 30.0 - p[0])
        yaw_err = math.remainder(quat_to_euler(tr.q_LB)[2] - to_centre, 2 * math.pi)
        samples.append((rad, math.hypot(v[0], v[1]), yaw_err, -p[2]))
    assert shim.now_s > t0
    assert all(abs(s[0] - 10.0) < 0.5 for s in samples), samples
    assert all(abs(s[1] - 2.0) < 0.2 for s in samples), samples
    assert all(abs(math.degrees(s[2])) < 5.0 for s in samples), samples
    assert all(abs(s[3] - 25.0) < 0.5 for s in samples), samples
    # clockwise seen from above (radius > 0): the bearing from the centre increases
    th = shim.orbit.theta
    _run(shim, veh, 1.0)
    assert math.remainder(shim.orbit.theta - th, 2 * math.pi) == pytest.approx(0.2, abs=0.01)


def test_orbit_counter_clockwise_turns_then_holds_and_bad_orbits_are_refused():
    shim, veh, _sink = _shim()
    n0, e0 = float(veh.truth().position_ned_m[0]), float(veh.truth().position_ned_m[1])
    # centre NaN: the vehicle's position; negative radius: counter-clockwise; 1 turn
    assert _cmd(shim, px4.MAV_CMD_DO_ORBIT, -5.0, 3.0, 1, 1.0) == px4.MAV_RESULT_ACCEPTED
    assert shim.orbit.circle.center_ne_m == pytest.approx((n0, e0))
    assert not shim.orbit.circle.clockwise and shim.orbit.circle.speed_m_s == pytest.approx(3.0)
    _run(shim, veh, 60.0, until=lambda: shim.mode == px4.AUTO_LOITER)
    assert shim.mode == px4.AUTO_LOITER
    assert _cmd(shim, px4.MAV_CMD_DO_ORBIT, 0.2, 1.0) == px4.MAV_RESULT_DENIED  # radius < 1 m
    assert _cmd(shim, px4.MAV_CMD_DO_ORBIT, 10.0, 1.0, 9) == px4.MAV_RESULT_DENIED  # yaw mode
    # the centripetal limit: 10 m/s asked on a 5 m circle flies sqrt(3 * 5) m/s
    assert _cmd(shim, px4.MAV_CMD_DO_ORBIT, 5.0, 10.0) == px4.MAV_RESULT_ACCEPTED
    assert shim.orbit.circle.speed_m_s == pytest.approx(math.sqrt(15.0))
    # DO_SET_MODE cannot enter orbit without its parameters
    assert shim.request_mode(px4.POSCTL_ORBIT) == px4.MAV_RESULT_TEMPORARILY_REJECTED


# ---- geofence and rally points --------------------------------------------------


def test_fence_geometry_follows_px4s_inclusion_exclusion_rule():
    square = FencePolygon(((-10, -10), (10, -10), (10, 10), (-10, 10)), inclusion=True)
    hole = FenceCircle((5.0, 5.0), 2.0, inclusion=False)
    nothing = FenceCircle((1000.0, 0.0), 0.0, inclusion=True)  # the MAVSDK example's placeholder
    f = Geofence((square, hole, nothing))
    assert f.inside(0.0, 0.0) and not f.inside(5.0, 5.5) and not f.inside(11.0, 0.0)
    assert not Geofence((nothing,)).inside(1000.0, 0.0)
    assert Geofence().inside(1e6, 1e6)


@pytest.mark.parametrize(
    "action, mode",
    [(2, px4.AUTO_LOITER), (3, px4.AUTO_RTL), (5, px4.AUTO_LAND), (1, None)],
)
def test_fence_breach_takes_gf_action_within_px4s_check_interval(action, mode):
    shim, veh, sink = _shim()
    corners = [_geo(shim, n, e) for n, e in ((-15, -15), (15, -15), (15, 15), (-15, 15))]
    vertex = px4.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    items = [(vertex, 6, 4, la, lo, 0) for la, lo in corners]
    assert _upload(shim, 1, items) == mavlink2.MAV_MISSION_ACCEPTED
    shim.params["GF_ACTION"] = float(action)
    # fly east out of the fence with offboard velocity
    sp = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b110111000111, 0, 0, 0, 0.0, 4.0, 0.0, 0, 0, 0, 0, 0
    )
    shim.handle("offboard", sp)
    assert shim.request_mode(px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    crossed = None

    def done() -> bool:
        nonlocal crossed
        if crossed is None and veh.truth().position_ned_m[1] > 15.0:
            crossed = shim.now_s
        return shim.fence_breach_s is not None

    _run(shim, veh, 10.0, until=done, stream=sp)
    assert crossed is not None and shim.fence_breach_s is not None
    reaction = shim.fence_breach_s - crossed
    assert 0.0 <= reaction <= GEOFENCE_CHECK_INTERVAL_S + 1.5 / veh.physics_hz, reaction
    texts = [m.text for m in sink.of("STATUSTEXT")]
    assert any("Geofence violated" in t for t in texts), texts
    if mode is None:
        assert shim.mode == px4.OFFBOARD and not shim.failsafe  # a warning only
    else:
        assert shim.mode == mode and shim.failsafe
        assert px4.mode_from_custom(sink.of("HEARTBEAT")[-1].custom_mode) == mode


def test_fence_and_rally_plans_download_and_clear_on_their_own():
    shim, _veh, sink = _shim()
    la, lo = _geo(shim, 0.0, 0.0)
    circle = [(px4.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 6, 30.0, la, lo, 0)]
    assert _upload(shim, 1, circle) == mavlink2.MAV_MISSION_ACCEPTED
    rally = [(px4.MAV_CMD_NAV_RALLY_POINT, 6, 0, *_geo(shim, 50.0, 0.0), 20.0)]
    assert _upload(shim, 2, rally) == mavlink2.MAV_MISSION_ACCEPTED
    shim.handle("offboard", mavlink2.MAVLink_mission_request_list_message(1, 1, 1))
    assert sink.of("MISSION_COUNT")[-1].count == 1
    shim.handle("offboard", mavlink2.MAVLink_mission_request_int_message(1, 1, 0, 2))
    it = sink.of("MISSION_ITEM_INT")[-1]
    assert (it.command, it.mission_type, it.z) == (px4.MAV_CMD_NAV_RALLY_POINT, 2, 20.0)
    # a polygon with fewer vertices than it says is refused, the old fence kept
    short = [(px4.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 6, 4, la, lo, 0)] * 3
    assert _upload(shim, 1, short) == mavlink2.MAV_MISSION_INVALID_PARAM1
    assert len(shim.mission.plans[1]) == 1
    # a waypoint is not a rally point
    assert _upload(shim, 2, [(16, 6, 0, la, lo, 5)]) == mavlink2.MAV_MISSION_UNSUPPORTED
    shim.handle("offboard", mavlink2.MAVLink_mission_clear_all_message(1, 1, 1))
    assert shim.mission.plans[1] == () and len(shim.mission.plans[2]) == 1
    shim.handle("offboard", mavlink2.MAVLink_mission_clear_all_message(1, 1, 255))
    assert shim.mission.plans[2] == ()


@pytest.mark.parametrize("rtl_type, dest", [(0, (0.0, 0.0)), (1, (-40.0, 30.0))])
def test_return_goes_to_the_closest_rally_point_by_rtl_type(rtl_type, dest):
    shim, veh, _sink = _shim(position_m=(-10.0, 5.0, -20.0))
    rally = [
        (px4.MAV_CMD_NAV_RALLY_POINT, 6, 0, *_geo(shim, -40.0, 30.0), 0.0),
        (px4.MAV_CMD_NAV_RALLY_POINT, 6, 0, *_geo(shim, 200.0, 0.0), 0.0),
    ]
    assert _upload(shim, 2, rally) == mavlink2.MAV_MISSION_ACCEPTED
    shim.params["RTL_TYPE"] = float(rtl_type)
    shim.params["RTL_RETURN_ALT"] = 20.0
    assert shim.request_mode(px4.AUTO_RTL) == px4.MAV_RESULT_ACCEPTED
    _run(shim, veh, 120.0, until=lambda: not shim.armed)
    p = veh.truth().position_ned_m
    assert not shim.armed and veh.truth().on_ground
    assert (float(p[0]), float(p[1])) == pytest.approx(dest, abs=0.5)


# ---- attitude offboard ----------------------------------------------------------


def _att(q, thrust, mask=0, rates=(0.0, 0.0, 0.0)):
    return mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), *rates, thrust)


def test_attitude_offboard_tilts_to_the_quaternion_and_the_newest_setpoint_wins():
    shim, veh, _sink = _shim()
    q = euler_to_quat(math.radians(20.0), 0.0, 0.0)
    assert shim.request_mode(px4.OFFBOARD) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    shim.handle("offboard", _att(q, 0.55))
    assert shim.request_mode(px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    _run(shim, veh, 1.5, stream=_att(q, 0.55))
    roll, pitch, _ = quat_to_euler(veh.truth().q_LB)
    assert math.degrees(roll) == pytest.approx(20.0, abs=1.5) and abs(math.degrees(pitch)) < 1.5
    assert veh.truth().velocity_ned_m_s[1] > 2.0  # rolled right: accelerating east
    # a position setpoint after it: the newest message decides
    sp = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b110111111000, 0.0, 0.0, -20.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    shim.handle("offboard", sp)
    assert shim.flown_sp.position_ned_m == (0.0, 0.0, -20.0)


def test_body_rate_offboard_integrates_the_rates_and_bad_ones_are_rejected():
    shim, veh, sink = _shim()
    rate = math.radians(10.0)
    msg = _att((1, 0, 0, 0), 0.5, mask=px4.ATT_IGNORE_ATTITUDE, rates=(rate, 0.0, 0.0))
    shim.handle("offboard", msg)
    assert shim.request_mode(px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    _run(shim, veh, 1.5, stream=msg)
    roll = math.degrees(quat_to_euler(shim.offboard.att_q)[0])
    assert roll == pytest.approx(15.0, abs=0.5)
    assert math.degrees(quat_to_euler(veh.truth().q_LB)[0]) == pytest.approx(roll, abs=3.0)
    before = shim.counters.setpoints_rejected
    shim.handle("offboard", _att((2.0, 0, 0, 0), 0.5))  # not a unit quaternion
    shim.handle("offboard", _att((1, 0, 0, 0), 1.5))  # thrust > 1
    shim.handle("offboard", _att((1, 0, 0, 0), 0.5, mask=0b10000111))  # nothing to fly
    assert shim.counters.setpoints_rejected == before + 3
    assert any("Offboard setpoint ignored" in m.text for m in sink.of("STATUSTEXT"))


def test_a_snapshot_sends_each_stream_of_the_link_once_and_keeps_their_schedule():
    # a restarted companion on a held lockstep sim gets the vehicle's state at once
    shim, veh, sink = _shim()
    _run(shim, veh, 0.5)
    streams = shim.links["offboard"].streams
    due = {name: s.next_s for name, s in streams.items()}
    n = len(sink.msgs)
    shim.telemetry.send_snapshot("offboard")
    sent = [m.get_type() for m in sink.msgs[n:]]
    assert sorted(sent) == sorted(streams), (sent, list(streams))
    assert {name: s.next_s for name, s in streams.items()} == due
    lpn = sink.msgs[n + sent.index("LOCAL_POSITION_NED")]
    assert lpn.time_boot_ms == round(shim.now_s * 1000)  # the state of now
    shim.telemetry.send_snapshot("no such link")  # nothing, no error
    assert len(sink.msgs) == n + len(sent)
