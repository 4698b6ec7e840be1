"""The shim's offboard server: setpoint streams from a companion computer.

Owns SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET (in), and the setpoint
flown (:attr:`OffboardServer.flown_sp`, which :mod:`sim.autopilot.telemetry` reports
as POSITION_TARGET_LOCAL_NED). The mode switch into OFFBOARD and the loss action are
:mod:`sim.autopilot.modes`'; this module supplies the proof of life they read
(:meth:`OffboardServer.signal_fresh`).

* Setpoints: validated by :func:`mavlink_bridge.messages.decode_setpoint`; each axis
  is flown by itself as PX4 does (velocity north/east with a position down, say).
  Rejected ones (NaN/inf/absurd fields, FORCE, unsupported frame, bad type_mask) are
  never flown, are not proof of life, and raise a (rate-limited) STATUSTEXT; ones for
  another system/component are silently ignored (counted), as PX4 does. BODY_NED
  setpoints are rotated by the current heading (position = offset from the current
  position) into F_L.
* Attitude offboard (:mod:`sim.autopilot.attitude`): SET_ATTITUDE_TARGET (attitude +
  thrust, or body rates + thrust) is a setpoint like SET_POSITION_TARGET_LOCAL_NED
  (proof of life, target check); the newest setpoint message decides what OFFBOARD
  flies, as in PX4.
* Latency: a setpoint takes effect at sim time ``min(stamp, now) + latency_s`` (never
  before it arrived): ``stamp`` is its time_boot_ms on the vehicle clock; stamps from
  a client on another clock (later than now) are taken as "now". The pipelined
  lockstep (:mod:`sim.flights.serve`) handles setpoints after the sim has run ahead of
  the frame they answer; it sets ``stamp_ceiling_s`` to that frame's capture time,
  which then replaces "now" in the clamp, so the effect time is the one strict
  lockstep gives (the frame's time + latency_s), not the arrival time.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, SetpointRejected, decode_setpoint
from mavlink_bridge.units import MS_PER_S
from sim.autopilot.attitude import (
    AttitudeRejected,
    decode_attitude_target,
    heading_rad,
    integrate_rates,
    thrust_setpoint,
)
from sim.vehicle.base import NAN3, Setpoint, SetpointError

if TYPE_CHECKING:
    from sim.autopilot.shim import AutopilotShim


class OffboardServer:
    """The setpoint stream of one :class:`~sim.autopilot.shim.AutopilotShim`."""

    def __init__(self, ap: AutopilotShim):
        self.ap = ap
        self.last_sp_rx_s = -math.inf  # sim time of the newest valid setpoint
        self.last_sp_stamp_ms = -1  # its time_boot_ms (lockstep reads this)
        self.latest_sp: Setpoint | None = None  # newest valid setpoint received
        self.latest_due_sp: Setpoint | None = None  # newest whose effect time has come
        self._pending: list[tuple[float, Setpoint]] = []
        #: set by the pipelined lockstep while it handles a frame's answer: stamps are
        #: clamped to this (the frame's capture time, s) instead of to now
        self.stamp_ceiling_s: float | None = None
        #: the setpoint the vehicle flies (None: none from offboard or a flight task)
        self.flown_sp: Setpoint | None = None
        # attitude offboard: body-rate control's thrust, rates and integrated attitude
        self.att_rates: tuple[float, float, float] | None = None
        self._att_thrust = 0.0
        self.att_q: tuple[float, float, float, float] | None = None
        self._att_t = 0.0

    def signal_fresh(self) -> bool:
        """The newest valid setpoint is younger than COM_OF_LOSS_T (sim time)."""
        return self.ap.now_s - self.last_sp_rx_s <= self.ap.params["COM_OF_LOSS_T"]

    def on_enter(self) -> None:
        """OFFBOARD entered: fly the newest due setpoint now."""
        self.before_step()  # promote anything due now
        self.att_q = None  # body-rate control integrates from the attitude of now
        if self.att_rates is not None:
            self.rates_step()
        elif self.latest_due_sp is not None:
            self.apply(self.latest_due_sp)

    def apply(self, sp: Setpoint) -> None:
        """Give ``sp`` to the vehicle (a vehicle's refusal is counted and reported)."""
        ap = self.ap
        try:
            ap.vehicle.set_setpoint(sp)
        except SetpointError as e:
            ap.counters.setpoints_vehicle_rejected += 1
            ap.statustext(px4.MAV_SEVERITY_WARNING, f"Setpoint rejected: {e}", throttle=True)
            return
        self.flown_sp = sp
        ap.counters.setpoints_applied += 1

    def before_step(self) -> None:
        """Apply setpoints whose effect time has come (OFFBOARD only)."""
        if not self._pending:
            return
        now = self.ap.now_s
        due = [sp for t, sp in self._pending if t <= now + 1e-9]
        if not due:
            return
        self._pending = [(t, sp) for t, sp in self._pending if t > now + 1e-9]
        self.latest_due_sp = due[-1]
        if self.ap.modes.mode == px4.OFFBOARD:
            self.apply(due[-1])

    def _for_us(self, msg) -> bool:
        cfg = self.ap.cfg
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (
            0,
            cfg.component_id,
        ):
            self.ap.counters.setpoints_wrong_target += 1
            return False
        return True

    def reject(self, reason: str) -> None:
        """Count and report a setpoint that will not be flown."""
        c = self.ap.counters
        c.setpoints_rejected += 1
        key = reason.split(":")[0].split(" ")[0]
        c.reject_reasons[key] = c.reject_reasons.get(key, 0) + 1
        self.ap.statustext(px4.MAV_SEVERITY_WARNING, f"Offboard setpoint ignored: {reason}", True)

    def on_setpoint(self, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED."""
        ap = self.ap
        if not self._for_us(msg):
            return
        try:
            pt = decode_setpoint(msg, ap.cfg.system_id, ap.cfg.component_id)
        except SetpointRejected as e:
            self.reject(e.reason)
            return
        sp = self._to_local(pt)
        self.att_rates = None  # the newest setpoint message decides what is flown
        ap.counters.setpoints_accepted += 1
        now = ap.now_s
        self.last_sp_rx_s = now
        self.last_sp_stamp_ms = max(self.last_sp_stamp_ms, pt.time_boot_ms)
        self.latest_sp = sp
        ceiling = now
        if self.stamp_ceiling_s is not None:
            ceiling = min(ceiling, self.stamp_ceiling_s)
        stamp_s = min(pt.time_boot_ms / MS_PER_S, ceiling)
        t_eff = max(now, stamp_s + ap.cfg.latency_s)
        if t_eff <= now + 1e-9 and not self._pending:
            # no latency to model: takes effect now (telemetry right after shows it)
            self.latest_due_sp = sp
            if ap.modes.mode == px4.OFFBOARD:
                self.apply(sp)
            return
        self._pending.append((t_eff, sp))
        if len(self._pending) > 1000:  # a flood cannot grow memory without bound
            del self._pending[:-1000]

    def _to_local(self, pt: PositionTarget) -> Setpoint:
        pos, vel, acc, yaw = pt.position_m, pt.velocity_m_s, pt.accel_m_s2, pt.yaw_rad
        if pt.frame == px4.MAV_FRAME_BODY_NED:
            truth = self.ap._truth
            psi = heading_rad(truth.q_LB)
            c, s = math.cos(psi), math.sin(psi)

            def rot(v):
                return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

            p0 = truth.position_ned_m
            pos = None if pos is None else tuple(p0[i] + rot(pos)[i] for i in range(3))
            vel = None if vel is None else rot(vel)
            acc = None if acc is None else rot(acc)
            if yaw is not None:
                yaw = math.remainder(yaw + psi, 2 * math.pi)
        return Setpoint(
            position_ned_m=NAN3 if pos is None else tuple(pos),  # type: ignore[arg-type]
            velocity_ned_m_s=NAN3 if vel is None else tuple(vel),  # type: ignore[arg-type]
            accel_ned_m_s2=NAN3 if acc is None else tuple(acc),  # type: ignore[arg-type]
            yaw_rad=math.nan if yaw is None else yaw,
            yaw_rate_rad_s=math.nan if pt.yaw_rate_rad_s is None else pt.yaw_rate_rad_s,
        )

    # ---- attitude offboard (SET_ATTITUDE_TARGET) -----------------------------------
    def on_attitude(self, msg) -> None:
        """An attitude / body-rate setpoint (see :mod:`sim.autopilot.attitude`): validated,
        proof of life, flown at once in OFFBOARD (no modelled latency)."""
        ap = self.ap
        if not self._for_us(msg):
            return
        try:
            at = decode_attitude_target(msg)
        except AttitudeRejected as e:
            self.reject(e.reason)
            return
        ap.counters.setpoints_accepted += 1
        self.last_sp_rx_s = ap.now_s
        self.last_sp_stamp_ms = max(self.last_sp_stamp_ms, at.time_boot_ms)
        self._pending.clear()  # the newest setpoint message decides what is flown
        self._att_thrust = at.thrust
        if at.q_LB is not None:
            self.att_rates = None
            sp = thrust_setpoint(at.q_LB, at.thrust)
            self.latest_sp = self.latest_due_sp = sp
            if ap.modes.mode == px4.OFFBOARD:
                self.apply(sp)
            return
        if self.att_rates is None:
            self.att_q = None
        self.att_rates = at.rates_frd_rad_s
        if ap.modes.mode == px4.OFFBOARD:
            self.rates_step()

    def rates_step(self) -> None:
        """Body-rate control: advance the attitude target by the commanded rates since
        the last step (from the vehicle's attitude when it starts) and fly it."""
        assert self.att_rates is not None
        now = self.ap.now_s
        if self.att_q is None:
            self.att_q = tuple(float(x) for x in self.ap._truth.q_LB)  # type: ignore[assignment]
            self._att_t = now
        dt = max(0.0, now - self._att_t)
        self._att_t = now
        self.att_q = integrate_rates(self.att_q, self.att_rates, dt)
        sp = thrust_setpoint(self.att_q, self._att_thrust)
        self.latest_sp = self.latest_due_sp = sp
        self.apply(sp)
