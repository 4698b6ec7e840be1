"""The PX4-style shim over real UDP on 127.0.0.1, as a pymavlink client sees it."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, encode_setpoint
from sim.flights.serve import REALTIME_MAX_LAG_S
from tests.shim_helpers import (
    Client,
    ServedVehicle,
    wait_received,
    wait_sim_elapsed,
    wait_sim_time,
    write_scenario,
)

VEL_SP = PositionTarget(0, velocity_m_s=(2.0, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 0.0))


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def _hb(client: Client, timeout_s: float = 10.0):
    m = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout_s)
    assert m is not None, "no HEARTBEAT from the shim"
    return m


def _stream(client: Client, sp: PositionTarget, duration_s: float, hz: float = 20.0) -> float:
    """Send ``sp`` at ``hz`` for duration_s of wall time (a stream to start offboard with,
    not a stand-in for sim time: see _stream_sim); returns the wall time of the last send."""
    end = time.monotonic() + duration_s
    t_sent = time.monotonic()
    while time.monotonic() < end:
        client.link.send(encode_setpoint(sp))
        t_sent = time.monotonic()
        client.pump(1.0 / hz)
    return t_sent


def _stream_sim(
    client: Client,
    sv: ServedVehicle,
    sp: PositionTarget,
    sim_s: float,
    hz: float = 20.0,
    deadline_s: float = 60.0,
) -> float:
    """Send ``sp`` at ``hz`` (wall) until the sim has run sim_s (s) more of sim time;
    AssertionError after deadline_s of wall time. Returns the sim time read just before
    the last send (the shim read it at its next step, no earlier)."""
    t_end = sv.sim_time_s + sim_s
    wall_end = time.monotonic() + deadline_s
    t_sent = sv.sim_time_s
    while sv.sim_time_s < t_end:
        assert sv.error is None, f"the server failed: {sv.error!r}"
        assert time.monotonic() < wall_end, f"sim at {sv.sim_time_s:.2f} s, not {t_end:.2f} s"
        t_sent = sv.sim_time_s
        client.link.send(encode_setpoint(sp))
        client.pump(1.0 / hz)
    return t_sent


def _caught_up(sv: ServedVehicle, client: Client) -> None:
    """Wait until the server has read and handled every datagram the client sent."""
    wait_received(sv, client, client.link.stats.messages_out)


def _enter_offboard(client: Client, sp: PositionTarget = VEL_SP, deadline_s: float = 20.0) -> None:
    """Stream ``sp`` and ask for OFFBOARD until it is accepted (deadline: wall s).

    PX4 (and the shim) take OFFBOARD only while the newest setpoint is younger than
    COM_OF_LOSS_T of sim time: on a busy machine a sped-up vehicle can step past that
    between a stream and the command, and the answer is TEMPORARILY_REJECTED, so the
    client streams on and asks again, as a real client would."""
    deadline = time.monotonic() + deadline_s
    while True:
        _stream(client, sp, 0.3)
        client.link.send(encode_setpoint(sp))  # the newest setpoint just before the ask
        ack = client.cmd.start_offboard()  # CommandTimeout if it is never answered
        if ack.result == px4.MAV_RESULT_ACCEPTED:
            return
        assert ack.result == px4.MAV_RESULT_TEMPORARILY_REJECTED, ack
        assert time.monotonic() < deadline, f"OFFBOARD not accepted in {deadline_s} s"


def test_heartbeat_identity_arming_and_ground_start(tmp_path, client):
    path = write_scenario(tmp_path, airborne=False, position_m=(0.0, 0.0, 0.0))
    with ServedVehicle(path, client):
        hb = _hb(client)
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.autopilot == px4.MAV_AUTOPILOT_PX4 == 12
        assert hb.type == px4.MAV_TYPE_HELICOPTER
        # ground start: disarmed in Hold (AUTO.LOITER): custom | auto | guided | stabilize
        assert hb.custom_mode == (4 << 16) | (3 << 24)
        assert hb.base_mode == 1 | 4 | 8 | 16
        assert hb.system_status == px4.MAV_STATE_STANDBY
        ack = client.cmd.arm()
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED,
            10.0,
        )
        assert hb is not None and hb.system_status == px4.MAV_STATE_ACTIVE
        # disarming on the ground is fine; an unknown command is UNSUPPORTED
        assert client.cmd.disarm().result == px4.MAV_RESULT_ACCEPTED
        assert client.cmd.command_long(31000, 1).result == px4.MAV_RESULT_UNSUPPORTED
        # modes PX4 cannot enter without RC / mission are refused
        assert client.cmd.set_mode(px4.ALTCTL).result == px4.MAV_RESULT_TEMPORARILY_REJECTED
        assert client.cmd.set_mode(px4.AUTO_MISSION).result == (px4.MAV_RESULT_TEMPORARILY_REJECTED)


def test_offboard_needs_stream_then_accepted_and_loss_goes_to_hold(tmp_path, client):
    path = write_scenario(tmp_path, velocity_m_s=(3.0, 0.0, 0.0))
    with ServedVehicle(path, client) as sv:
        hb = _hb(client)
        assert hb.custom_mode == px4.POSCTL.custom_mode  # airborne start: armed, POSCTL
        assert hb.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == px4.MAV_STATE_ACTIVE
        assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED  # already armed
        ack = client.cmd.start_offboard()
        assert ack.result == px4.MAV_RESULT_TEMPORARILY_REJECTED

        def texts() -> list[str]:
            return [m.text for _, m in client.log if m.get_type() == "STATUSTEXT"]

        client.pump_until(lambda: any("Offboard" in t for t in texts()), 10.0)
        assert any("Offboard" in t for t in texts()), texts()
        _enter_offboard(client)
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.OFFBOARD.custom_mode,
            10.0,
        )
        assert hb is not None
        assert hb.base_mode == 1 | 128 | 4 | 8 | 16
        # fly the stream for a while, then stop it; times on the sim clock (a busy
        # machine runs the sim slower than the wall clock)
        t_last = _stream_sim(client, sv, VEL_SP, 1.0)
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.AUTO_LOITER.custom_mode,
            30.0,
        )
        assert hb is not None, "no switch to Hold after the stream stopped"
        t_hold = sv.shim.mode_log[-1][0]  # when the shim switched (and announced it)
        assert hb.system_status == px4.MAV_STATE_CRITICAL  # failsafe shown
        assert 0.9 <= t_hold - t_last <= 1.0 + 0.2, t_hold - t_last
        t_mode = sv.shim.mode_log[-1][0]
        assert sv.shim.mode_log[-1][1] == px4.AUTO_LOITER
        assert 1.0 <= t_mode - sv.shim.last_sp_rx_s <= 1.0 + 0.2  # on the sim clock too
        # re-entering offboard clears the failsafe
        _enter_offboard(client)
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.OFFBOARD.custom_mode,
            10.0,
        )
        assert hb is not None and hb.system_status == px4.MAV_STATE_ACTIVE


def _raw_sp(client: Client, **kw):
    f = dict(
        time_boot_ms=0,
        target_system=1,
        target_component=1,
        coordinate_frame=1,
        type_mask=0b110111000111,  # velocity only
        x=0.0,
        y=0.0,
        z=0.0,
        vx=-4.0,
        vy=3.0,
        vz=0.0,
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=0.0,
    )
    f.update(kw)
    return mavlink2.MAVLink_set_position_target_local_ned_message(**f)


BAD_SETPOINTS = {
    "force": dict(type_mask=0b110000111111 | 512, afx=1.0),
    "frame_local_offset": dict(coordinate_frame=px4.MAV_FRAME_LOCAL_OFFSET_NED),
    "frame_body_frd": dict(coordinate_frame=px4.MAV_FRAME_BODY_FRD),
    "frame_global": dict(coordinate_frame=0),
    "all_ignored": dict(type_mask=0b110111111111),
    "mixed_axes": dict(type_mask=0b110111001111),
    "nan_velocity": dict(vx=math.nan),
    "inf_velocity": dict(vy=math.inf),
    "absurd_velocity": dict(vx=1e6),
}
WRONG_TARGETS = {
    "other_system": dict(target_system=2),
    "other_component": dict(target_component=5),
}


def test_force_frames_targets_rejected_and_not_proof_of_life(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        _enter_offboard(client)
        _stream(client, VEL_SP, 0.3)
        c0 = sv.shim.counters
        rej0, wt0 = c0.setpoints_rejected, c0.setpoints_wrong_target
        for kw in BAD_SETPOINTS.values():
            client.link.send(_raw_sp(client, **kw))
            client.link.send(encode_setpoint(VEL_SP))  # keep the valid stream alive
            client.pump(0.06)
        for kw in WRONG_TARGETS.values():
            client.link.send(_raw_sp(client, **kw))
        _caught_up(sv, client)
        c = sv.shim.counters
        assert c.setpoints_rejected - rej0 == len(BAD_SETPOINTS)
        assert c.setpoints_wrong_target - wt0 == len(WRONG_TARGETS)
        texts = [m.text for _, m in client.log if m.get_type() == "STATUSTEXT"]
        ignored = [t for t in texts if "ignored" in t]
        assert len(ignored) >= len(BAD_SETPOINTS)
        assert any("FORCE" in t for t in ignored) and any("frame" in t for t in ignored)
        # nothing flown from them: still the valid velocity setpoint
        assert sv.shim.flown_sp.velocity_ned_m_s == (2.0, 0.0, 0.0)
        tgt = client.wait_for(lambda m: m.get_type() == "POSITION_TARGET_LOCAL_NED", 5.0)
        assert tgt is not None and (tgt.vx, tgt.vy) == (2.0, 0.0)
        # a stream of only rejected / wrong-target setpoints is no proof of life: 1.6 s
        # of sim time of it, past COM_OF_LOSS_T
        t_end = sv.sim_time_s + 1.6
        wall_end = time.monotonic() + 60.0
        while sv.sim_time_s < t_end:
            assert time.monotonic() < wall_end, f"sim at {sv.sim_time_s:.2f} s, not {t_end:.2f} s"
            client.link.send(_raw_sp(client, **BAD_SETPOINTS["frame_global"]))
            client.link.send(_raw_sp(client, **WRONG_TARGETS["other_system"]))
            client.pump(0.05)
        assert sv.shim.mode == px4.AUTO_LOITER
        assert sv.shim.counters.offboard_losses == 1


def test_timesync_answered_on_sim_clock(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        client.link.send(mavlink2.MAVLink_timesync_message(0, 123_456_789))
        rep = client.wait_for(lambda m: m.get_type() == "TIMESYNC" and m.tc1 != 0, 5.0)
        assert rep is not None and rep.ts1 == 123_456_789
        assert abs(rep.tc1 / 1e9 - sv.shim.now_s) < 0.1
        assert sv.shim.counters.timesync_answered >= 1
        # and the shim asks too, as PX4 does: requests with tc1 = 0 and ts1 = its time
        req = client.wait_for(lambda m: m.get_type() == "TIMESYNC" and m.tc1 == 0, 5.0)
        assert req is not None and abs(req.ts1 / 1e9 - sv.shim.now_s) < 0.1


def _received_up_to(client: Client, t_s: float, deadline_s: float = 10.0) -> None:
    """Receive until a stream message stamped at sim time >= t_s (s) has arrived: the
    client has everything the shim sent before it (loopback UDP keeps the order)."""
    ok = client.pump_until(
        lambda: "ATTITUDE" in client.last and client.last["ATTITUDE"].time_boot_ms >= t_s * 1e3,
        deadline_s,
    )
    assert ok, f"nothing stamped at or after {t_s:.3f} s received"


def test_message_requests_and_intervals(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        ack = client.cmd.command_long(px4.MAV_CMD_REQUEST_MESSAGE, 148)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        av = client.last.get("AUTOPILOT_VERSION") or client.wait_for(
            lambda m: m.get_type() == "AUTOPILOT_VERSION", 5.0
        )
        assert av is not None and av.capabilities & 8192  # MAVLink 2
        ack = client.cmd.command_long(px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        ack = client.cmd.command_long(px4.MAV_CMD_REQUEST_MESSAGE, 242)  # HOME_POSITION
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        home = client.last.get("HOME_POSITION") or client.wait_for(
            lambda m: m.get_type() == "HOME_POSITION", 5.0
        )
        assert home is not None and home.latitude == round(32.3589e7)
        # SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED (32) off, then back at 5 Hz
        # (windows of sim time: a busy machine runs the sim slower than the wall clock)
        ack = client.cmd.command_long(px4.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        wait_sim_elapsed(sv, client, 0.1)
        client.counts.clear()
        _received_up_to(client, wait_sim_elapsed(sv, client, 0.5))
        assert client.counts["LOCAL_POSITION_NED"] == 0
        ack = client.cmd.command_long(px4.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 200_000)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        t0 = sv.sim_time_s
        t1 = t0 + 1.0
        _received_up_to(client, wait_sim_time(sv, client, t1))
        n = sum(
            1
            for _, m in client.log
            if m.get_type() == "LOCAL_POSITION_NED" and t0 < m.time_boot_ms / 1000.0 <= t1
        )
        assert 4 <= n <= 6, n
        ack = client.cmd.command_long(px4.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
        assert ack.result == px4.MAV_RESULT_DENIED


def test_takeoff_and_land_from_ground(tmp_path, client):
    path = write_scenario(tmp_path, airborne=False, position_m=(0.0, 0.0, 0.0))
    with ServedVehicle(path, client, speed=4.0) as sv:
        _hb(client)
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_TAKEOFF, *[0] * 6, math.nan)
        assert ack.result == px4.MAV_RESULT_TEMPORARILY_REJECTED  # disarmed
        assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_TAKEOFF, *[0] * 6, 100.0 + 3.0)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.AUTO_LOITER.custom_mode,
            60.0,  # a deadline; 24 s of sim time at 4x
        )
        assert hb is not None, "takeoff did not end in Hold"
        assert abs(-sv.truths[-1].position_ned_m[2] - 3.0) < 0.6
        ack = client.cmd.disarm()
        assert ack.result == px4.MAV_RESULT_TEMPORARILY_REJECTED  # in the air
        assert client.cmd.command_long(px4.MAV_CMD_NAV_LAND).result == px4.MAV_RESULT_ACCEPTED
        hb = client.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT" and not m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            100.0,  # a deadline; 40 s of sim time at 4x
        )
        assert hb is not None, "did not land and disarm"
        # the disarm is announced at once (a HEARTBEAT on the arming change), from inside
        # the step whose truth the recorder appends just after
        wait_sim_elapsed(sv, client, 0.02)
        assert sv.truths[-1].on_ground and not sv.shim.armed


def test_mixed_axes_fly_velocity_north_east_while_holding_the_height(tmp_path, client):
    """PX4 flies each axis by itself: velocity north/east with a position down holds the
    height while the vehicle moves; the echoed POSITION_TARGET_LOCAL_NED says which
    components are flown."""
    path = write_scenario(tmp_path, model="jsbsim", position_m=(0.0, 0.0, -50.0))
    sp = PositionTarget(
        0, position_m=(math.nan, math.nan, -45.0), velocity_m_s=(4.0, -2.0, math.nan)
    )
    with ServedVehicle(path, client, speed=4.0) as sv:
        _hb(client)
        _enter_offboard(client, sp)
        _stream_sim(client, sv, sp, 16.0)  # 4 s of wall time at 4x when idle
        tr = sv.truths[-1]
        assert tr.time_s > 10.0
        assert tr.position_ned_m[2] == pytest.approx(-45.0, abs=0.5), "height not held"
        assert tr.velocity_ned_m_s[:2] == pytest.approx((4.0, -2.0), abs=0.3)
        assert sv.shim.counters.setpoints_rejected == 0
        echo = [m for _, m in client.log if m.get_type() == "POSITION_TARGET_LOCAL_NED"]
        assert echo and echo[-1].type_mask & 0x1FF == 1 | 2 | 32 | 448
        assert echo[-1].z == pytest.approx(-45.0) and echo[-1].vx == pytest.approx(4.0)


def test_return_to_launch_climbs_flies_home_lands_and_disarms(tmp_path, client):
    """PX4's default return: climb to RTL_RETURN_ALT, back over home at MPC_XY_CRUISE,
    land there, disarm. Refused on the ground; also the offboard-loss action 3."""
    path = write_scenario(tmp_path, position_m=(60.0, -30.0, -40.0))
    with ServedVehicle(path, client, speed=10.0) as sv:
        _hb(client)
        pv = _param_set(client, "RTL_RETURN_ALT", 50.0, 9)
        assert pv is not None and pv.param_value == 50.0
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        assert ack.result == px4.MAV_RESULT_ACCEPTED and sv.shim.mode == px4.AUTO_RTL
        hb = client.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT" and not m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            120.0,  # a deadline: ~25 s of sim time, 2.5 s of wall time at 10x when idle
        )
        assert hb is not None and hb.custom_mode == px4.AUTO_RTL.custom_mode, "did not land"
        tr = np.array([tr.position_ned_m for tr in sv.truths])
        t = np.array([tr.time_s for tr in sv.truths])
        v = np.array([tr.velocity_ned_m_s for tr in sv.truths])
        assert -tr[:, 2].min() == pytest.approx(50.0, abs=1.0), "return height"
        # it climbed before it went home, and flew home at the cruise speed
        k_top = int(np.argmax(-tr[:, 2] > 49.5))
        assert np.hypot(*tr[k_top, :2]) == pytest.approx(np.hypot(60.0, -30.0), abs=1.0)
        cruise = np.hypot(v[:, 0], v[:, 1])
        assert np.percentile(cruise, 99) == pytest.approx(5.0, abs=0.5)
        assert np.hypot(*tr[-1, :2]) < 0.5, "did not land at home"
        wait_sim_elapsed(sv, client, 0.02)
        assert sv.truths[-1].on_ground and not sv.shim.armed
        assert t[-1] > 15.0
        # on the ground now: a return is refused
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        assert ack.result == px4.MAV_RESULT_TEMPORARILY_REJECTED


def test_reposition_flies_to_the_point_in_hold(tmp_path, client):
    """DO_REPOSITION (QGroundControl's "Go to location", COMMAND_INT in degE7 with a
    home-relative height): Hold, straight to the point at the given speed, then hold it."""
    path = write_scenario(tmp_path, position_m=(0.0, 0.0, -30.0))
    with ServedVehicle(path, client, speed=10.0) as sv:
        _hb(client)
        lat, lon = sv.shim.ned_to_geodetic((40.0, 20.0, 0.0))
        client.link.send(
            mavlink2.MAVLink_command_int_message(
                1, 1, 6, px4.MAV_CMD_DO_REPOSITION, 0, 0, 4.0, 1, 0, math.nan,
                round(lat * 1e7), round(lon * 1e7), 35.0,
            )
        )  # fmt: skip
        ack = client.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 192, 10.0)
        assert ack is not None and ack.result == px4.MAV_RESULT_ACCEPTED
        assert sv.shim.mode == px4.AUTO_LOITER
        wait_sim_elapsed(sv, client, 25.0)  # 2.5 s of wall time at 10x on an idle machine
        p = sv.truths[-1].position_ned_m
        assert p == pytest.approx((40.0, 20.0, -35.0), abs=0.3), "not at the point"
        speed = np.linalg.norm([tr.velocity_ned_m_s for tr in sv.truths], axis=1)
        cruise = speed[speed > 3.6]  # at its speed along the line (rest to rest)
        assert len(cruise) > 120 * 5 and np.median(cruise) == pytest.approx(4.0, abs=0.1)
        assert speed.max() < 1.15 * 4.0 and speed[-1] < 0.1  # then holding there
        far = mavlink2.MAVLink_command_long_message(
            1, 1, px4.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, math.nan, lat + 1.0, lon, math.nan
        )
        client.link.send(far)  # 111 km away: refused
        ack = client.wait_for(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == 192 and m.result != 0, 10.0
        )
        assert ack is not None and ack.result == px4.MAV_RESULT_DENIED


def test_offboard_loss_can_return_to_launch(tmp_path, client):
    path = write_scenario(tmp_path, position_m=(20.0, 0.0, -30.0))
    with ServedVehicle(path, client, speed=4.0) as sv:
        _hb(client)
        pv = _param_set(client, "COM_OBL_RC_ACT", 3, 6)  # loss action: Return
        assert pv is not None and pv.param_value == 3.0
        _enter_offboard(client)
        _stream(client, VEL_SP, 0.2)
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.AUTO_RTL.custom_mode,
            20.0,
        )
        assert hb is not None, "loss action Return not taken"
        wait_sim_elapsed(sv, client, 4.0)  # 1 s of wall time at 4x when idle
        assert sv.truths[-1].position_ned_m[2] < -31.0  # climbing towards RTL_RETURN_ALT


def test_state_messages_carry_the_truth_in_px4_frames(tmp_path, client):
    """HIGHRES_IMU is specific force in FRD (so R_LB f + g = kinematic acceleration),
    ODOMETRY velocity is in the child frame FRD, GLOBAL_POSITION_INT is home + NED."""
    import numpy as np

    from mavlink_bridge.messages import decode_state
    from mavlink_bridge.rotations import quat_to_R

    path = write_scenario(tmp_path, model="jsbsim", velocity_m_s=(5.0, 0.0, 0.0))
    with ServedVehicle(path, client, speed=2.0) as sv:
        _hb(client)
        sp = PositionTarget(0, velocity_m_s=(5.0, 3.0, -1.0), accel_m_s2=(0.0, 1.5, -0.5))
        _enter_offboard(client, sp)
        _stream_sim(client, sv, sp, 2.0)  # manoeuvring: tilted, accelerating
        by_t = {round(tr.time_s * 1e6): tr for tr in sv.truths}
        checked = manoeuvring = 0
        for _, m in client.log:
            t = m.get_type()
            if t == "HIGHRES_IMU" and m.time_usec in by_t:
                tr = by_t[m.time_usec]
                f = np.array(decode_state(m).specific_force_frd_m_s2)
                a = quat_to_R(tr.q_LB) @ f + np.array([0.0, 0.0, 9.80665])
                assert np.allclose(a, tr.accel_ned_m_s2, atol=1e-3), (a, tr.accel_ned_m_s2)
                checked += 1
                manoeuvring += bool(np.linalg.norm(tr.accel_ned_m_s2) > 0.3)
            elif t == "ODOMETRY" and m.time_usec in by_t:
                tr = by_t[m.time_usec]
                od = decode_state(m)
                v = quat_to_R(np.array(od.q_LB)) @ np.array(od.velocity_frd_m_s)
                assert np.allclose(v, tr.velocity_ned_m_s, atol=1e-3)
                assert (m.frame_id, m.child_frame_id) == (1, 12)
            elif t == "ATTITUDE_QUATERNION":
                tr = sv.truth_at(m.time_boot_ms / 1000.0)
                if abs(tr.time_s * 1000 - m.time_boot_ms) < 1:
                    assert np.allclose(decode_state(m).q_LB, tr.q_LB, atol=1e-5)
        assert checked >= 20 and manoeuvring >= 5
        gp = decode_state(client.last["GLOBAL_POSITION_INT"])
        tr = sv.truth_at(gp.time_boot_ms / 1000.0)
        assert gp.relative_alt_m == pytest.approx(-tr.position_ned_m[2], abs=0.01)
        assert gp.alt_msl_m == pytest.approx(100.0 - tr.position_ned_m[2], abs=0.01)
        # latitude/longitude through the FDM's own map (sim.vehicle.geodesy)
        north_m, east_m, _ = sv.shim.map.geodetic_to_ned(gp.lat_deg, gp.lon_deg, gp.alt_msl_m)
        assert north_m == pytest.approx(tr.position_ned_m[0], abs=0.05)
        assert east_m == pytest.approx(tr.position_ned_m[1], abs=0.05)
        home = client.cmd.command_long(px4.MAV_CMD_GET_HOME_POSITION)
        assert home.result == px4.MAV_RESULT_ACCEPTED


MAVUTIL_CLIENT = r"""
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection("udpin:127.0.0.1:%s" % sys.argv[1], dialect="common",
                               source_system=255)
