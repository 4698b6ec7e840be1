"""The mission runner: the mission's phases as a state machine, and what to fly in each.

Pure logic, no I/O: the companion feeds it own-ship states (NED) and the avoider's steps
once per camera frame (:meth:`MissionRunner.update`) and tells it of mode changes
(:meth:`~MissionRunner.on_offboard`, :meth:`~MissionRunner.on_link_lost`); it returns
the :class:`~visavoid.companion.setpoints.GuidanceCommand` to send, and reports what happened
through ``emit(kind, text)``. Tests drive it in-process, without UDP.

Phases (:class:`Phase`) and their transitions::

    WAIT --offboard, next frame--> AVOID (avoiding leg, vehicle facing it; or a leg
                                          resumed after a failsafe or a restart, facing
                                          it within RESUME_FACING_DEG: from its speed)
                     | ALIGN (avoiding leg, not facing it) | TRANSIT | STOP
    ALIGN --facing the leg (within ALIGN_TOL_DEG) and at rest--> AVOID
    AVOID --waypoint plane crossed--> AVOID (next avoiding leg within TURN_CONTINUE_DEG)
                                    | ALIGN (next leg turns more: not braked in time)
                                    | TRANSIT | STOP (next leg) | STOP (last leg: at rest)
    AVOID --next leg turns, within braking distance of the waypoint--> BRAKE
    BRAKE --at rest at the waypoint--> ALIGN (the next leg)
    TRANSIT --settled at its end--> ALIGN | TRANSIT | STOP (next leg) | HOLD | DONE
    STOP --settled--> HOLD (hand back to the autopilot's Hold) | DONE
    HOLD --autopilot in Hold--> DONE
    AVOID, ALIGN, BRAKE, STOP --link lost--> WAIT

Avoiding legs (ALIGN, AVOID, BRAKE) work in the leg's frame F_L (:mod:`visavoid.core.legs`;
the frame is defined by :meth:`MissionRunner._set_frame`): the avoider's lateral
acceleration (y, z of F_L) is integrated into a velocity reference, the along-track
velocity is the cruise speed (the paper's a_x = 0; ramped up at RAMP_ACCEL_M_S2 from
rest), and both go to NED in :meth:`LegFrame.to_ned`. With the mission's
``return_accel_fraction`` > 0 the along-track speed may also drop, at RAMP_ACCEL_M_S2 and
only while no obstacle is critical, to the speed at which PN's return to the waypoint
needs no more than that fraction of the acceleration limit
(:func:`visavoid.core.guidance.return_speed_m_s`), and rise again once it is within it:
a vehicle that passed an intruder far aside late in the leg has the time to come back.
A leg resumed below the cruise speed after the autopilot's Hold (or a restart) does not
speed up into an obstacle close ahead: its ramp holds while the critical track's command
asks for RAMP_HOLD_DEMAND of the limit or more, and slows while it is at the limit
(:meth:`MissionRunner._along_reference`).
The vehicle faces along the leg: every setpoint carries the leg's heading as its yaw, and
a leg is not flown before the vehicle faces it (ALIGN turns it at the mission's
``yaw_rate``, holding position). A leg that ends in a turn of more than
TURN_CONTINUE_DEG brakes to rest at its waypoint (BRAKE: the along-track reference
decelerates as a :class:`StopProfile`, the avoider's lateral guidance still flies), so
that the next leg starts facing its own direction.
Transit and stop legs fly NED profiles (:mod:`visavoid.companion.profiles`) holding their yaw.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import Enum

import numpy as np

from mavlink_bridge.rotations import R_to_euler
from visavoid.companion.mission import Mission, check_avoid_legs
from visavoid.companion.profiles import StopProfile, TransitProfile, stop_distance_m
from visavoid.companion.setpoints import GuidanceCommand
from visavoid.core.guidance import return_speed_m_s
from visavoid.core.legs import LegFrame, wrap_pi
from visavoid.core.types import OwnShipState

#: the velocity reference is kept within this of the measured velocity (per F_L axis, m/s),
#: so that it cannot wind up while the vehicle lags it
VREF_MAX_DEV_M_S = 3.0
#: end of mission: at the final point within this distance and speed, or after
#: STOP_SETTLE_MAX_S past the end of the deceleration profile
ARRIVE_TOL_M = 0.5
ARRIVE_SPEED_M_S = 0.3
STOP_SETTLE_MAX_S = 15.0
#: gain (1/s) of the profiles' position feedback into the velocity reference
STOP_POS_GAIN_1_S = 0.5
#: consecutive avoiding legs whose directions differ by at most this are flown through at
#: the cruise speed; a larger turn is flown rest to rest (BRAKE, ALIGN)
TURN_CONTINUE_DEG = 5.0
#: a leg resumed after the autopilot's Hold (or a restart) goes on from the vehicle's speed
#: with its yaw this close to the leg's heading; further off it stops to ALIGN first
RESUME_FACING_DEG = 15.0
#: an avoiding leg begins only with the vehicle's yaw this close to the leg's heading
ALIGN_TOL_DEG = 1.0
#: BRAKE's peak deceleration, as a fraction of the mission's acceleration limit
BRAKE_DECEL_FRACTION = 0.5
#: along-track acceleration (m/s², at most the mission's limit) of a leg that begins
#: below the cruise speed. It keeps the nose within about 9 deg of level, so that a
#: forward camera keeps the leg in view while the vehicle speeds up: at the 4 m/s² limit
#: the rotorcraft pitched 22 deg down, and a camera mounted 10 deg down lost a sphere
#: 180 m ahead until the cruise speed was reached (square scenario)
RAMP_ACCEL_M_S2 = 1.5
#: the return's slow-down (return_accel_fraction) goes no lower than this fraction of the
#: cruise speed
RETURN_MIN_SPEED_FRACTION = 0.25
#: the return's slow-down is logged once a leg, when its cap first falls this far (m/s)
#: below the cruise speed (it hovers within a rate step of it on most legs)
RETURN_LOG_M_S = 0.1
#: a ramp that slows for an aiming point out of reach (MissionRunner._along_reference)
#: goes no lower than this fraction of the cruise speed
RAMP_MIN_SPEED_FRACTION = 0.5
#: a resumed leg's ramp holds its speed while the critical track's command asks for this
#: fraction of the acceleration limit or more (MissionRunner._along_reference)
RAMP_HOLD_DEMAND = 0.5
#: ... for a critical track estimated to move no faster than this (m/s); the static
#: obstacle model's tracks do not move at all
RAMP_STATIC_SPEED_M_S = 1.0


class Phase(Enum):
    """Mission phases (module doc). The value is the name logged (complog.PHASES)."""

    WAIT = "wait"  # before OFFBOARD (and after a link loss): stream what we would fly
    ALIGN = "align"  # at an avoiding leg's start: hold position, turn to face the leg
    AVOID = "avoid"  # an avoiding leg: the avoider's guidance at the cruise speed
    BRAKE = "brake"  # an avoiding leg's end before a turn: decelerate to its waypoint
    STOP = "stop"  # a non-avoiding leg (or the mission's end): decelerate and stop
    TRANSIT = "transit"  # a transit leg: rest to rest on a straight line
    HOLD = "hold"  # mission over: handing back to the autopilot's Hold
    DONE = "done"  # finished


#: phases in which the avoider runs (its tracks are predicted every frame)
AVOIDER_PHASES = frozenset({Phase.ALIGN, Phase.AVOID, Phase.BRAKE})
#: phases the vehicle flies under our command; a mode change away from OFFBOARD in one of
#: them is the pilot's or a failsafe's
COMMANDED_PHASES = frozenset({Phase.ALIGN, Phase.AVOID, Phase.BRAKE, Phase.STOP, Phase.TRANSIT})


def rejoin_leg(mission: Mission, position_ned_m: np.ndarray) -> int:
    """The leg a mission already under way resumes at, from the vehicle's position (NED m):
    the leg i >= 1 whose line from waypoint i-1 to waypoint i passes nearest, if that is
    nearer than the first waypoint; else 0. (A restarted companion knows only where the
    vehicle is: the leg it was flying is the one it is on.)"""
    p = np.asarray(position_ned_m, dtype=float)
    wps = [np.asarray(w.position_ned_m, dtype=float) for w in mission.waypoints]
    best, best_d = 0, float(np.linalg.norm(p - wps[0]))
    for i in range(1, len(wps)):
        a, b = wps[i - 1], wps[i]
        ab = b - a
        L2 = float(ab @ ab)
        s = 0.0 if L2 == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
        d = float(np.linalg.norm(p - (a + s * ab)))
        if d < best_d - 1e-6:
            best, best_d = i, d
    return best


def yaw_of(own: OwnShipState) -> float:
    """The vehicle's yaw (rad, clockwise from north) from an own-ship state in NED."""
    return R_to_euler(own.R_LB)[2]


