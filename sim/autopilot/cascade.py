"""The autopilot shim's inner loops, shaped like PX4's multicopter cascade.

Two layers, shared by both vehicle models:

* :class:`Cascade` - setpoint validation, the flight modes the shim needs
  (``setpoint`` / ``hold`` / ``takeoff`` / ``land`` / ``idle``) and the PX4
  outer loops: position P -> velocity (+ feed-forward), velocity PI -> acceleration
  (+ feed-forward), with velocity, acceleration and tilt limits. Output: an
  acceleration command in F_L (NED, m/s^2, gravity excluded) and a yaw target.
  Like PX4, each axis is used only where its reference is finite: an
  acceleration-only setpoint has no velocity loop (drag is then removed only by
  the rotorcraft's model feed-forward), a velocity + acceleration setpoint
  closes the velocity loop around the feed-forward, against an acceleration
  reference model (:class:`ControlLimits`) so that the loop does not fight the
  vehicle's expected lag.
* :class:`AttitudeController` (JSBSim rotorcraft only) - acceleration command ->
  thrust vector -> attitude (PX4's ``bodyzToAttitude``) -> body-rate command
  -> rate loop -> normalised rotor controls (collective, cyclics, pedal).

All 3-vectors here are plain float tuples: at this size ``math`` beats numpy
by an order of magnitude, and the controller runs every physics step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_bridge.messages import SetpointRejected, axis_combinations
from mavlink_bridge.units import G_M_S2
from sim.vehicle.base import Setpoint, SetpointError

Vec3 = tuple[float, float, float]
NAN = math.nan


@dataclass(frozen=True)
class SetpointRanges:
    """The range in which a setpoint component is meaningful at all.

    Setpoints outside these ranges are rejected (SetpointError, previous kept);
    inside them, what the vehicle cannot fly is clipped by :class:`ControlLimits`.
    position_m: |component| of position in F_L; velocity_m_s / accel_m_s2:
    |component|; yaw_rad: |yaw|; yaw_rate_rad_s: |yaw rate|.
    """

    position_m: float = 100_000.0
    velocity_m_s: float = 100.0
    accel_m_s2: float = 100.0
    yaw_rad: float = 2.0 * math.pi
    yaw_rate_rad_s: float = 10.0


@dataclass(frozen=True)
class ControlLimits:
    """Limits and gains of the outer loops; names follow PX4's parameters.

    tilt_max_rad (MPC_TILTMAX_AIR, 45 deg): largest thrust-vector tilt.
    vel_xy_max_m_s (MPC_XY_VEL_MAX 12, raised to 20 m/s: the GTMax cruises at 50 ft/s),
    vel_up_max_m_s / vel_down_max_m_s
    (MPC_Z_VEL_MAX_UP / _DN; raised to 4 / 3 m/s for the GTMax-class vehicle so a
    3 ft/s^2 vertical manoeuvre of 3 s is not clipped).
    acc_xy_max_m_s2, acc_up_max_m_s2, acc_down_max_m_s2: acceleration command limits.
    pos_xy_p, pos_z_p (MPC_XY_P 0.95, MPC_Z_P 1.0), 1/s.
    vel_xy_p, vel_xy_i, vel_z_p, vel_z_i (MPC_XY_VEL_P_ACC 1.8, _I_ACC 0.4,
    MPC_Z_VEL_P_ACC 4.0, _I_ACC 2.0), 1/s and 1/s^2.
    vel_i_max_m_s2: integrator clamp per axis.
    takeoff_speed_m_s (MPC_TKO_SPEED 1.5, raised to 2.5) reached over
    takeoff_ramp_s (MPC_TKO_RAMP_T 3 s), land_speed_m_s
    (MPC_LAND_SPEED 0.7), land_fast_speed_m_s above land_alt1_m (MPC_LAND_ALT1 10).
    yaw_rate_max_rad_s (MPC_YAWRAUTO_MAX 45 deg/s), yaw_p (MC_YAW_P 2.8).
    accel_ref_tau_xy_s, accel_ref_tau_z_s, accel_ref_zeta: the acceleration
    reference model (not in PX4; the paper's GTMax controller has one): a_model =
    the feed-forward a_ff through a second-order lag of damping accel_ref_zeta and
    area delay tau (omega = 2 zeta / tau; zeta = 0 selects a first-order lag of
    time constant tau). With velocity + acceleration feed-forward the velocity
    error is taken against v_sp - integral(a_ff - a_model), the velocity the
    vehicle has if its acceleration answers like the model, so the velocity loop
    does not fight the vehicle's own, expected lag and the step does not
    overshoot. When a_ff stops, the correction returns to zero. Not applied where
    a position setpoint is given (position + velocity + acceleration is tracked
    in position, as PX4 does); tau = 0 disables it (plain PX4). Defaults 0.27 s /
    0.1 s, zeta 0.7: the JSBSim rotorcraft's measured acceleration responses
    (lateral: attitude loop; vertical: collective and inflow lags).
    """

    tilt_max_rad: float = math.radians(45.0)
    vel_xy_max_m_s: float = 20.0
    vel_up_max_m_s: float = 4.0
    vel_down_max_m_s: float = 3.0
    acc_xy_max_m_s2: float = 12.0
    acc_up_max_m_s2: float = 5.0
    acc_down_max_m_s2: float = 5.0
    pos_xy_p: float = 0.95
    pos_z_p: float = 1.0
    vel_xy_p: float = 1.8
    vel_xy_i: float = 0.4
    vel_z_p: float = 4.0
    vel_z_i: float = 2.0
    vel_i_max_m_s2: float = 3.0
    takeoff_speed_m_s: float = 2.5
    takeoff_ramp_s: float = 3.0
    land_speed_m_s: float = 0.7
    land_fast_speed_m_s: float = 2.0
    land_alt1_m: float = 10.0
    yaw_rate_max_rad_s: float = math.radians(45.0)
    yaw_p: float = 2.8
    accel_ref_tau_xy_s: float = 0.27
    accel_ref_tau_z_s: float = 0.1
    accel_ref_zeta: float = 0.7


def _check_group(v: tuple[float, float, float], name: str, bound: float) -> tuple | None:
    """A part's three components (NaN = unused axis), or None if all are unused."""
    try:
        vals = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise SetpointError(f"setpoint {name}: not three numbers: {v!r}") from None
    if len(vals) != 3:
        raise SetpointError(f"setpoint {name}: needs 3 components, got {len(vals)}")
    if all(math.isnan(x) for x in vals):
        return None
    for x in vals:
        if math.isinf(x):
            raise SetpointError(f"setpoint {name}: infinite component: {vals}")
        if abs(x) > bound:
            raise SetpointError(f"setpoint {name}: component {x} outside +-{bound}")
    return vals


def validate_setpoint(sp: Setpoint, ranges: SetpointRanges = SetpointRanges()) -> str:
    """Check ``sp`` against PX4's accepted combinations, per axis as PX4's position
    controller takes them (:func:`mavlink_bridge.messages.axis_combinations`: one rule
    set for the wire and the vehicle), and ``ranges``.

    Returns the combination's name, e.g. ``"velocity+acceleration"``, or per axis,
    e.g. ``"north/east velocity, down position"``; raises SetpointError naming the
    offending field or axis otherwise. Pure: changes nothing.
    """
    if not isinstance(sp, Setpoint):
        raise SetpointError(f"not a Setpoint: {type(sp).__name__}")
    parts = (
        _check_group(sp.position_ned_m, "position_ned_m", ranges.position_m),
        _check_group(sp.velocity_ned_m_s, "velocity_ned_m_s", ranges.velocity_m_s),
        _check_group(sp.accel_ned_m_s2, "accel_ned_m_s2", ranges.accel_m_s2),
    )
    try:
        xy, _, z = axis_combinations(*parts)
    except SetpointRejected as e:
        raise SetpointError(f"setpoint combination not accepted (PX4 offboard): {e}") from None
    combo = xy if xy == z else f"north/east {xy}, down {z}"
    for name, x, bound in (
        ("yaw_rad", sp.yaw_rad, ranges.yaw_rad),
        ("yaw_rate_rad_s", sp.yaw_rate_rad_s, ranges.yaw_rate_rad_s),
    ):
        try:
            x = float(x)
        except (TypeError, ValueError):
            raise SetpointError(f"setpoint {name}: not a number: {x!r}") from None
        if math.isinf(x) or (not math.isnan(x) and abs(x) > bound):
            raise SetpointError(f"setpoint {name}: {x} outside +-{bound}")
    return combo


def wrap_pi(a: float) -> float:
    """Angle (rad) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def limit_tilt(acc: Vec3, tilt_max_rad: float) -> Vec3:
    """Limit the thrust vector's tilt, keeping the vertical part (PX4 priority).

    acc: (3,) acceleration command in F_L (NED, m/s^2, gravity excluded). The
    specific thrust is t = acc - g_down; its horizontal part is scaled down so that
    atan(|t_xy| / -t_z) <= tilt_max_rad. Returns the limited acceleration.
    """
    ax, ay, az = acc
    up = G_M_S2 - az  # upward specific thrust needed, m/s^2
    if up < 0.1 * G_M_S2:  # never ask for less than 10 % of hover thrust upwards
        up = 0.1 * G_M_S2
        az = G_M_S2 - up
    h = math.hypot(ax, ay)
    hmax = up * math.tan(tilt_max_rad)
    if h > hmax:
        s = hmax / h
        ax, ay = ax * s, ay * s
    return (ax, ay, az)


class Cascade:
    """PX4-shaped outer loops plus the shim's flight modes (one per vehicle).

    Modes: ``idle`` (no thrust demanded; on the ground or disarmed),
    ``setpoint`` (fly the last accepted :class:`Setpoint`), ``hold`` (position
    hold at the point where it was entered), ``takeoff`` (climb vertically at
    takeoff speed to the target, then hold), ``land`` (descend at the current
    north/east position until on the ground, then ``idle``).
    """

    def __init__(
        self,
        limits: ControlLimits = ControlLimits(),
        ranges: SetpointRanges = SetpointRanges(),
    ):
        self.limits = limits
        self.ranges = ranges
        self.mode = "idle"
        self.setpoint: Setpoint | None = None
        self.combination = ""
        # internal per-axis reference (NaN = axis not used)
        self._pos: Vec3 = (NAN, NAN, NAN)
        self._vel: Vec3 = (NAN, NAN, NAN)
        self._acc: Vec3 = (NAN, NAN, NAN)
        self._yaw = NAN
        self._yaw_rate = NAN
        self._vz_limit_up = limits.vel_up_max_m_s
        self._takeoff_t = 0.0
        self._integ = [0.0, 0.0, 0.0]
        self._a_model = [0.0, 0.0, 0.0]
        self._a_model_rate = [0.0, 0.0, 0.0]
        self._v_deficit = [0.0, 0.0, 0.0]
        #: heading the vehicle holds or turns to, rad
        self.yaw_target_rad = 0.0
        #: Euler yaw-rate command for the inner loop, rad/s
        self.yaw_rate_ff_rad_s = 0.0
        #: the velocity target after the position loop, limits and reference model, m/s
        self.velocity_target_m_s: Vec3 = (NAN, NAN, NAN)

    # -- commands ---------------------------------------------------------------
    def set_setpoint(self, sp: Setpoint) -> None:
        """Validate and adopt ``sp`` (mode ``setpoint``); on error nothing changes."""
        combo = validate_setpoint(sp, self.ranges)
        self.setpoint = sp
        self.combination = combo
        self.mode = "setpoint"
        self._pos = tuple(float(x) for x in sp.position_ned_m)  # type: ignore[assignment]
        self._vel = tuple(float(x) for x in sp.velocity_ned_m_s)  # type: ignore[assignment]
        self._acc = tuple(float(x) for x in sp.accel_ned_m_s2)  # type: ignore[assignment]
        self._yaw = float(sp.yaw_rad)
        self._yaw_rate = float(sp.yaw_rate_rad_s)
        self._vz_limit_up = self.limits.vel_up_max_m_s

    def hold(self, p: Vec3) -> None:
        """Position hold at ``p`` (F_L, m) with the current yaw."""
        self.mode = "hold"
        self._pos = (p[0], p[1], p[2])
        self._vel = (NAN, NAN, NAN)
        self._acc = (NAN, NAN, NAN)
        self._yaw = self.yaw_target_rad
        self._yaw_rate = NAN
        self._vz_limit_up = self.limits.vel_up_max_m_s

    def takeoff(self, p: Vec3, altitude_m: float) -> None:
        """Climb from ``p`` to ``altitude_m`` above home (positive up), then hold."""
        if not math.isfinite(altitude_m) or not 0.5 <= altitude_m <= 5000.0:
            raise SetpointError(f"takeoff altitude_m {altitude_m!r} outside [0.5, 5000]")
        self.mode = "takeoff"
        self._pos = (p[0], p[1], -altitude_m)
        self._vel = (NAN, NAN, NAN)
        self._acc = (NAN, NAN, NAN)
        self._yaw = self.yaw_target_rad
        self._yaw_rate = NAN
        self._vz_limit_up = 0.0
        self._takeoff_t = 0.0
        self._integ = [0.0, 0.0, 0.0]

    def land(self, p: Vec3) -> None:
        """Descend vertically at north/east of ``p`` until on the ground."""
        self.mode = "land"
        self._pos = (p[0], p[1], NAN)
        self._vel = (NAN, NAN, self.limits.land_fast_speed_m_s)
        self._acc = (NAN, NAN, NAN)
        self._yaw = self.yaw_target_rad
        self._yaw_rate = NAN

    def idle(self) -> None:
        """No thrust demand (disarmed, or landed)."""
        self.mode = "idle"
        self._integ = [0.0, 0.0, 0.0]

    # -- the loops ---------------------------------------------------------------
    def update(
        self, p: Vec3, v: Vec3, yaw_rad: float, dt: float, freeze_integrator: bool = False
    ) -> Vec3:
        """One control step: state in F_L (m, m/s), yaw (rad), dt (s).

        freeze_integrator: hold the velocity integrator (e.g. while on the ground).
        Returns the acceleration command (NED, m/s^2, gravity excluded) after the
        velocity, acceleration and tilt limits; updates ``yaw_target_rad`` and
        ``yaw_rate_ff_rad_s``.
        """
        lim = self.limits
        if self.mode == "idle":
            self.yaw_target_rad = yaw_rad
            self.yaw_rate_ff_rad_s = 0.0
            return (0.0, 0.0, 0.0)
        if self.mode == "land":
            agl = -p[2]
            vd = lim.land_fast_speed_m_s if agl > lim.land_alt1_m else lim.land_speed_m_s
            self._vel = (NAN, NAN, vd)
        if self.mode == "takeoff":
            self._takeoff_t += dt
            ramp = min(1.0, self._takeoff_t / max(lim.takeoff_ramp_s, 1e-9))
            self._vz_limit_up = ramp * lim.takeoff_speed_m_s
            if abs(self._pos[2] - p[2]) < 0.3 and abs(v[2]) < 0.3:
                target = self._pos
                self.hold(target)

        pos, vel, acc = self._pos, self._vel, self._acc
        # position P -> velocity (per axis, PX4 addIfNotNan)
        vs = [NAN, NAN, NAN]
        kp = (lim.pos_xy_p, lim.pos_xy_p, lim.pos_z_p)
        for i in range(3):
            vff = vel[i]
            if not math.isnan(pos[i]):
                vs[i] = (0.0 if math.isnan(vff) else vff) + kp[i] * (pos[i] - p[i])
            else:
                vs[i] = vff
        # velocity limits (horizontal norm, vertical up/down)
        if not math.isnan(vs[0]) and not math.isnan(vs[1]):
            h = math.hypot(vs[0], vs[1])
            if h > lim.vel_xy_max_m_s:
                s = lim.vel_xy_max_m_s / h
                vs[0] *= s
                vs[1] *= s
        if not math.isnan(vs[2]):
            vs[2] = min(max(vs[2], -self._vz_limit_up), lim.vel_down_max_m_s)
        # acceleration reference model (see ControlLimits.accel_ref_tau_xy_s)
        am, amd, dfc = self._a_model, self._a_model_rate, self._v_deficit
        zeta = lim.accel_ref_zeta
        for i in range(3):
            tau_m = lim.accel_ref_tau_z_s if i == 2 else lim.accel_ref_tau_xy_s
            aff = acc[i]
            if math.isnan(aff) or tau_m <= 0.0:
                am[i] = 0.0 if math.isnan(aff) else aff
                amd[i] = dfc[i] = 0.0
                continue
            if zeta > 0.0:  # second order, area delay 2 zeta / omega = tau_m
                w = 2.0 * zeta / tau_m
                amd[i] += dt * (w * w * (aff - am[i]) - 2.0 * zeta * w * amd[i])
                am[i] += dt * amd[i]
            else:  # first order
                am[i] += (aff - am[i]) * (dt / (tau_m + dt))
            dfc[i] += dt * (aff - am[i])
            if not math.isnan(vs[i]) and math.isnan(pos[i]):
                vs[i] -= dfc[i]
        self.velocity_target_m_s = (vs[0], vs[1], vs[2])
        # velocity PI -> acceleration (+ feed-forward)
        kv = (lim.vel_xy_p, lim.vel_xy_p, lim.vel_z_p)
        ki = (lim.vel_xy_i, lim.vel_xy_i, lim.vel_z_i)
        a = [0.0, 0.0, 0.0]
        imax = lim.vel_i_max_m_s2
        for i in range(3):
            aff = acc[i]
            ai = 0.0 if math.isnan(aff) else aff
            if not math.isnan(vs[i]):
                e = vs[i] - v[i]
                if not freeze_integrator:
                    it = self._integ[i] + ki[i] * e * dt
                    self._integ[i] = min(max(it, -imax), imax)
                ai += kv[i] * e + self._integ[i]
            a[i] = ai
        # acceleration limits then tilt
        h = math.hypot(a[0], a[1])
        if h > lim.acc_xy_max_m_s2:
            s = lim.acc_xy_max_m_s2 / h
            a[0] *= s
            a[1] *= s
        a[2] = min(max(a[2], -lim.acc_up_max_m_s2), lim.acc_down_max_m_s2)
        out = limit_tilt((a[0], a[1], a[2]), lim.tilt_max_rad)
        # yaw
        if not math.isnan(self._yaw):
            err = wrap_pi(self._yaw - yaw_rad)
            rate = lim.yaw_p * err
            if not math.isnan(self._yaw_rate):
                rate += self._yaw_rate
            rate = min(max(rate, -lim.yaw_rate_max_rad_s), lim.yaw_rate_max_rad_s)
            self.yaw_target_rad = self._yaw
            self.yaw_rate_ff_rad_s = rate
        elif not math.isnan(self._yaw_rate):
            rate = min(max(self._yaw_rate, -lim.yaw_rate_max_rad_s), lim.yaw_rate_max_rad_s)
            self.yaw_target_rad = wrap_pi(yaw_rad + rate * dt)
            self.yaw_rate_ff_rad_s = rate
        else:
            rate = lim.yaw_p * wrap_pi(self.yaw_target_rad - yaw_rad)
            self.yaw_rate_ff_rad_s = min(max(rate, -lim.yaw_rate_max_rad_s), lim.yaw_rate_max_rad_s)
        return out


# ---- the rotorcraft's inner loops ---------------------------------------------

# Nominal model of aircraft/gtmax/gtmax.xml as the controller knows it, SI and
# dimensionless (the controller's feed-forward; the velocity loop's integrator
# removes what it gets wrong).
G0_M_S2 = G_M_S2  # thrust law reference: hover thrust = weight at sea level
THRUST_PER_COLLECTIVE = 0.6  # d(T/W0)/d(collective)
HEAVE_DAMPING_1_S = 0.7  # -Zw
DRAG_X_1_M = 1.518e-3  # 0.5 * rho_SL * f_x / m, 1/m (f_x = 1.9 ft^2, m = 157 lb)
DRAG_Y_1_M = 3.196e-3  # f_y = 4.0 ft^2
DRAG_Z_1_M = 2.397e-3  # f_z = 3.0 ft^2
SIDE_DAMPING_1_S = 0.05  # -Yv
TAIL_THRUST_HOVER_RATIO = 0.05599  # tail thrust / W0 balancing torque at T = W0
TAIL_THRUST_BIAS_RATIO = 9.0 / 157.0  # tail thrust at zero pedal / W0
TAIL_THRUST_PER_PEDAL_RATIO = 20.0 / 157.0  # d(tail thrust / W0)/d(pedal)
# Lead on the velocity used by the drag/damping feed-forward, s: the lag from
# command to force (tilt via the attitude loop ~0.3 s; thrust via servo + inflow
# lags 1/25 + 1/20 = 0.09 s), so a ramping damping force is not always late.
DRAG_LEAD_XY_S = 0.3
DRAG_LEAD_Z_S = 0.09


@dataclass(frozen=True)
class AttitudeGains:
    """Gains of the rotorcraft's attitude and rate loops (dimensionless controls).

    roll_att, pitch_att: control per rad of tilt error; roll_rate, pitch_rate:
    control per rad/s of body rate (damping); yaw_rate_p, yaw_rate_i: pedal per
    rad/s and per rad of yaw-rate error. Chosen on a linear model of gtmax.xml
    (servo 25 rad/s, flapping tau 0.05 s, L_b 165 1/s^2, M_a 55 1/s^2) for the
    fastest tilt response with every closed-loop mode damped >= 0.5. Linear
    closed-loop modes: roll 8.7 rad/s zeta 0.56 (plus real poles at 9.6 and
    25.7 rad/s), pitch 6.8 rad/s zeta 0.56; the open-loop rotor-body roll mode
    is 12.8 rad/s, zeta 0.78. On JSBSim at 120 Hz (one step of control delay)
    the decay of the free roll oscillation gives zeta ~0.49
    (tests/flights/test_controller.py). Higher rate gains buy speed with damping:
    roll_att 3.0 / roll_rate 0.3 rises 25 % faster but leaves zeta ~0.2, the
    rotor-body coupling the DESIGN notes warn about.
    """

    roll_att: float = 1.5
    roll_rate: float = 0.075
    pitch_att: float = 2.5
    pitch_rate: float = 0.5
    yaw_rate_p: float = 0.3
    yaw_rate_i: float = 0.5
    drag_compensation: bool = True


class AttitudeController:
    """Acceleration command -> thrust vector -> attitude -> rotor controls.

    Like PX4: the specific thrust needed is t = a_cmd - g - f_other (f_other:
    the nominal non-rotor forces per mass: drag, heave damping, tail-rotor side
    force), tilt-limited; body z is aimed along -t (reduced attitude, yaw
    separate); collective comes from |t| through the nominal thrust law. The
    tilt error and body rates drive the cyclics (state feedback on the rotor-body
    dynamics); the yaw-rate loop (PI) drives the pedal around its torque
    feed-forward. Plain floats throughout.
    """

    def __init__(self, gains: AttitudeGains | None = None, tilt_max_rad: float = math.radians(45)):
        self.gains = gains or AttitudeGains()
        self.tilt_max_rad = tilt_max_rad
        self._yaw_i = 0.0
        self._thrust_ratio = 1.0
        self.tilt_target = (0.0, 0.0, 1.0)

    def reset(self) -> None:
        """Forget integrator state (after landing / disarm)."""
        self._yaw_i = 0.0

    def update(
        self,
        acc_cmd: Vec3,
        yaw_rate_cmd: float,
        R: tuple[float, ...],
        rates: Vec3,
        air_vel_body: Vec3,
        density_ratio: float,
        rotor_speed: float,
        gravity_m_s2: float,
        dt: float,
        freeze_integrators: bool = False,
    ) -> tuple[float, float, float, float]:
        """One step. acc_cmd: NED m/s^2 (gravity excluded); yaw_rate_cmd: Euler
        yaw rate, rad/s; R: R_LB row-major (9 floats); rates: body (p, q, r) rad/s;
        air_vel_body: (u, v, w) m/s; density_ratio: rho/rho_SL; rotor_speed: n/n0.
        Returns (collective, lon, lat, pedal), each clipped to [-1, 1]."""
        g = self.gains
        u, v, w = air_vel_body
        sig = density_ratio
        n2 = max(rotor_speed * rotor_speed, 0.05)
        tr = self._thrust_ratio
        tail_ratio = TAIL_THRUST_HOVER_RATIO * tr**1.5  # tail thrust balancing torque
        if g.drag_compensation:
            a0, a1, a2 = acc_cmd
            u += DRAG_LEAD_XY_S * (R[0] * a0 + R[3] * a1 + R[6] * a2)
            v += DRAG_LEAD_XY_S * (R[1] * a0 + R[4] * a1 + R[7] * a2)
            w += DRAG_LEAD_Z_S * (R[2] * a0 + R[5] * a1 + R[8] * a2)
            fx = -DRAG_X_1_M * sig * u * abs(u)
            fy = -DRAG_Y_1_M * sig * v * abs(v) - SIDE_DAMPING_1_S * v + G0_M_S2 * tail_ratio
            fz = -DRAG_Z_1_M * sig * w * abs(w) - HEAVE_DAMPING_1_S * w * rotor_speed
        else:
            fx = fy = fz = 0.0
        fnx = R[0] * fx + R[1] * fy + R[2] * fz
        fny = R[3] * fx + R[4] * fy + R[5] * fz
        fnz = R[6] * fx + R[7] * fy + R[8] * fz
        # specific rotor thrust needed (NED), tilt-limited about the vertical
        ax, ay, az = limit_tilt(
            (acc_cmd[0] - fnx, acc_cmd[1] - fny, acc_cmd[2] - fnz + G_M_S2 - gravity_m_s2),
            self.tilt_max_rad,
        )
        tx, ty, tz = ax, ay, az - G_M_S2
        tn = math.sqrt(tx * tx + ty * ty + tz * tz)
        self._thrust_ratio = tn / G0_M_S2  # T / W0, for the torque feed-forward
        collective = (tn / (G0_M_S2 * sig * n2) - 1.0) / THRUST_PER_COLLECTIVE
        # reduced-attitude error: rotate body z onto -t
        zdx, zdy, zdz = -tx / tn, -ty / tn, -tz / tn
        self.tilt_target = (zdx, zdy, zdz)
        zbx, zby, zbz = R[2], R[5], R[8]
        ex = zby * zdz - zbz * zdy
        ey = zbz * zdx - zbx * zdz
        ez = zbx * zdy - zby * zdx
        # into body axes (R^T e)
        ebx = R[0] * ex + R[3] * ey + R[6] * ez
        eby = R[1] * ex + R[4] * ey + R[7] * ez
        if zbx * zdx + zby * zdy + zbz * zdz < 0.0:  # more than 90 deg away: full effort
            m = math.hypot(ebx, eby) or 1.0
            ebx, eby = ebx / m, eby / m
        p, q, r = rates
        lat = g.roll_att * ebx - g.roll_rate * p
        lon = -(g.pitch_att * eby - g.pitch_rate * q)
        # yaw: Euler yaw rate -> body r (level-flight approximation cos(roll)cos(pitch))
        r_cmd = yaw_rate_cmd * R[8]
        er = r_cmd - r
        if not freeze_integrators:
            self._yaw_i = min(max(self._yaw_i + g.yaw_rate_i * er * dt, -0.5), 0.5)
        pedal_ff = (tail_ratio / n2 - TAIL_THRUST_BIAS_RATIO) / TAIL_THRUST_PER_PEDAL_RATIO
        pedal = pedal_ff - (g.yaw_rate_p * er + self._yaw_i)
        return (
            min(max(collective, -1.0), 1.0),
            min(max(lon, -1.0), 1.0),
            min(max(lat, -1.0), 1.0),
            min(max(pedal, -1.0), 1.0),
        )