hb = m.wait_heartbeat(timeout=5)
print("HB", hb.autopilot, hb.type, m.flightmode, bool(m.motors_armed()))
m.mav.command_long_send(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)  # DO_SET_MODE AUTO.LOITER
ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
print("ACK", ack.command, ack.result)
end = time.time() + 3
while time.time() < end:
    hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
    if hb is not None and m.flightmode != "POSCTL":
        break
print("MODE", m.flightmode)
"""


def test_stock_pymavlink_mavutil_decodes_the_px4_modes(tmp_path):
    """pymavlink's own PX4 mode decoder (mavutil.flightmode) reads what the shim sends."""
    import subprocess
    import sys

    port_holder = Client()
    port = port_holder.address[1]
    port_holder.close()

    class _At:
        address = ("127.0.0.1", port)

    path = write_scenario(tmp_path)
    with ServedVehicle(path, _At()):
        res = subprocess.run(
            [sys.executable, "-c", MAVUTIL_CLIENT, str(port)],
            capture_output=True,
            text=True,
            timeout=20,
        )
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "HB 12 4 POSCTL True" in lines, res.stdout
    assert "ACK 176 0" in lines
    assert "MODE LOITER" in lines


def _param_set(client: Client, name: str, value: float, ptype: int):
    client.link.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))
    return client.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 5.0)