class MissionRunner:
    """The mission's state machine (module doc).

    mission: the :class:`Mission`. emit(kind, text): events for the log.
    on_new_frame(old, new): called when the leg frame changes (old None at the first), so
    that the caller can re-express what it holds in F_L (the avoider's tracks).
    """

    def __init__(
        self,
        mission: Mission,
        emit: Callable[[str, str], None] | None = None,
        on_new_frame: Callable[[LegFrame | None, LegFrame], None] | None = None,
    ) -> None:
        self.m = mission
        self.emit = emit or (lambda kind, text: None)
        self.on_new_frame = on_new_frame or (lambda old, new: None)
        self.leg = 0
        self.phase = Phase.WAIT
        #: the current avoiding leg's frame, or None
        self.frame: LegFrame | None = None
        #: the NED profile flown in ALIGN, STOP, TRANSIT, HOLD (or None)
        self.profile: StopProfile | TransitProfile | None = None
        #: BRAKE's along-track profile, in F_L
        self.brake: StopProfile | None = None
        #: velocity reference on an avoiding leg (F_L, m/s)
        self.v_ref_L: np.ndarray | None = None
        #: along-track speed reference while a leg ramps up from rest (m/s); None at cruise
        self.v_along_ramp: float | None = None
        #: a resumed ramp's episode for a critical track: "hold", "slow" (logged as it
        #: begins) or None; an episode begins at no more than the vehicle's speed
        self.v_along_ramp_episode: str | None = None
        #: the ramp is a resumed leg's (MissionRunner._resume_avoid), not one from rest
        self.v_along_resumed = False
        #: along-track speed the return to the waypoint allows (m/s; return_accel_fraction);
        #: None: the cruise speed
        self.v_along_return: float | None = None
        #: the return's slow-down was logged on this leg
        self._return_logged = False
        #: the yaw sent (rad); None: the autopilot holds its heading
        self.yaw_sp: float | None = None
        self.prev_t: float | None = None
        #: where the mission began (NED, m): the first avoiding leg's start
        self.start_ned_m: np.ndarray | None = None
        #: (leg index, vehicle time s, NED position m) per waypoint reached
        self.waypoint_events: list[tuple[int, float, np.ndarray]] = []
        #: the mission ended as planned
        self.finished = False
        #: the caller must forget the avoider's tracks before its next step (it did not run
        #: for a while: its tracks were not predicted)
        self.avoider_reset = False
        self._engage = False
        #: the next engagement resumes a leg already under way (after an offboard-loss
        #: failsafe, or a restarted companion's rejoin): see :meth:`_engage_leg`
        self._resuming = False

    # ----------------------------------------------------------------- queries
    @property
    def waypoint(self):
        """The current leg's :class:`~visavoid.companion.mission.Waypoint`."""
        return self.m.waypoints[self.leg]

    @property
    def runs_avoider(self) -> bool:
        """The avoider should step on this frame: an avoiding leg's phase, or the wait
        before OFFBOARD on one (an airborne start avoids from the first frame)."""
        if self.frame is None:
            return False
        return self.phase in AVOIDER_PHASES or (self.phase == Phase.WAIT and self.waypoint.avoid)

    def aligned(self, own: OwnShipState) -> bool:
        """The vehicle faces the current leg frame's heading within ALIGN_TOL_DEG."""
        return self._faces(own, ALIGN_TOL_DEG)

    def _faces(self, own: OwnShipState, tol_deg: float) -> bool:
        assert self.frame is not None
        return abs(self.frame.heading_error_rad(yaw_of(own))) <= math.radians(tol_deg)

    # ------------------------------------------------------------------ events
    def begin(self, own: OwnShipState, rejoin: bool = False) -> None:
        """The first own-ship state: the mission starts here. Checks every avoiding leg
        (raises :class:`~visavoid.companion.mission.MissionError`) and defines the first leg's frame
        if it is an avoiding one.

        rejoin: the vehicle is already flying this mission (a restarted companion finds it
        armed, in the air, holding): the mission resumes at :func:`rejoin_leg`'s leg, from
        where the vehicle is, instead of its first (no take-off leg flown again)."""
        start = np.array(own.position_ned_m, dtype=float)
        check_avoid_legs(self.m, start)
        self.start_ned_m = start
        self.yaw_sp = yaw_of(own)
        if rejoin:
            self.leg = rejoin_leg(self.m, start)
            self._resuming = True
            self.emit("rejoin", f"resuming at leg {self.leg} from {start.round(2).tolist()}")
        if self.waypoint.avoid:
            self._set_frame(LegFrame.between(start, self.waypoint.position_ned_m))

    def resume_frame(self, origin_ned_m: np.ndarray) -> None:
        """A rejoined avoiding leg goes on in the frame it was flown in before the restart:
        from ``origin_ned_m`` (3,) NED m (the checkpoint's) to the current waypoint, instead
        of from where the vehicle is. The avoider's guidance then returns to the same line."""
        if self.waypoint.avoid:
            self._set_frame(LegFrame.between(origin_ned_m, self.waypoint.position_ned_m))

    def on_offboard(self) -> None:
        """The vehicle entered OFFBOARD: from WAIT, the current leg's phase begins at the
        next frame (with that frame's own-ship state, so that it does not depend on when
        the heartbeat arrived)."""
        if self.phase == Phase.WAIT:
            self._engage = True

    def _engage_leg(self, t: float, own: OwnShipState | None) -> None:
        """WAIT -> the current leg's phase (on the first frame in OFFBOARD)."""
        self._engage = False
        resuming, self._resuming = self._resuming, False
        wp = self.waypoint
        if wp.avoid and self.frame is not None:
            if own is not None and resuming and self._faces(own, RESUME_FACING_DEG):
                self._resume_avoid(own)
            elif own is not None and not self.aligned(own):
                self._enter_align(t, own)
            else:
                self.phase = Phase.AVOID
        elif wp.transit:
            self.phase = Phase.TRANSIT
            self.profile = None  # the line starts now, where the vehicle is
        else:
            self.phase = Phase.STOP

    def on_link_lost(self) -> None:
        """The link to the vehicle was lost: stop commanding, wait for it again."""
        self.v_ref_L = None
        self._engage = False
        self._resuming = True
        if self.phase in (Phase.AVOID, Phase.STOP, Phase.ALIGN, Phase.BRAKE):
            self.phase = Phase.WAIT

    # ------------------------------------------------------------------ frames
    def update(self, t_s: float, own: OwnShipState | None, step=None) -> GuidanceCommand | None:
        """One camera frame at vehicle time t_s (s): own-ship state (NED) at that time or
        None, the avoider's step (:class:`~visavoid.core.avoider.AvoiderStep`, in the current
        leg frame) or None -> the command to send, or None to send nothing."""
        dt = 0.0 if self.prev_t is None else max(0.0, t_s - self.prev_t)
        self.prev_t = t_s
        if self.phase == Phase.WAIT and self._engage:
            self._engage_leg(t_s, own)
        ph = self.phase
        if ph == Phase.DONE:
            return None
        if ph == Phase.ALIGN:
            return self._align(t_s, own, dt)
        if ph in (Phase.AVOID, Phase.BRAKE) or (ph == Phase.WAIT and self.waypoint.avoid):
            if self.frame is None:
                # no own-ship state yet (the first frame): a zero velocity, which does
                # nothing before OFFBOARD, so a lockstep sim is not kept waiting
                return GuidanceCommand(velocity_ned_m_s=np.zeros(3), accel_ned_m_s2=np.zeros(3))
            return self._avoid(t_s, own, step, dt)
        return self._profile(t_s, own)

    # ------------------------------------------------------------ avoiding legs
    def _set_frame(self, new: LegFrame) -> None:
        old, self.frame = self.frame, new
        self.v_along_return = None
        self._return_logged = False
        if old is not None and self.v_ref_L is not None:
            self.v_ref_L = new.to_leg(old.to_ned(self.v_ref_L))
        self.on_new_frame(old, new)
        self.emit(
            "leg",
            f"leg {self.leg}: frame from {new.origin_ned_m.round(2).tolist()} to "
            f"{new.waypoint_ned_m.round(2).tolist()} m, {new.length_m:.1f} m, heading "
            f"{math.degrees(new.heading_rad):.1f} deg, climb {math.degrees(new.climb_rad):.1f} deg",
        )

    def _along_reference(
        self, dt: float, step=None, u_m_s: float | None = None
    ) -> tuple[float, float]:
        """(along-track velocity reference m/s, along-track acceleration m/s²): the cruise
        speed, or a ramp up to it at RAMP_ACCEL_M_S2 from a lower speed.

        On a resumed leg (:meth:`_resume_avoid`: the autopilot's Hold took out the
        avoidance's lateral velocity, and the leg goes on below the cruise speed with an
        obstacle close ahead) speeding up would shorten the time-to-go that the limited
        lateral acceleration needs. So while the avoider's ``step``
        (:class:`~visavoid.core.avoider.AvoiderStep` or None) has a critical track whose
        command asks for RAMP_HOLD_DEMAND of the acceleration limit or more, the ramp holds,
        and while the command is at the limit it slows at RAMP_ACCEL_M_S2, to no lower than
        RAMP_MIN_SPEED_FRACTION of the cruise speed. Such an episode starts from no more
        than the vehicle's along-track speed ``u_m_s`` (m/s; None: unknown), which still
        lags the reference after the Hold's braking."""
        cruise = self.m.cruise_speed_m_s
        if self.v_along_ramp is None:
            return cruise, 0.0
        a = min(RAMP_ACCEL_M_S2, self.m.avoidance.accel_limit_m_s2)
        demand = self._resumed_demand(step)
        if demand >= RAMP_HOLD_DEMAND:
            floor = RAMP_MIN_SPEED_FRACTION * cruise
            base = self.v_along_ramp
            if self.v_along_ramp_episode is None and u_m_s is not None:
                # the episode starts from the vehicle's speed if it lags below the ramp
                base = min(base, max(u_m_s, floor))
            if step.saturated:
                self.v_along_ramp = max(floor, base - a * dt)
                if self.v_along_ramp_episode != "slow":
                    self.emit(
                        "phase",
                        f"ramp: slowing along the leg from {base:.2f} m/s, the aiming point "
                        "out of the acceleration limit's reach",
                    )
            else:
                self.v_along_ramp = base
            self.v_along_ramp_episode = "slow" if step.saturated else "hold"
            return self.v_along_ramp, (self.v_along_ramp - base) / dt if dt > 0.0 else 0.0
        self.v_along_ramp_episode = None
        self.v_along_ramp = min(cruise, self.v_along_ramp + a * dt)
        if self.v_along_ramp >= cruise:
            self.v_along_ramp = None
            return cruise, 0.0
        return self.v_along_ramp, a

    def _resumed_demand(self, step) -> float:
        """On a resumed leg's ramp, the lateral acceleration the avoider's step asks for
        its critical track (before the limit), as a fraction of the limit; else 0. Also 0
        for a critical track estimated to move faster than RAMP_STATIC_SPEED_M_S: slowing
        buys lateral reach against a static obstacle, but against a crossing intruder it
        only changes where the two meet (the crossing_right scenario under link_outage
        passed its intruder at 50 ft slowed, 71 ft not)."""
        if not self.v_along_resumed or step is None or step.critical_track_id is None:
            return 0.0
        critical = step.track(step.critical_track_id)
        if float(np.linalg.norm(critical.velocity_ned_m_s)) > RAMP_STATIC_SPEED_M_S:
            return 0.0
        a_lat = np.asarray(step.accel_unlimited_ned_m_s2, dtype=float)[1:]
        return float(np.hypot(a_lat[0], a_lat[1])) / self.m.avoidance.accel_limit_m_s2

    def _return_reference(
        self, v_al: float, a_al: float, own_L: OwnShipState | None, step, dt: float
    ) -> tuple[float, float]:
        """The along-track (velocity m/s, acceleration m/s²) reference v_al, a_al capped by
        the return's slow-down (module doc): the cap follows
        :func:`~visavoid.core.guidance.return_speed_m_s` at RAMP_ACCEL_M_S2 while the
        avoider's step has nothing critical, and holds while something is."""
        frac = self.m.avoidance.return_accel_fraction
        vertical = self.m.avoidance.return_within_vertical_limits
        if (frac <= 0.0 and not vertical) or own_L is None:
            return v_al, a_al
        assert self.frame is not None
        cruise = self.m.cruise_speed_m_s
        was = cruise if self.v_along_return is None else self.v_along_return
        cap = was
        if step is not None and step.critical_track_id is None and dt > 0.0:
            want = return_speed_m_s(
                own_L.position_ned_m,
                own_L.velocity_ned_m_s,
                self.frame.waypoint_leg_m,
                frac * self.m.avoidance.accel_limit_m_s2 if frac > 0.0 else math.inf,
                cruise,
                RETURN_MIN_SPEED_FRACTION * cruise,
                (self.m.climb_rate_max_m_s, self.m.descent_rate_max_m_s) if vertical else None,
            )
            rate = min(RAMP_ACCEL_M_S2, self.m.avoidance.accel_limit_m_s2)
            cap = min(max(want, was - rate * dt), was + rate * dt)
        if cap >= cruise:
            self.v_along_return = None
            return v_al, a_al
        if not self._return_logged and cap < cruise - RETURN_LOG_M_S:
            self._return_logged = True
            self.emit("phase", f"return: slowing along the leg to {cap:.2f} m/s for the waypoint")
        self.v_along_return = cap
        if cap >= v_al:
            return v_al, a_al
        return cap, (cap - was) / dt if dt > 0.0 else 0.0

    def _avoid(self, t: float, own: OwnShipState | None, step, dt: float) -> GuidanceCommand:
        frame = self.frame
        assert frame is not None
        if self.v_ref_L is None:
            self.v_ref_L = np.array([self.m.cruise_speed_m_s, 0.0, 0.0])
        own_L = frame.own_to_leg(own) if own is not None else None
        if self.phase == Phase.BRAKE and own_L is not None:
            v_al, a_al = self._brake_reference(t, own_L)
        else:
            u = None if own_L is None else float(own_L.velocity_ned_m_s[0])
            v_al, a_al = self._along_reference(dt, step, u)
            if self.phase == Phase.AVOID:
                v_al, a_al = self._return_reference(v_al, a_al, own_L, step, dt)
        a_L = np.zeros(3)
        if step is not None and own_L is not None:
            a_L = np.asarray(step.accel_cmd_ned_m_s2, dtype=float).copy()
            a_L[0] = 0.0  # the paper's a_x = 0: along the leg the speed is ours to set
            v = self.v_ref_L + a_L * dt
            v[0] = v_al
            dev = v - own_L.velocity_ned_m_s
            dev = np.clip(dev, -VREF_MAX_DEV_M_S, VREF_MAX_DEV_M_S)
            self.v_ref_L = own_L.velocity_ned_m_s + dev
        self.v_ref_L[0] = v_al
        a_L[0] = a_al
        v_ned = frame.to_ned(self.v_ref_L)
        # the autopilot flies no faster vertically than its limits: a reference beyond them
        # only winds up (and the feed-forward with it)
        vz = min(max(float(v_ned[2]), -self.m.climb_rate_max_m_s), self.m.descent_rate_max_m_s)
        if vz != float(v_ned[2]):
            v_ned[2] = vz
            self.v_ref_L = frame.to_leg(v_ned)
            self.v_ref_L[0] = v_al
        cmd = GuidanceCommand(
            velocity_ned_m_s=v_ned,
            accel_ned_m_s2=frame.to_ned(a_L),
            yaw_rad=frame.heading_rad,
        )
        self.yaw_sp = frame.heading_rad
        if own is None or own_L is None:
            return cmd
        if self.phase == Phase.BRAKE:
            assert self.brake is not None
            if t >= self.brake.t0_s + self.brake.duration_s:
                self._waypoint_reached(t, own)
        elif float(own_L.position_ned_m[0]) >= frame.length_m:
            self._waypoint_reached(t, own)
        elif self.phase == Phase.AVOID and self._brake_due(own_L, v_al):
            self._begin_brake(t, own_L)
        return cmd

    def _next_turn_rad(self) -> float | None:
        """Angle (rad) between this avoiding leg and the next one, or None if the next leg
        is not an avoiding leg (or there is none)."""
        if self.leg + 1 >= len(self.m.waypoints) or not self.m.waypoints[self.leg + 1].avoid:
            return None
        assert self.frame is not None
        nxt = self.m.waypoints[self.leg + 1].position_ned_m - self.waypoint.position_ned_m
        cos = float(self.frame.R_NL[:, 0] @ nxt) / max(float(np.linalg.norm(nxt)), 1e-9)
        return math.acos(max(-1.0, min(1.0, cos)))

    def _brake_due(self, own_L: OwnShipState, v_al: float) -> bool:
        turn = self._next_turn_rad()
        if turn is None or turn <= math.radians(TURN_CONTINUE_DEG):
            return False
        assert self.frame is not None
        left = self.frame.length_m - float(own_L.position_ned_m[0])
        decel = BRAKE_DECEL_FRACTION * self.m.avoidance.accel_limit_m_s2
        return left <= stop_distance_m(v_al, decel)

    def _begin_brake(self, t: float, own_L: OwnShipState) -> None:
        assert self.frame is not None
        x0 = float(own_L.position_ned_m[0])
        self.brake = StopProfile(
            np.array([x0, 0.0, 0.0]),
            self.frame.waypoint_leg_m,
            t,
            max(float(own_L.velocity_ned_m_s[0]), 0.0),
        )
        self.v_along_ramp = None
        self.phase = Phase.BRAKE
        self.emit(
            "phase",
            f"brake: stop at waypoint {self.leg} in {self.frame.length_m - x0:.1f} m, "
            "the next leg turns",
        )

    def _brake_reference(self, t: float, own_L: OwnShipState) -> tuple[float, float]:
        """BRAKE's (along-track velocity m/s, acceleration m/s²): the stop profile with a
        soft feedback on its along-track position."""
        assert self.brake is not None
        pos, vel, acc = self.brake.at(t)
        x = float(own_L.position_ned_m[0])
        return float(vel[0]) + STOP_POS_GAIN_1_S * (float(pos[0]) - x), float(acc[0])

    def _waypoint_reached(self, t: float, own: OwnShipState) -> None:
        frame = self.frame
        assert frame is not None
        own_L = frame.point_to_leg(own.position_ned_m)
        self.waypoint_events.append((self.leg, t, own.position_ned_m.copy()))
        self.emit(
            "waypoint",
            f"leg {self.leg} reached at along-track {float(own_L[0]):.2f} m of "
            f"{frame.length_m:.2f} m, cross-track miss {float(np.hypot(own_L[1], own_L[2])):.2f} m",
        )
        turn = self._next_turn_rad()
        reached = self.waypoint.position_ned_m
        self.leg += 1
        self.brake = None
        if self.leg >= len(self.m.waypoints):
            self.leg = len(self.m.waypoints) - 1
            self._begin_stop(own, t, at_current=True)
        elif self.waypoint.transit:
            self._begin_transit(own, t)
        elif not self.waypoint.avoid:
            self._begin_stop(own, t)
        elif turn is not None and turn <= math.radians(TURN_CONTINUE_DEG):
            # on along the route at the cruise speed: the next leg from this waypoint
            self._set_frame(LegFrame.between(reached, self.waypoint.position_ned_m))
            self.phase = Phase.AVOID
        else:
            self._enter_align(t, own)

    def _enter_align(self, t: float, own: OwnShipState) -> None:
        """Begin the current avoiding leg: hold where the vehicle is (its velocity faded
        out), turning to face the leg; the leg's frame starts here."""
        p = np.array(own.position_ned_m, dtype=float)
        self.profile = TransitProfile(
            p,
            p.copy(),
            t,
            self.m.transit_speed_m_s,
            self.m.transit_climb_rate_m_s,
            self.m.transit_descent_rate_m_s,
            v0_m_s=np.array(own.velocity_ned_m_s, dtype=float),
        )
        self.phase = Phase.ALIGN
        self.v_ref_L = None
        self._set_frame(LegFrame.between(p, self.waypoint.position_ned_m))
        self.yaw_sp = yaw_of(own)
        if self._align_done(own):
            self._begin_avoid(own)
        else:
            self.emit(
                "phase",
                f"align: turn to heading {math.degrees(self.frame.heading_rad):.1f} deg "  # type: ignore[union-attr]
                f"from {math.degrees(self.yaw_sp):.1f} deg",
            )

    def _align_done(self, own: OwnShipState) -> bool:
        """At rest, facing the leg, and the yaw setpoint's turn finished."""
        assert self.frame is not None and self.yaw_sp is not None
        at_rest = float(np.linalg.norm(own.velocity_ned_m_s)) < ARRIVE_SPEED_M_S
        tol = math.radians(ALIGN_TOL_DEG)
        turned = abs(wrap_pi(self.frame.heading_rad - self.yaw_sp)) <= tol
        return at_rest and turned and self.aligned(own)

    def _align(self, t: float, own: OwnShipState | None, dt: float) -> GuidanceCommand | None:
        frame, prof = self.frame, self.profile
        assert frame is not None and prof is not None and self.yaw_sp is not None
        # the yaw setpoint turns towards the heading at the mission's rate, so the
        # autopilot never needs more than its own limit (PX4's MPC_YAWRAUTO_MAX)
        err = wrap_pi(frame.heading_rad - self.yaw_sp)
        step = max(-self.m.yaw_rate_rad_s * dt, min(self.m.yaw_rate_rad_s * dt, err))
        self.yaw_sp = wrap_pi(self.yaw_sp + step)
        if abs(wrap_pi(frame.heading_rad - self.yaw_sp)) < 1e-9:
            self.yaw_sp = frame.heading_rad
        pos, vel, acc = prof.at(t)
        if own is not None and isinstance(prof, TransitProfile) and t < prof.t0_s + prof.fade_s:
            # while the velocity the vehicle came with fades out: velocity + feed-forward
            # with a soft position feedback; then a position hold
            vel = vel + STOP_POS_GAIN_1_S * (pos - own.position_ned_m)
            pos = None
        cmd = GuidanceCommand(pos, vel, acc, self.yaw_sp)
        if own is not None and self._align_done(own):
            self._begin_avoid(own)
        return cmd

    def _begin_avoid(self, own: OwnShipState) -> None:
        """ALIGN is done: the leg starts here, from where the vehicle is, ramping up to the
        cruise speed from its along-track speed."""
        self._set_frame(LegFrame.between(own.position_ned_m, self.waypoint.position_ned_m))
        self._fly_leg_from(own)
        heading_deg = math.degrees(self.frame.heading_rad)  # type: ignore[union-attr]
        self.emit("phase", f"avoid: leg {self.leg}, facing {heading_deg:.1f} deg")

    def _resume_avoid(self, own: OwnShipState) -> None:
        """Re-engaged on an avoiding leg under way, the vehicle still facing it within
        RESUME_FACING_DEG: the leg goes on in its frame from the along-track speed the
        vehicle kept through the autopilot's Hold (ramping back up to the cruise speed, but
        not into an aiming point out of reach: :meth:`_along_reference`). Stopping to ALIGN
        and starting again from rest cost a 2 s offboard outage some 15 s of flight; within
        5 deg only (TURN_CONTINUE_DEG), the Hold's yaw swing (up to 6.4 deg in the
        acceptance set) stopped two flights in 180 to align, and they ended at the
        scenario's 50 s limit.

        The velocity reference starts from the vehicle's velocity, across the leg too: a
        re-engagement in the middle of a manoeuvre keeps the sideways speed the vehicle
        still has from it. Started at zero across the leg (as a leg begun from ALIGN is),
        the reference braked that speed, and the avoider's acceleration had to build it up
        again: layout 349 of the acceptance set, re-engaged 1.6 s before its sphere, passed
        it at 99.4 ft against 108 ft without the outage.
        """
        v_L = self._fly_leg_from(own)
        self.v_ref_L = v_L
        self.v_along_resumed = self.v_along_ramp is not None
        self.emit("phase", f"avoid: leg {self.leg} resumed at {v_L[0]:.1f} m/s along it")

    def _fly_leg_from(self, own: OwnShipState) -> np.ndarray:
        """AVOID in the current frame from the vehicle's along-track speed, ramping up to
        the cruise speed; the yaw setpoint is the leg's heading. Returns the vehicle's
        velocity in F_L, (3,) m/s (its x the along-track speed)."""
        assert self.frame is not None
        self.profile = None
        self.phase = Phase.AVOID
        self.v_ref_L = None
        v_L = self.frame.to_leg(own.velocity_ned_m_s)
        u = float(v_L[0])
        self.v_along_ramp = max(0.0, u) if u < self.m.cruise_speed_m_s else None
        self.v_along_resumed = False
        self.v_along_ramp_episode = None
        self.yaw_sp = self.frame.heading_rad
        return v_L

    # ------------------------------------------------------ transit and stop legs
    def _profile(self, t: float, own: OwnShipState | None) -> GuidanceCommand | None:
        """WAIT (on a non-avoiding leg), STOP, TRANSIT, HOLD: fly the NED profile."""
        wp = self.waypoint
        if self.profile is None and own is None and self.phase == Phase.WAIT:
            return GuidanceCommand(velocity_ned_m_s=np.zeros(3), accel_ned_m_s2=np.zeros(3))
        if self.profile is None and own is None:
            return None
        if self.profile is None and wp.transit:
            # before OFFBOARD: hold where the vehicle is; the line starts with it
            self._begin_transit(own, t, hold=self.phase == Phase.WAIT)
        elif self.profile is None:
            self._begin_stop(own, t)
        prof = self.profile
        assert prof is not None
        pos, vel, acc = prof.at(t)
        if own is not None and t < prof.t0_s + prof.duration_s:
            # along the profile: velocity + feed-forward with a soft position feedback of
            # our own; a position setpoint now would meet the vehicle the processing
            # latency further on and brake it with a jolt
            vel = vel + STOP_POS_GAIN_1_S * (pos - own.position_ned_m)
            pos = None
        cmd = GuidanceCommand(pos, vel, acc, self.yaw_sp)
        if own is not None and self.phase in (Phase.STOP, Phase.TRANSIT):
            self._check_arrival(own, t)
        return cmd

    def _begin_transit(self, own: OwnShipState, t: float, hold: bool = False) -> None:
        """Start the current (transit) leg's straight line from the vehicle's position,
        fading out the velocity it has; ``hold``: a zero-length line (hold here)."""
        end = own.position_ned_m.copy() if hold else self.waypoint.position_ned_m
        self.profile = TransitProfile(
            own.position_ned_m.copy(),
            np.array(end, dtype=float),
            t,
            self.m.transit_speed_m_s,
            self.m.transit_climb_rate_m_s,
            self.m.transit_descent_rate_m_s,
            v0_m_s=np.zeros(3) if hold else own.velocity_ned_m_s.copy(),
        )
        if self.yaw_sp is None:
            self.yaw_sp = yaw_of(own)
        if not hold:
            self.phase = Phase.TRANSIT
            self.emit(
                "phase",
                f"transit to {end.round(2).tolist()} in {self.profile.duration_s:.1f} s",
            )

    def _begin_stop(self, own: OwnShipState, t: float, at_current: bool = False) -> None:
        end = own.position_ned_m.copy() if at_current else self.waypoint.position_ned_m
        d = end - own.position_ned_m
        L = float(np.linalg.norm(d))
        speed = float(own.velocity_ned_m_s @ d / L) if L > 1e-3 else 0.0
        v_perp = own.velocity_ned_m_s - (speed * d / L if L > 1e-3 else 0.0)
        self.profile = StopProfile(
            own.position_ned_m.copy(), end.copy(), t, max(speed, 0.0), np.array(v_perp)
        )
        if self.yaw_sp is None:
            self.yaw_sp = yaw_of(own)
        self.phase = Phase.STOP
        self.emit("phase", f"stop at {end.round(2).tolist()} in {L:.1f} m")

    def _check_arrival(self, own: OwnShipState, t: float) -> None:
        prof = self.profile
        assert prof is not None
        err = float(np.linalg.norm(own.position_ned_m - prof.end_ned_m))
        speed = float(np.linalg.norm(own.velocity_ned_m_s))
        settled = err < ARRIVE_TOL_M and speed < ARRIVE_SPEED_M_S
        timeout = t > prof.t0_s + prof.duration_s + STOP_SETTLE_MAX_S
        if t >= prof.t0_s + prof.duration_s and (settled or timeout):
            self.emit("arrived", f"final error {err:.2f} m, speed {speed:.2f} m/s")
            if self.phase == Phase.TRANSIT and self.leg + 1 < len(self.m.waypoints):
                self._next_leg_after_transit(own, t)
                return
            if self.m.hold_at_end:
                self.phase = Phase.HOLD
            else:
                self.phase = Phase.DONE
                self.finished = True

    def _next_leg_after_transit(self, own: OwnShipState, t: float) -> None:
        """A transit leg settled at its waypoint: begin the next leg from rest."""
        self.waypoint_events.append((self.leg, t, own.position_ned_m.copy()))
        self.leg += 1
        self.profile = None
        wp = self.waypoint
        if wp.avoid:
            self.avoider_reset = True  # it did not run during the transit
            self._enter_align(t, own)
        elif wp.transit:
            self._begin_transit(own, t)
        else:
            self._begin_stop(own, t)

    def on_hold(self) -> None:
        """The autopilot is in Hold: in HOLD, the mission is done."""
        if self.phase == Phase.HOLD:
            self.phase = Phase.DONE
            self.finished = True


__all__ = [
    "AVOIDER_PHASES",
    "COMMANDED_PHASES",
    "MissionRunner",
    "Phase",
    "yaw_of",
]
