"""The shim's mode and arming state machine (:mod:`sim.autopilot.modes`), in process.

The shim flies a point-mass vehicle and sends into an in-process sink; the sim clock
is driven step by step (no wall clock, no sleeps), so every transition's timing is
exact to one physics step. What is checked is what a MAVLink client sees: COMMAND_ACK
results, HEARTBEAT mode / armed flag / system_status, STATUSTEXT."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from sim.autopilot.shim import AutopilotShim, ShimConfig
from sim.scenarios.scenario import PX4_SITL_HOME
from sim.vehicle.point_mass import PointMassVehicle
from tests.shim_helpers import MessageSink

HZ = 120.0
VEL_MASK = 0b110111000111  # velocity only
ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def _make(airborne: bool, position_m=(0.0, 0.0, -20.0), **cfg):
    if airborne:
        veh = PointMassVehicle(position_m, airborne=True, physics_hz=HZ)
    else:
        veh = PointMassVehicle((position_m[0], position_m[1], 0.0), airborne=False, physics_hz=HZ)
    sink = MessageSink()
    shim = AutopilotShim(
        veh, ShimConfig(home=PX4_SITL_HOME, **cfg), {"offboard": sink}, airborne_start=airborne
    )
    return shim, veh, sink


def _step(shim, veh, n: int = 1, stream=None, every: int = 12) -> None:
    """n physics steps; ``stream`` (a message) is handled every ``every`` steps first."""
    for k in range(n):
        if stream is not None and k % every == 0:
            shim.handle("offboard", stream)
        shim.before_step()
        shim.after_step(veh.step())


def _run_until(shim, veh, cond, max_s: float, stream=None) -> float:
    """Step until cond() (at most max_s of sim time); the sim time it became true."""
    for _ in range(round(max_s * HZ)):
        _step(shim, veh, 1, stream=stream)
        if cond():
            return shim.now_s
    raise AssertionError(f"not reached within {max_s} s (mode {shim.mode.name})")


def _cmd(shim, cmd: int, *p: float, target=(1, 1)) -> int | None:
    sink = shim.links["offboard"].sink
    n = len(sink.msgs)
    params = list(p) + [math.nan] * (7 - len(p))
    shim.handle("offboard", mavlink2.MAVLink_command_long_message(*target, cmd, 0, *params))
    acks = [m for m in sink.of("COMMAND_ACK", n) if m.command == cmd]
    return acks[-1].result if acks else None


def _set_mode(shim, mode: px4.Px4Mode) -> int:
    main, sub = px4.decode_custom_mode(mode.custom_mode)
    return _cmd(shim, px4.MAV_CMD_DO_SET_MODE, 1.0, float(main), float(sub))


def _arm(shim, arm: bool = True, force: bool = False) -> int:
    return _cmd(shim, px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                float(px4.ARM_FORCE_MAGIC) if force else 0.0)  # fmt: skip


def _vel(vn=1.0, ve=0.0, vd=0.0, frame=px4.MAV_FRAME_LOCAL_NED, target=(1, 1)):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, *target, frame, VEL_MASK, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
    )


def _hb(sink, since: int = 0):
    hbs = sink.of("HEARTBEAT", since)
    assert hbs, "no HEARTBEAT"
    return hbs[-1]


def _texts(sink, since: int = 0) -> list[str]:
    return [m.text for m in sink.of("STATUSTEXT", since)]


# ---- start state and arming ---------------------------------------------------------


def test_start_states_ground_disarmed_in_hold_airborne_armed_in_posctl():
    shim, veh, sink = _make(airborne=False)
    _step(shim, veh)  # the first HEARTBEAT goes out at t = 0
    hb = _hb(sink)
    assert (shim.mode, shim.armed) == (px4.AUTO_LOITER, False)
    assert px4.mode_from_custom(hb.custom_mode) == px4.AUTO_LOITER
    assert not hb.base_mode & ARMED_FLAG and hb.system_status == px4.MAV_STATE_STANDBY
    assert not veh.armed
    shim, veh, sink = _make(airborne=True)
    _step(shim, veh)
    hb = _hb(sink)
    assert (shim.mode, shim.armed) == (px4.POSCTL, True)
    assert hb.base_mode & ARMED_FLAG and hb.system_status == px4.MAV_STATE_ACTIVE


def test_arm_is_accepted_on_the_ground_and_announced_at_once():
    shim, veh, sink = _make(airborne=False)
    _step(shim, veh, 30)  # past the t = 0 heartbeat, before the 1 Hz one
    n = len(sink.msgs)
    assert _arm(shim) == px4.MAV_RESULT_ACCEPTED
    assert shim.armed and veh.armed
    hb = _hb(sink, n)  # sent with the ack, not at the next 1 Hz tick
    assert hb.base_mode & ARMED_FLAG and hb.system_status == px4.MAV_STATE_ACTIVE
    # arming again: accepted, no change, no extra heartbeat
    n = len(sink.msgs)
    assert _arm(shim) == px4.MAV_RESULT_ACCEPTED
    assert sink.of("HEARTBEAT", n) == []
    # param1 neither 0 nor 1 is no arm command
    assert _cmd(shim, px4.MAV_CMD_COMPONENT_ARM_DISARM, 0.5) == px4.MAV_RESULT_DENIED
    assert shim.armed
    # disarm on the ground: accepted
    assert _arm(shim, False) == px4.MAV_RESULT_ACCEPTED
    assert not shim.armed and not veh.armed
    assert _hb(sink).system_status == px4.MAV_STATE_STANDBY
    # disarming a disarmed vehicle: accepted, nothing sent but the ack
    n = len(sink.msgs)
    assert _arm(shim, False) == px4.MAV_RESULT_ACCEPTED
    assert [m.get_type() for m in sink.msgs[n:]] == ["COMMAND_ACK"]


def test_disarm_in_the_air_is_refused_unless_forced():
    shim, veh, sink = _make(airborne=True)
    _step(shim, veh, 5)
    n = len(sink.msgs)
    assert _arm(shim, False) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert shim.armed and veh.armed
    assert "Disarming denied: not landed" in _texts(sink, n)
    # the force magic 21196 disarms in the air (the vehicle then falls)
    assert _arm(shim, False, force=True) == px4.MAV_RESULT_ACCEPTED
    assert not shim.armed and not veh.armed
    z0 = float(veh.truth().position_ned_m[2])
    _step(shim, veh, 60)
    assert float(veh.truth().position_ned_m[2]) > z0 + 0.5  # no thrust: falling


def test_commands_for_another_system_are_ignored_and_not_acked():
    shim, _veh, _sink = _make(airborne=True)
    before = shim.counters.commands_wrong_target
    assert _cmd(shim, px4.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0, target=(7, 1)) is None
    assert _cmd(shim, px4.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0, target=(1, 99)) is None
    assert shim.armed
    assert shim.counters.commands_wrong_target == before + 2


# ---- mode requests ---------------------------------------------------------------------


@pytest.mark.parametrize("mode", [px4.MANUAL, px4.STABILIZED, px4.ACRO, px4.ALTCTL, px4.AUTO_READY])
def test_manual_input_modes_are_refused_without_rc(mode):
    shim, _veh, sink = _make(airborne=True)
    n = len(sink.msgs)
    assert _set_mode(shim, mode) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert shim.mode == px4.POSCTL
    assert f"Switching to {mode.name} is not possible" in _texts(sink, n)


def test_set_mode_message_is_acked_as_do_set_mode_and_needs_the_custom_flag():
    shim, _veh, sink = _make(airborne=True)
    base = px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    shim.handle("offboard", mavlink2.MAVLink_set_mode_message(1, base, px4.AUTO_LOITER.custom_mode))
    ack = sink.of("COMMAND_ACK")[-1]
    assert (ack.command, ack.result) == (px4.MAV_CMD_DO_SET_MODE, px4.MAV_RESULT_ACCEPTED)
    assert shim.mode == px4.AUTO_LOITER
    shim.handle("offboard", mavlink2.MAVLink_set_mode_message(1, 0, px4.POSCTL.custom_mode))
    assert sink.of("COMMAND_ACK")[-1].result == px4.MAV_RESULT_UNSUPPORTED
    assert shim.mode == px4.AUTO_LOITER
    assert _cmd(shim, px4.MAV_CMD_DO_SET_MODE, 0.0, 3.0, 0.0) == px4.MAV_RESULT_UNSUPPORTED
    assert _cmd(shim, px4.MAV_CMD_DO_SET_MODE, 1.0, 42.0, 0.0) == px4.MAV_RESULT_DENIED
    assert shim.mode == px4.AUTO_LOITER


def test_every_mode_change_is_logged_and_sent_as_a_heartbeat_at_once():
    shim, veh, sink = _make(airborne=True)
    _step(shim, veh, 30)
    n = len(sink.msgs)
    assert _set_mode(shim, px4.AUTO_LOITER) == px4.MAV_RESULT_ACCEPTED
    assert px4.mode_from_custom(_hb(sink, n).custom_mode) == px4.AUTO_LOITER
    assert shim.mode_log[-1] == (pytest.approx(30 / HZ), px4.AUTO_LOITER)
    # asking for the current mode again: accepted, no new entry, no heartbeat
    n, k = len(sink.msgs), len(shim.mode_log)
    assert _set_mode(shim, px4.AUTO_LOITER) == px4.MAV_RESULT_ACCEPTED
    assert sink.of("HEARTBEAT", n) == [] and len(shim.mode_log) == k


# ---- OFFBOARD entry and loss ----------------------------------------------------------


def test_offboard_entry_needs_a_fresh_setpoint_stream():
    shim, _veh, sink = _make(airborne=True)
    n = len(sink.msgs)
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Switching to Offboard is not possible" in _texts(sink, n)
    # a rejected setpoint (unsupported frame) and one for another vehicle are no proof
    shim.handle("offboard", _vel(frame=7))
    shim.handle("offboard", _vel(target=(5, 1)))
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    # one valid setpoint: accepted, and flown at once
    shim.handle("offboard", _vel(2.0, 0.0, 0.0))
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    assert shim.mode == px4.OFFBOARD
    assert shim.flown_sp is not None and shim.flown_sp.velocity_ned_m_s == (2.0, 0.0, 0.0)


def test_offboard_entry_is_refused_once_the_newest_setpoint_is_older_than_com_of_loss_t():
    shim, veh, _sink = _make(airborne=True, com_of_loss_t_s=0.5)
    shim.handle("offboard", _vel())
    t_sp = shim.now_s
    while shim.now_s - t_sp <= 0.5 - 0.5 / HZ:
        _step(shim, veh)
    assert shim.offboard_signal_fresh()  # age <= COM_OF_LOSS_T: still fresh
    _step(shim, veh, 2)
    assert shim.now_s - t_sp > 0.5 and not shim.offboard_signal_fresh()
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert shim.mode == px4.POSCTL


@pytest.mark.parametrize(
    "obl_rc_act, action",
    [(5, px4.AUTO_LOITER), (0, px4.POSCTL), (4, px4.AUTO_LAND), (3, px4.AUTO_RTL)],
)
def test_offboard_loss_takes_com_obl_rc_act_within_one_step_of_com_of_loss_t(obl_rc_act, action):
    shim, veh, sink = _make(airborne=True)
    shim.params["COM_OBL_RC_ACT"] = float(obl_rc_act)
    sp = _vel(1.0, 0.0, 0.0)
    shim.handle("offboard", sp)
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    _step(shim, veh, round(2.0 * HZ), stream=sp)  # a 10 Hz stream: stays in OFFBOARD
    assert shim.mode == px4.OFFBOARD and not shim.failsafe
    last = shim.last_sp_rx_s
    n = len(sink.msgs)
    t_loss = _run_until(shim, veh, lambda: shim.mode != px4.OFFBOARD, 3.0)
    loss_t = shim.params["COM_OF_LOSS_T"]
    assert loss_t < t_loss - last <= loss_t + 1.0 / HZ + 1e-9
    assert shim.mode == action and shim.failsafe
    assert shim.counters.offboard_losses == 1
    assert f"Offboard signal lost: failsafe {action.name}" in _texts(sink, n)
    hb = _hb(sink, n)
    assert px4.mode_from_custom(hb.custom_mode) == action
    assert hb.system_status == px4.MAV_STATE_CRITICAL
    # the next accepted mode change clears the failsafe
    other = px4.POSCTL if action != px4.POSCTL else px4.AUTO_LOITER
    assert _set_mode(shim, other) == px4.MAV_RESULT_ACCEPTED
    assert not shim.failsafe
    assert _hb(sink).system_status == px4.MAV_STATE_ACTIVE


def test_offboard_loss_action_from_the_config_and_a_refused_com_obl_rc_act():
    shim, veh, sink = _make(airborne=True, loss_action="land")
    assert shim.params["COM_OBL_RC_ACT"] == 4.0
    shim.handle("offboard", mavlink2.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 1.0, 6))
    assert sink.of("PARAM_VALUE")[-1].param_value == 4.0  # 1 (Altitude) needs RC: refused
    shim.handle("offboard", _vel())
    assert _set_mode(shim, px4.OFFBOARD) == px4.MAV_RESULT_ACCEPTED
    _run_until(shim, veh, lambda: shim.mode != px4.OFFBOARD, 2.0)
    assert shim.mode == px4.AUTO_LAND and veh.mode == "land"


# ---- takeoff, land, return ---------------------------------------------------------------


def test_takeoff_needs_armed_on_the_ground_then_holds_at_the_altitude():
    shim, veh, sink = _make(airborne=False)
    alt = PX4_SITL_HOME.alt_m + 8.0
    n = len(sink.msgs)
    assert _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, alt) == (
        px4.MAV_RESULT_TEMPORARILY_REJECTED
    )
    assert "Takeoff denied: disarmed" in _texts(sink, n)
    assert _arm(shim) == px4.MAV_RESULT_ACCEPTED
    low = PX4_SITL_HOME.alt_m + 0.2  # under 0.5 m above home: no takeoff
    assert _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, low) == px4.MAV_RESULT_DENIED
    assert shim.mode == px4.AUTO_LOITER
    n = len(sink.msgs)
    assert _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, alt) == px4.MAV_RESULT_ACCEPTED
    assert shim.mode == px4.AUTO_TAKEOFF
    assert px4.mode_from_custom(_hb(sink, n).custom_mode) == px4.AUTO_TAKEOFF
    _run_until(shim, veh, lambda: shim.mode != px4.AUTO_TAKEOFF, 30.0)
    assert shim.mode == px4.AUTO_LOITER
    assert -float(veh.truth().position_ned_m[2]) == pytest.approx(8.0, abs=0.5)
    # in the air a takeoff is refused, not re-flown
    n = len(sink.msgs)
    assert _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == (
        px4.MAV_RESULT_TEMPORARILY_REJECTED
    )
    assert "Takeoff denied: already flying" in _texts(sink, n)
    assert shim.mode == px4.AUTO_LOITER


def test_takeoff_mode_request_climbs_to_mis_takeoff_alt():
    shim, veh, _sink = _make(airborne=False, takeoff_alt_m=4.0)
    _arm(shim)
    assert _set_mode(shim, px4.AUTO_TAKEOFF) == px4.MAV_RESULT_ACCEPTED
    _run_until(shim, veh, lambda: shim.mode == px4.AUTO_LOITER, 30.0)
    assert -float(veh.truth().position_ned_m[2]) == pytest.approx(4.0, abs=0.5)


def test_land_is_refused_on_the_ground_and_disarms_on_touchdown():
    shim, veh, sink = _make(airborne=False)
    _arm(shim)
    assert _cmd(shim, px4.MAV_CMD_NAV_LAND) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    _run_until(shim, veh, lambda: shim.mode == px4.AUTO_LOITER, 30.0)
    assert _cmd(shim, px4.MAV_CMD_NAV_LAND) == px4.MAV_RESULT_ACCEPTED
    assert shim.mode == px4.AUTO_LAND and shim.armed
    n = len(sink.msgs)
    _run_until(shim, veh, lambda: not shim.armed, 60.0)
    assert veh.truth().on_ground and not veh.armed
    assert shim.mode == px4.AUTO_LAND  # PX4 stays in Land, disarmed
    hb = _hb(sink, n)
    assert not hb.base_mode & ARMED_FLAG and hb.system_status == px4.MAV_STATE_STANDBY


def test_armed_again_after_landing_does_not_disarm_before_it_has_flown():
    shim, veh, _sink = _make(airborne=True, position_m=(0.0, 0.0, -3.0))
    assert _set_mode(shim, px4.AUTO_LAND) == px4.MAV_RESULT_ACCEPTED
    _run_until(shim, veh, lambda: not shim.armed, 30.0)
    # armed on the ground in Land: PX4 waits for the takeoff, it does not disarm at once
    assert _arm(shim) == px4.MAV_RESULT_ACCEPTED
    _step(shim, veh, round(3.0 * HZ))
    assert shim.armed and shim.mode == px4.AUTO_LAND
    # land and RTL are refused on the ground, armed or not
    assert _set_mode(shim, px4.AUTO_LAND) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert _cmd(shim, px4.MAV_CMD_NAV_RETURN_TO_LAUNCH) == px4.MAV_RESULT_TEMPORARILY_REJECTED


def test_return_is_refused_landed_and_otherwise_climbs_flies_home_lands_and_disarms():
    shim, veh, sink = _make(airborne=False, position_m=(30.0, -20.0, 0.0), rtl_return_alt_m=15.0)
    n = len(sink.msgs)
    assert _cmd(shim, px4.MAV_CMD_NAV_RETURN_TO_LAUNCH) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Return denied: landed" in _texts(sink, n)
    _arm(shim)
    _cmd(shim, px4.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, PX4_SITL_HOME.alt_m + 6.0)
    _run_until(shim, veh, lambda: shim.mode == px4.AUTO_LOITER, 30.0)
    assert _cmd(shim, px4.MAV_CMD_NAV_RETURN_TO_LAUNCH) == px4.MAV_RESULT_ACCEPTED
    assert shim.mode == px4.AUTO_RTL
    top = 0.0

    def landed() -> bool:
        nonlocal top
        top = max(top, -float(veh.truth().position_ned_m[2]))
        return not shim.armed

    _run_until(shim, veh, landed, 120.0)
    p = veh.truth().position_ned_m
    assert top == pytest.approx(15.0, abs=0.7)  # climbed to RTL_RETURN_ALT first
    assert math.hypot(float(p[0]), float(p[1])) < 0.5  # landed at home
    assert veh.truth().on_ground and shim.mode == px4.AUTO_RTL
    assert not _hb(sink).base_mode & ARMED_FLAG


def test_mission_is_refused_without_a_plan_or_disarmed():
    shim, _veh, sink = _make(airborne=False)
    n = len(sink.msgs)
    assert _set_mode(shim, px4.AUTO_MISSION) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Mission denied: no mission" in _texts(sink, n)
    lat, lon = shim.ned_to_geodetic((10.0, 0.0, 0.0))
    shim.handle("offboard", mavlink2.MAVLink_mission_count_message(1, 1, 1, 0))
    shim.handle(
        "offboard",
        mavlink2.MAVLink_mission_item_int_message(
            1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 5.0, 0
        ),
    )
    assert sink.of("MISSION_ACK")[-1].type == mavlink2.MAV_MISSION_ACCEPTED
    n = len(sink.msgs)
    assert _set_mode(shim, px4.AUTO_MISSION) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Mission denied: disarmed" in _texts(sink, n)
    _arm(shim)
    assert _set_mode(shim, px4.AUTO_MISSION) == px4.MAV_RESULT_ACCEPTED
    # orbit is entered only through MAV_CMD_DO_ORBIT
    assert _set_mode(shim, px4.POSCTL_ORBIT) == px4.MAV_RESULT_TEMPORARILY_REJECTED
    assert shim.mode == px4.AUTO_MISSION