def test_params_loss_timeout_and_action_settable_like_px4(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        client.link.send(mavlink2.MAVLink_param_request_list_message(1, 1))

        def all_params() -> bool:
            pv = [m for _, m in client.log if m.get_type() == "PARAM_VALUE"]
            return bool(pv) and len({m.param_index for m in pv}) >= pv[0].param_count

        client.pump_until(all_params, 10.0)
        names = {m.param_id: m.param_value for _, m in client.log if m.get_type() == "PARAM_VALUE"}
        assert names["COM_OF_LOSS_T"] == 1.0 and names["COM_OBL_RC_ACT"] == 5.0
        assert {"MIS_TAKEOFF_ALT", "MAV_SYS_ID", "MAV_TYPE"} <= set(names)
        pv = _param_set(client, "COM_OF_LOSS_T", 0.5, 9)
        assert pv is not None and pv.param_value == 0.5
        pv = _param_set(client, "COM_OBL_RC_ACT", 4, 6)  # loss action: Land
        assert pv is not None and pv.param_value == 4.0
        before = dict(sv.shim.params)
        for bad, val in (("COM_OF_LOSS_T", math.nan), ("COM_OBL_RC_ACT", 2), ("MAV_SYS_ID", 7)):
            pv = _param_set(client, bad, val, 9)  # refused: the unchanged value comes back
            assert pv is not None and pv.param_value == before[bad], bad
        texts = [m.text for _, m in client.log if m.get_type() == "STATUSTEXT"]
        assert any("COM_OBL_RC_ACT" in t for t in texts)
        assert sv.shim.params["COM_OF_LOSS_T"] == 0.5 and sv.shim.params["MAV_SYS_ID"] == 1
        _enter_offboard(client)
        t_last = _stream_sim(client, sv, VEL_SP, 0.3)  # on the sim clock
        hb = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.AUTO_LAND.custom_mode,
            20.0,
        )
        assert hb is not None, "loss action Land not taken"
        assert sv.shim.mode_log[-1][1] == px4.AUTO_LAND
        assert 0.4 <= sv.shim.mode_log[-1][0] - t_last <= 0.5 + 0.2


