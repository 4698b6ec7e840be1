"""The mission runner's state machine, in-process (no UDP): phases, legs, yaw.

A small kinematic vehicle stands in for the autopilot: it tracks the commanded velocity
(or position) with a first-order lag and turns to the commanded yaw at PX4's
MPC_YAWRAUTO_MAX (45 deg/s). The runner is driven at the camera's 30 Hz with no
obstacles (no avoider steps)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from visavoid.companion.mission import load_mission
from visavoid.companion.mission_runner import (
    ALIGN_TOL_DEG,
    RAMP_ACCEL_M_S2,
    RAMP_MIN_SPEED_FRACTION,
    MissionRunner,
    Phase,
    yaw_of,
)
from visavoid.companion.setpoints import GuidanceCommand
from visavoid.core.avoider import AvoiderStep, TrackInfo
from visavoid.core.legs import LegFrame, wrap_pi
from visavoid.core.types import OwnShipState

ROOT = Path(__file__).resolve().parents[2]
FT = 0.3048
DT = 1.0 / 30.0
TAU_S = 0.3  # the stand-in vehicle's velocity lag
YAW_RATE_MAX = math.radians(45.0)
POS_GAIN = 1.0


class KinematicVehicle:
    """Velocity with a first-order lag towards the command; yaw at <= 45 deg/s."""

    def __init__(self, p, v, yaw):
        self.p, self.v, self.yaw, self.t = np.array(p, float), np.array(v, float), yaw, 0.0

    def own(self) -> OwnShipState:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return OwnShipState(self.t, self.p, self.v, np.zeros(3), R)

    def fly(self, cmd: GuidanceCommand, dt: float) -> None:
        v_cmd = np.zeros(3) if cmd.velocity_ned_m_s is None else np.array(cmd.velocity_ned_m_s)
        if cmd.position_ned_m is not None:
            v_cmd = v_cmd + POS_GAIN * (np.array(cmd.position_ned_m) - self.p)
        self.v += (v_cmd - self.v) * (dt / TAU_S)
        self.p += self.v * dt
        if cmd.yaw_rad is not None:
            err = wrap_pi(cmd.yaw_rad - self.yaw)
            self.yaw = wrap_pi(self.yaw + max(-YAW_RATE_MAX * dt, min(YAW_RATE_MAX * dt, err)))
        self.t += dt


def _run(mission, veh, t_end_s, events=None, frames=None):
    """Drive the runner; returns (phase per frame, yaw setpoints, runner)."""
    r = MissionRunner(
        mission,
        emit=(lambda k, s: events.append((veh.t, k, s))) if events is not None else None,
        on_new_frame=(lambda old, new: frames.append((old, new))) if frames is not None else None,
    )
    phases, yaw_sp, rows = [], [], []
    r.begin(veh.own())
    r.on_offboard()
    while veh.t < t_end_s and r.phase != Phase.DONE:
        own = veh.own()
        cmd = r.update(veh.t, own, None)
        phases.append(r.phase)
        yaw_sp.append(cmd.yaw_rad if cmd is not None else None)
        rows.append((veh.t, r.phase, r.leg, yaw_of(own), veh.p.copy()))
        if r.phase == Phase.HOLD:
            r.on_hold()
        if cmd is not None:
            veh.fly(cmd, DT)
        else:
            veh.t += DT
    return phases, yaw_sp, r, rows


def _collapse(seq):
    out = []
    for x in seq:
        if not out or out[-1] != x:
            out.append(x)
    return out


def test_square_flies_every_leg_facing_it_and_stops_at_each_corner():
    m = load_mission(ROOT / "sim/scenarios/missions/square.toml")
    veh = KinematicVehicle(np.array([200.0, 0.0, -400.0]) * FT, [50 * FT, 0.0, 0.0], 0.0)
    events, frames = [], []
    phases, yaw_sp, r, rows = _run(m, veh, 400.0, events, frames)
    A, B, L = Phase.AVOID, Phase.BRAKE, Phase.ALIGN
    assert _collapse(phases) == [A, B, L, A, B, L, A, B, L, A, Phase.STOP, Phase.HOLD]
    assert r.phase == Phase.DONE and r.finished
    headings = [0.0, 90.0, 180.0, -90.0]
    # every avoiding leg is flown facing it: from its first AVOID frame on, within the
    # alignment tolerance of the leg's heading
    for leg, hdg in enumerate(headings):
        yaws = [y for _, ph, lg, y, _ in rows if ph == A and lg == leg]
        assert yaws, f"leg {leg} never flown"
        err = max(abs(math.degrees(wrap_pi(y - math.radians(hdg)))) for y in yaws)
        assert err <= ALIGN_TOL_DEG + 0.5, f"leg {leg}: yaw off the heading by {err:.2f} deg"
    # the yaw setpoint turns at the mission's rate, never a step beyond it
    ys = np.unwrap([y for y in yaw_sp if y is not None])
    assert np.max(np.abs(np.diff(ys))) <= m.yaw_rate_rad_s * DT + 1e-9
    # each corner stopped at its waypoint (BRAKE) before the turn
    for leg in range(3):
        wp = m.waypoints[leg].position_ned_m
        at_align = next(p for _, ph, lg, _, p in rows if ph == L and lg == leg + 1)
        assert np.linalg.norm(at_align - wp) < 1.0, f"corner {leg}: stopped {at_align - wp} off"
    # a new frame per leg (ALIGN defines it, AVOID re-anchors it where the turn ended)
    legs_framed = [new for _, new in frames]
    assert [round(math.degrees(f.heading_rad)) % 360 for f in legs_framed] == [
        0, 90, 90, 180, 180, 270, 270,
    ]  # fmt: skip
    assert frames[0][0] is None and all(old is not None for old, _ in frames[1:])
    kinds = [k for _, k, _ in events]
    assert kinds.count("waypoint") == 4 and kinds.count("arrived") == 1


def test_nearly_straight_legs_are_flown_through_at_the_cruise_speed(tmp_path):
    text = (ROOT / "sim/scenarios/missions/square.toml").read_text()
    text = text.replace("[1400.0, 1200.0, -400.0]", "[2600.0, 60.0, -400.0]")  # a 2.9 deg bend
    text = text.replace(
        "[[waypoints]]\nposition_ft = [200.0, 1200.0, -400.0]\navoid = true\n\n"
        "[[waypoints]]\nposition_ft = [200.0, 0.0, -400.0]\navoid = true\n\n",
        "",
    )
    text = text.replace("[200.0, -200.0, -400.0]", "[2800.0, 70.0, -400.0]")
    text = text.replace('"../../data', f'"{ROOT}/sim/data')
    p = tmp_path / "bend.toml"
    p.write_text(text)
    m = load_mission(p)
    assert len(m.waypoints) == 3
    veh = KinematicVehicle(np.array([200.0, 0.0, -400.0]) * FT, [50 * FT, 0.0, 0.0], 0.0)
    phases, _, _, rows = _run(m, veh, 200.0)
    assert Phase.BRAKE not in phases and Phase.ALIGN not in phases
    speeds = [np.linalg.norm(v) for v in np.diff([p for *_, p in rows], axis=0) / DT]
    on_legs = [s for s, (_, ph, *_r) in zip(speeds, rows[1:], strict=True) if ph == Phase.AVOID]
    assert min(on_legs) > 0.95 * 50 * FT, "slowed down at a bend within TURN_CONTINUE_DEG"


def test_a_misaligned_airborne_start_turns_before_it_flies_the_leg():
    m = load_mission(ROOT / "sim/scenarios/missions/paper.toml")
    veh = KinematicVehicle(np.array([200.0, 0.0, -400.0]) * FT, [0.0, 0.0, 0.0], math.radians(70))
    phases, _, _, rows = _run(m, veh, 15.0)
    assert _collapse(phases)[:2] == [Phase.ALIGN, Phase.AVOID]
    first_avoid = next(y for _, ph, _, y, _ in rows if ph == Phase.AVOID)
    assert abs(math.degrees(first_avoid)) <= ALIGN_TOL_DEG


def test_link_loss_waits_and_offboard_resumes_on_the_next_frame():
    m = load_mission(ROOT / "sim/scenarios/missions/paper.toml")
    veh = KinematicVehicle(np.array([200.0, 0.0, -400.0]) * FT, [50 * FT, 0.0, 0.0], 0.0)
    r = MissionRunner(m)
    r.begin(veh.own())
    assert r.phase == Phase.WAIT and r.frame is not None and r.runs_avoider
    r.on_offboard()
    assert r.phase == Phase.WAIT  # the switch takes effect with the next frame
    r.update(0.0, veh.own(), None)
    assert r.phase == Phase.AVOID
    r.on_link_lost()
    assert r.phase == Phase.WAIT and r.v_ref_L is None
    cmd = r.update(DT, veh.own(), None)
    assert r.phase == Phase.WAIT and cmd is not None and cmd.yaw_rad == pytest.approx(0.0)
    r.on_offboard()
    r.update(2 * DT, veh.own(), None)
    assert r.phase == Phase.AVOID


def test_leg_frame_of_a_turned_route_is_the_turned_frame():
    """What makes a turned flight the same flight: the frame of the leg turned by psi is
    the original frame turned by psi."""
    psi = math.radians(117.0)
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    a, b = np.array([10.0, 5.0, -100.0]), np.array([400.0, 30.0, -130.0])
    f0, f1 = LegFrame.between(a, b), LegFrame.between(Rz @ a, Rz @ b)
    np.testing.assert_allclose(f1.R_NL, Rz @ f0.R_NL, atol=1e-12)


def _return_after_a_late_jump(
    tmp_path, fraction: float, offset_m: float = 110.0, *, up: bool = False,
    vertical_limits: bool = False,
):  # fmt: skip
    """The moving mission's first leg, flown by the runner with the real avoider (no
    obstacles: its PN to the waypoint); at 80 % of the leg the vehicle is put offset_m
    aside (``up``: above), as after passing an intruder far out. ``vertical_limits``:
    the mission's return_within_vertical_limits. Returns (cross-track miss at the
    waypoint plane m, lowest along-track velocity reference m/s, events)."""
    from visavoid.companion.entry import make_avoider
    from visavoid.core.camera import CameraModel

    src = (ROOT / "sim/scenarios/missions/moving.toml").read_text()
    text = src.replace("return_accel_fraction = 0.6", f"return_accel_fraction = {fraction}")
    assert text != src or fraction == 0.6
    if vertical_limits:
        text = text.replace("[avoidance]", "[avoidance]\nreturn_within_vertical_limits = true")
    path = tmp_path / "moving.toml"
    path.write_text(text.replace("../../data/", str(ROOT / "sim/data") + "/"))
    m = load_mission(path)
    avoider = make_avoider(m, CameraModel.from_hfov(640, 480, 90.0))
    veh = KinematicVehicle(np.array([200.0, 0.0, -400.0]) * FT, [50 * FT, 0.0, 0.0], 0.0)
    events: list = []
    r = MissionRunner(m, emit=lambda k, s: events.append((veh.t, k, s)))
    r.begin(veh.own())
    r.on_offboard()
    jumped, v_min, frame = False, math.inf, None
    while veh.t < 120.0 and not r.waypoint_events:
        own = veh.own()
        step = None
        if r.phase == Phase.AVOID:
            frame = r.frame
            own_L = frame.own_to_leg(own)
            if not jumped and float(own_L.position_ned_m[0]) >= 0.8 * frame.length_m:
                jump_L = [0.0, 0.0, -offset_m] if up else [0.0, offset_m, 0.0]
                veh.p = veh.p + frame.R_NL @ np.array(jump_L)
                jumped = True
                continue
            step = avoider.step(own_L, [], frame.waypoint_leg_m)
        cmd = r.update(veh.t, own, step)
        if r.v_ref_L is not None and r.phase == Phase.AVOID:
            v_min = min(v_min, float(r.v_ref_L[0]))
        veh.fly(cmd, DT)
    assert jumped and r.waypoint_events, "the leg was not flown to its waypoint"
    at = frame.point_to_leg(r.waypoint_events[0][2])
    return float(np.hypot(at[1], at[2])), v_min, events


def test_the_return_slows_along_the_leg_to_reach_the_waypoint_from_far_aside(tmp_path):
    # 110 m aside with 20 % of the 1600 ft leg (6.4 s at the cruise speed) left: PN would
    # need 3 x 110 / 6.4² = 8 m/s², twice the 4 m/s² limit, and misses at the cruise speed
    miss0, v0, _ = _return_after_a_late_jump(tmp_path, 0.0)
    assert miss0 > 5.0 * FT, f"without the slow-down the return should miss: {miss0:.2f} m"
    assert v0 == pytest.approx(50 * FT), f"without it the speed stays the cruise: {v0}"
    miss, v, events = _return_after_a_late_jump(tmp_path, 0.6)
    assert miss < 5.0 * FT, f"with return_accel_fraction 0.6 the waypoint missed by {miss:.2f} m"
    assert 0.25 * 50 * FT <= v < 0.8 * 50 * FT, f"along-track reference went down to {v:.2f} m/s"
    logged = [s for _, k, s in events if k == "phase" and s.startswith("return: slowing")]
    # once, and only for a real slow-down: the cap hovers within a rate step of the cruise
    # speed on most legs, and every dip below it was logged (71 lines here, "to 15.24 m/s")
    assert len(logged) == 1, logged


def test_the_return_slows_along_the_leg_to_come_down_within_the_descent_limit(tmp_path):
    # 20 m above with 20 % of the leg (6.4 s at the cruise speed) left: PN would end
    # sinking at 1.5 x 20 / 6.4 = 4.7 m/s, over the mission's 3 m/s descent limit (the
    # runner clamps its reference to it): at the cruise speed the waypoint is crossed
    # high, as in layout 0191 under noisy_nav
    miss0, v0, _ = _return_after_a_late_jump(tmp_path, 0.0, 20.0, up=True)
    assert miss0 > 5.0 * FT, f"without the slow-down the return should miss: {miss0:.2f} m"
    assert v0 == pytest.approx(50 * FT), f"without it the speed stays the cruise: {v0}"
    miss, v, _ = _return_after_a_late_jump(tmp_path, 0.0, 20.0, up=True, vertical_limits=True)
    assert miss < 5.0 * FT, f"within the vertical limits the waypoint missed by {miss:.2f} m"
    assert 0.25 * 50 * FT <= v < 0.8 * 50 * FT, f"along-track reference went down to {v:.2f} m/s"


def _mid_leg_runner(mission):
    """A runner flying the paper mission's first (avoiding) leg at the cruise speed, from
    a start facing it: (runner, the leg frame's origin NED m)."""
    start = KinematicVehicle([60.96, 0.0, -121.92], [mission.cruise_speed_m_s, 0.0, 0.0], 0.0)
    r = MissionRunner(mission)
    r.begin(start.own())
    r.on_offboard()
    r.update(0.0, start.own(), None)
    assert r.phase == Phase.AVOID
    return r, r.frame.origin_ned_m.copy()


@pytest.mark.parametrize("yaw_off_deg, resumed", [(3.0, True), (10.0, True), (20.0, False)])
def test_a_leg_resumed_after_a_failsafe_goes_on_from_the_vehicles_speed(yaw_off_deg, resumed):
    """After the offboard-loss failsafe the vehicle holds (decelerating, its yaw drifting a
    few degrees) and the companion asks for OFFBOARD again. Facing the leg within
    RESUME_FACING_DEG (15), the leg goes on in its frame from the speed the vehicle kept (the
    along-track reference starts there and ramps up); it used to stop to ALIGN at 1 deg
    and start again from rest, which cost a 2 s outage some 15 s of flight. Turned
    further, it still aligns at rest first."""
    m = load_mission(ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml")
    r, origin = _mid_leg_runner(m)
    # the failsafe: 86 m off the leg (avoiding), slowed to 8 m/s, yaw off by yaw_off_deg
    yaw = math.radians(-yaw_off_deg)
    v_ned = [8.0 * math.cos(yaw), 8.0 * math.sin(yaw), 0.0]
    veh = KinematicVehicle([275.0, 85.0, -121.0], v_ned, yaw)
    r.on_link_lost()
    assert r.phase == Phase.WAIT
    r.update(14.0, veh.own(), None)
    r.on_offboard()
    cmd = r.update(14.0 + DT, veh.own(), None)
    if not resumed:
        assert r.phase == Phase.ALIGN
        return
    assert r.phase == Phase.AVOID, r.phase
    np.testing.assert_allclose(r.frame.origin_ned_m, origin, err_msg="leg frame origin")
    v_along = float(r.frame.to_leg(cmd.velocity_ned_m_s)[0])
    u = 8.0 * math.cos(yaw)
    assert u < v_along <= u + RAMP_ACCEL_M_S2 * DT + 1e-9, (
        f"along-track reference {v_along:.3f} m/s"
    )
    assert cmd.yaw_rad == pytest.approx(r.frame.heading_rad), "yaw setpoint: the leg's heading"


@pytest.mark.parametrize("with_step", [False, True])
def test_a_resumed_legs_velocity_reference_starts_from_the_vehicles_velocity(with_step):
    """Re-engaged in the middle of a manoeuvre, the vehicle still moves sideways (and
    here up) from it: the velocity reference of the first command goes on from that
    velocity across the leg, plus the avoider's command over the frame. Started at zero
    across the leg, it braked the sideways speed the avoidance had built up, and layout
    349 of the acceptance set passed its sphere at 99.4 ft under link_outage (108 ft
    without the outage)."""
    m = load_mission(ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml")
    r, _ = _mid_leg_runner(m)
    v_lat, v_up = 2.5, -0.5  # m/s east (away from the leg) and down (NED: up)
    veh = KinematicVehicle([275.0, 30.0, -122.0], [10.0, v_lat, v_up], 0.0)
    r.on_link_lost()
    r.update(14.0, veh.own(), None)
    veh.t = 14.0 + DT
    r.on_offboard()
    step = _step(veh.t, True, 0.3) if with_step else None
    cmd = r.update(veh.t, veh.own(), step)
    assert r.phase == Phase.AVOID and r.v_along_resumed, r.phase
    v_ref_L = r.frame.to_leg(cmd.velocity_ned_m_s)
    a_lat = float(step.accel_cmd_ned_m_s2[1]) if with_step else 0.0
    assert v_ref_L[1] == pytest.approx(v_lat + a_lat * DT, abs=1e-9), (
        f"across the leg: reference {v_ref_L[1]:.3f} m/s, the vehicle {v_lat} m/s"
    )
    assert v_ref_L[2] == pytest.approx(v_up, abs=1e-9), f"vertical: reference {v_ref_L[2]:.3f}"


def test_a_first_engagement_still_aligns_within_one_degree():
    """The 5 deg tolerance is only a resumed leg's: a mission's first engagement with the
    vehicle 3 deg off the leg turns it first (ALIGN_TOL_DEG)."""
    m = load_mission(ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml")
    veh = KinematicVehicle([60.96, 0.0, -121.92], [15.0, 0.0, 0.0], math.radians(3.0))
    r = MissionRunner(m)
    r.begin(veh.own())
    r.on_offboard()
    r.update(0.0, veh.own(), None)
    assert r.phase == Phase.ALIGN


def _step(t_s: float, critical: bool, demand: float, speed_m_s: float = 0.0) -> AvoiderStep:
    """An avoider step with (or without) a critical track (id 2, moving east at
    ``speed_m_s``) whose command asks for ``demand`` times the paper mission's 4 m/s²
    limit (saturated above 1): all the along-track reference reads of it."""
    a_unlimited = np.array([0.0, -4.0 * demand, 0.0])
    track = TrackInfo(
        track_id=2,
        position_rel_ned_m=np.array([30.0, -10.0, 0.0]),
        covariance_ned_m2=np.eye(3),
        obstacle_position_ned_m=np.array([305.0, -30.0, -121.0]),
        n_updates=100,
        updated=True,
        born=False,
        critical=critical,
        in_cone=critical,
        cone_kind="regular",
        t_go_s=3.0,
        aiming_point_ned_m=np.array([30.0, -18.0, 0.0]),
        velocity_ned_m_s=np.array([0.0, speed_m_s, 0.0]),
    )
    return AvoiderStep(
        time_s=t_s,
        accel_cmd_ned_m_s2=a_unlimited / max(1.0, demand),
        mode="meg" if critical else "pn",
        critical_track_id=2 if critical else None,
        aiming_point_ned_m=np.array([30.0, -18.0, 0.0]) if critical else None,
        t_go_s=3.0 if critical else None,
        t_f_s=t_s + 3.0,
        saturated=demand > 1.0,
        accel_unlimited_ned_m_s2=a_unlimited,
        tracks=(track,),
        ztest=np.zeros((0, 0)),
        ztest_track_ids=(),
        measurement_track_ids=(),
    )


def _along_refs(r: MissionRunner, veh: KinematicVehicle, steps: list) -> list[float]:
    """Fly the runner through ``steps`` (one per frame); the along-track velocity
    reference of each frame's command (m/s)."""
    out = []
    for step in steps:
        cmd = r.update(veh.t, veh.own(), step)
        out.append(float(r.frame.to_leg(cmd.velocity_ned_m_s)[0]))
        veh.fly(cmd, DT)
    return out


@pytest.mark.parametrize("resumed", [True, False])
def test_a_resumed_leg_does_not_speed_up_into_an_aiming_point_out_of_reach(resumed):
    """Layout 0128 of the 1,000-layout set under link_outage: the leg resumed at 10 m/s
    with a sphere 3 s ahead, the Hold having taken out the avoidance's lateral velocity;
    ramping up to the cruise speed shortened the time-to-go the limited lateral
    acceleration needed, and it passed at 95 ft. On a resumed leg the ramp now holds while
    the critical track's command asks for RAMP_HOLD_DEMAND of the limit or more, and slows
    at RAMP_ACCEL_M_S2 while it is at the limit, to no lower than RAMP_MIN_SPEED_FRACTION
    of the cruise; it ramps up again below that demand, or for a critical track that moves
    (RAMP_STATIC_SPEED_M_S). A leg begun from rest after ALIGN ramps up as before."""
    m = load_mission(ROOT / "sim" / "scenarios" / "missions" / "paper_unknown_range.toml")
    cruise = m.cruise_speed_m_s
    if resumed:
        r, _ = _mid_leg_runner(m)
        veh = KinematicVehicle([275.0, -40.0, -121.0], [10.0, 0.0, 0.0], 0.0)
        r.on_link_lost()
        r.update(14.0, veh.own(), None)
        veh.t = 14.0 + DT
        r.on_offboard()
    else:
        # a start at rest turned 20 deg off the leg: ALIGN, then the leg from rest
        veh = KinematicVehicle([60.96, 0.0, -121.92], [0.0, 0.0, 0.0], math.radians(20.0))
        r = MissionRunner(m)
        r.begin(veh.own())
        r.on_offboard()
        while r.phase != Phase.AVOID and veh.t < 10.0:
            veh.fly(r.update(veh.t, veh.own(), None), DT)
        assert r.phase == Phase.AVOID and r.v_along_ramp is not None, (r.phase, veh.t)
    assert m.avoidance.accel_limit_m_s2 == 4.0
    t0 = veh.t
    held = _along_refs(r, veh, [_step(veh.t + i * DT, True, 0.6) for i in range(15)])
    assert r.phase == Phase.AVOID, r.phase
    slowed = _along_refs(r, veh, [_step(veh.t + i * DT, True, 2.0) for i in range(30)])
    low = _along_refs(r, veh, [_step(veh.t + i * DT, True, 0.3) for i in range(15)])
    free = _along_refs(r, veh, [_step(veh.t + i * DT, False, 0.3) for i in range(15)])
    moving = _along_refs(r, veh, [_step(veh.t + i * DT, True, 2.0, 9.0) for i in range(15)])
    if not resumed:
        ramp = np.diff(held[1:] + slowed + low + free + moving)
        np.testing.assert_allclose(
            ramp, RAMP_ACCEL_M_S2 * DT, rtol=1e-9, err_msg=f"from rest (t0 {t0:.2f} s)"
        )
        return
    assert held[0] == pytest.approx(10.0, abs=RAMP_ACCEL_M_S2 * DT + 1e-9), held[0]
    assert max(held) - min(held) < 1e-9, f"0.6 of the limit: the ramp should hold, went {held}"
    np.testing.assert_allclose(
        np.diff([held[-1], *slowed]),
        -RAMP_ACCEL_M_S2 * DT,
        rtol=1e-9,
        err_msg="at the limit: the reference should slow at RAMP_ACCEL_M_S2",
    )
    assert slowed[-1] >= RAMP_MIN_SPEED_FRACTION * cruise - 1e-9, slowed[-1]
    np.testing.assert_allclose(
        np.diff([slowed[-1], *low, *free]),
        RAMP_ACCEL_M_S2 * DT,
        rtol=1e-9,
        err_msg="asked for less than RAMP_HOLD_DEMAND, or nothing critical: the ramp goes up",
    )
    np.testing.assert_allclose(
        np.diff([free[-1], *moving]),
        RAMP_ACCEL_M_S2 * DT,
        rtol=1e-9,
        err_msg="a critical track moving at 9 m/s (a crossing intruder): the ramp goes up",
    )