def _upload(client: Client, items: list) -> int:
    """Upload MISSION_ITEM_INTs as a ground station does: count, then each item the
    vehicle asks for. Returns the MISSION_ACK result."""
    client.link.send(mavlink2.MAVLink_mission_count_message(1, 1, len(items), 0))
    for _ in range(len(items) + 2):
        m = client.wait_for(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), 5.0)
        assert m is not None, "no answer during the upload"
        if m.get_type() == "MISSION_ACK":
            return m.type
        client.link.send(items[m.seq])
    raise AssertionError("upload did not end")


def _item(seq: int, cmd: int, ned=None, alt: float = math.nan, p=(0.0, 0.0, 0.0, math.nan)):
    lat, lon = ned if ned is not None else (0, 0)
    return mavlink2.MAVLink_mission_item_int_message(
        1, 1, seq, 6, cmd, 0, 1, *p, lat, lon, alt
    )  # frame 6: MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def test_mission_upload_download_and_bad_items(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        for kind in (0, 1, 2):  # what QGroundControl and MAVProxy ask on connect
            client.link.send(mavlink2.MAVLink_mission_request_list_message(1, 1, kind))
            m = client.wait_for(
                lambda m, k=kind: m.get_type() == "MISSION_COUNT" and m.mission_type == k, 5.0
            )
            assert m is not None and m.count == 0, kind
        g = [round(x * 1e7) for x in sv.shim.ned_to_geodetic((30.0, 20.0, 0.0))]
        plan = [_item(0, 22, alt=10.0), _item(1, 16, g, 15.0), _item(2, 178, p=(1, 3.0, -1, 0))]
        assert _upload(client, plan) == mavlink2.MAV_MISSION_ACCEPTED
        assert [i.command for i in sv.shim.mission.items] == [22, 16, 178]
        # download it back
        client.link.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 0))
        m = client.wait_for(lambda m: m.get_type() == "MISSION_COUNT" and m.count == 3, 5.0)
        assert m is not None
        client.link.send(mavlink2.MAVLink_mission_request_int_message(1, 1, 1, 0))
        it = client.wait_for(lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == 1, 5.0)
        assert it is not None and (it.command, it.x, it.y, it.z) == (16, g[0], g[1], 15.0)
        # an item the vehicle cannot fly ends the upload and keeps the plan
        bad = [_item(0, 16, g, 15.0), _item(1, 31, g, 15.0)]  # 31: NAV_LOITER_TO_ALT
        assert _upload(client, bad) == mavlink2.MAV_MISSION_UNSUPPORTED
        assert len(sv.shim.mission.items) == 3
        frame_bad = [
            mavlink2.MAVLink_mission_item_int_message(1, 1, 0, 1, 16, 0, 1, 0, 0, 0, 0, 5, 5, 5)
        ]
        assert _upload(client, frame_bad) == mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
        # a fence plan is its own: a mission item in it is refused, the mission is kept
        client.link.send(mavlink2.MAVLink_mission_count_message(1, 1, 1, 1))
        req = client.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", 5.0)
        assert req is not None and req.mission_type == 1
        client.link.send(
            mavlink2.MAVLink_mission_item_int_message(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, *g, 5, 1)
        )
        ack = client.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == 1, 5.0)
        assert ack is not None and ack.type == mavlink2.MAV_MISSION_UNSUPPORTED
        assert len(sv.shim.mission.items) == 3 and sv.shim.mission.plans[1] == ()
        client.link.send(mavlink2.MAVLink_mission_clear_all_message(1, 1, 0))
        _caught_up(sv, client)
        assert sv.shim.mission.items == ()


def test_mission_flown_from_the_ground_takeoff_waypoints_speed_land(tmp_path, client):
    """AUTO.MISSION from a landed start: takes off, flies each waypoint (the second at the
    plan's DO_CHANGE_SPEED), reports each item reached, lands on the land item, disarms."""
    path = write_scenario(tmp_path, airborne=False, position_m=(0.0, 0.0, 0.0))
    with ServedVehicle(path, client, speed=10.0) as sv:
        _hb(client)
        geo = lambda n, e: [round(x * 1e7) for x in sv.shim.ned_to_geodetic((n, e, 0.0))]  # noqa: E731
        plan = [
            _item(0, 22, alt=12.0),
            _item(1, 16, geo(30.0, 20.0), 15.0),
            _item(2, 178, p=(1, 3.0, -1, 0)),
            _item(3, 16, geo(0.0, 40.0), 15.0),
            _item(4, 21, geo(0.0, 40.0), 0.0),
        ]
        assert _upload(client, plan) == mavlink2.MAV_MISSION_ACCEPTED
        mission = px4.AUTO_MISSION
        assert client.cmd.set_mode(mission).result == px4.MAV_RESULT_TEMPORARILY_REJECTED
        assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
        assert client.cmd.set_mode(mission).result == px4.MAV_RESULT_ACCEPTED
        hb = client.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT" and not m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            150.0,  # a deadline; the flight is ~15 s of wall time at 10x when idle
        )
        assert hb is not None, "mission did not end in a landing"
        reached = [m.seq for _, m in client.log if m.get_type() == "MISSION_ITEM_REACHED"]
        assert reached == [0, 1, 2, 3, 4]  # DO items too, as PX4 reports them
        tr = np.array([t.position_ned_m for t in sv.truths])
        v = np.array([t.velocity_ned_m_s for t in sv.truths])
        assert -tr[:, 2].min() == pytest.approx(15.0, abs=0.5)
        k1 = int(np.argmin(np.hypot(tr[:, 0] - 30.0, tr[:, 1] - 20.0)))
        assert np.hypot(tr[k1, 0] - 30.0, tr[k1, 1] - 20.0) < 0.6  # the first waypoint
        leg2 = np.hypot(v[k1:, 0], v[k1:, 1])  # after the DO_CHANGE_SPEED to 3 m/s
        assert np.median(leg2[leg2 > 2.7]) == pytest.approx(3.0, abs=0.1)
        assert leg2.max() < 1.2 * 3.0 and np.hypot(v[:k1, 0], v[:k1, 1]).max() > 4.5
        wait_sim_elapsed(sv, client, 0.02)
        assert np.hypot(*sv.truths[-1].position_ned_m[:2] - np.array([0.0, 40.0])) < 0.6
        assert sv.truths[-1].on_ground and not sv.shim.armed


def test_set_mode_message_maps_to_do_set_mode(tmp_path, client):
    path = write_scenario(tmp_path)
    with ServedVehicle(path, client) as sv:
        _hb(client)
        for custom, base, result in (
            (px4.AUTO_LOITER.custom_mode, 1, px4.MAV_RESULT_ACCEPTED),
            (px4.OFFBOARD.custom_mode, 1, px4.MAV_RESULT_TEMPORARILY_REJECTED),  # no stream
            (99 << 16, 1, px4.MAV_RESULT_DENIED),
            (px4.POSCTL.custom_mode, 0, px4.MAV_RESULT_UNSUPPORTED),  # custom bit missing
        ):
            client.link.send(mavlink2.MAVLink_set_mode_message(1, base, custom))
            ack = client.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 5.0)
            assert ack is not None and (ack.command, ack.result) == (176, result), custom
        assert sv.shim.mode == px4.AUTO_LOITER


def test_body_ned_setpoints_rotate_with_the_heading(tmp_path, client):
    import numpy as np

    path = write_scenario(tmp_path, yaw_deg=90.0)  # facing east
    with ServedVehicle(path, client) as sv:
        _hb(client)
        sp = PositionTarget(0, velocity_m_s=(3.0, 0.0, 0.0), frame=px4.MAV_FRAME_BODY_NED)
        _enter_offboard(client, sp)
        _stream_sim(client, sv, sp, 2.5)
        assert sv.shim.flown_sp.velocity_ned_m_s == pytest.approx((0.0, 3.0, 0.0), abs=1e-6)
        v = np.mean([tr.velocity_ned_m_s for tr in sv.truths[-30:]], axis=0)
        assert abs(v[0]) < 0.05 and abs(v[2]) < 0.05 and 2.5 < v[1] < 3.5, v  # east, not north


def test_realtime_gives_up_a_host_stall_instead_of_sprinting(tmp_path):
    """A real-time sim stalled by its host (here: one step that takes 0.4 s of wall time)
    resumes at its pace; it does not step flat out to catch up, which would advance sim
    time past the clients' timeouts (COM_OF_LOSS_T) while they, stalled too, sent nothing."""
    path = write_scenario(tmp_path, position_m=(0.0, 0.0, -30.0))
    speed, stall_s = 4.0, 0.4
    samples: list[tuple[float, float]] = []  # (wall s, sim s) at each step
    with ServedVehicle(path, None, speed=speed) as sv:

        def hook(tr):
            samples.append((time.monotonic(), tr.time_s))
            if len(samples) == 60:
                time.sleep(stall_s)

        sv.server.step_hook = hook
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and (
            len(samples) < 60 or samples[-1][0] - samples[59][0] < 1.0
        ):
            time.sleep(0.02)
    assert len(samples) > 60 and samples[-1][0] - samples[59][0] >= 1.0, "sim stopped stepping"
    stats = sv.server.stats
    assert stats.realtime_slips >= 1
    assert stats.realtime_slipped_s >= stall_s - REALTIME_MAX_LAG_S - 0.05
    # after the stall, sim time never runs ahead of speed x wall time by more than the
    # allowed lag (plus a step)
    w0, s0 = samples[60]
    dt = 1.0 / 120
    for w, s in samples[61:]:
        assert s - s0 <= speed * (w - w0 + REALTIME_MAX_LAG_S) + dt, (
            f"sim ran {s - s0:.2f} s in {w - w0:.2f} s of wall time after a stall"
        )


def test_a_yaw_setpoint_is_flown_within_the_yaw_rate_limit(tmp_path, client):
    """SET_POSITION_TARGET_LOCAL_NED with a yaw (bit 1024 clear) turns the vehicle to it at
    no more than MPC_YAWRAUTO_MAX (45 deg/s), as PX4 does; the companion relies on it to
    face each leg."""
    path = write_scenario(tmp_path, model="jsbsim")
    sp = PositionTarget(0, velocity_m_s=(0.0, 0.0, 0.0), yaw_rad=math.radians(120.0))
    with ServedVehicle(path, client, speed=4.0) as sv:
        _hb(client)
        _enter_offboard(client, sp)
        _stream_sim(client, sv, sp, 8.0)  # 2 s of wall time at 4x when idle
    yaw = np.unwrap([R_to_yaw(tr.R_LB) for tr in sv.truths])
    t = np.array([tr.time_s for tr in sv.truths])
    assert math.degrees(yaw[-1]) == pytest.approx(120.0, abs=1.0), "yaw setpoint not flown"
    # the commanded rate is limited; the body's rate loop overshoots it briefly (48 deg/s
    # over a quarter second, as test_controller allows): the turn as a whole is at the limit
    k = round(0.25 / float(np.median(np.diff(t))))
    peak = math.degrees(float(((yaw[k:] - yaw[:-k]) / (t[k:] - t[:-k])).max()))
    assert peak < 45.0 * 1.1, f"turned at {peak:.1f} deg/s over 0.25 s"
    t10, t90 = (t[np.argmax(yaw >= math.radians(f * 120.0))] for f in (0.1, 0.9))
    mean = 0.8 * 120.0 / (t90 - t10)
    assert 45.0 * 0.9 < mean < 45.0 * 1.05, f"turned at {mean:.1f} deg/s on average"


def R_to_yaw(R_LB) -> float:
    """Yaw (rad) of a body -> NED rotation (ZYX)."""
    return math.atan2(float(R_LB[1][0]), float(R_LB[0][0]))


def test_armed_again_on_the_ground_after_a_landing_it_waits_for_its_takeoff(tmp_path, client):
    """PX4 disarms on landing only a vehicle that has flown since it was armed: MAVSDK's
    telemetry_takeoff_and_land, run after takeoff_and_land, arms the landed vehicle again
    (still in AUTO.LAND) and must be able to take off."""
    path = write_scenario(tmp_path, airborne=False, position_m=(0.0, 0.0, 0.0))
    with ServedVehicle(path, client, speed=4.0) as sv:
        _hb(client)
        assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), math.nan)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
        up = client.wait_for(
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px4.AUTO_LOITER.custom_mode,
            60.0,
        )
        assert up is not None, "takeoff did not end in Hold"
        assert client.cmd.command_long(px4.MAV_CMD_NAV_LAND).result == px4.MAV_RESULT_ACCEPTED
        down = client.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT" and not m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            80.0,
        )
        assert down is not None, "did not land and disarm"
        assert client.cmd.arm().result == px4.MAV_RESULT_ACCEPTED
        wait_sim_elapsed(sv, client, 1.2)  # 0.3 s of wall time at 4x when idle
        assert sv.shim.armed, "disarmed at once, as if it had just landed"
        ack = client.cmd.command_long(px4.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), math.nan)
        assert ack.result == px4.MAV_RESULT_ACCEPTED
