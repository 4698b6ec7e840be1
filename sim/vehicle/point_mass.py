"""Point-mass vehicle: the paper's eqs. (1)-(2) with a first-order acceleration lag.

State in F_L (NED, SI): position p, velocity v, acceleration a. The PX4-shaped
outer loops of :class:`sim.autopilot.cascade.Cascade` turn the setpoint into an
acceleration command a_c (velocity, acceleration and tilt limits applied), and

    p' = v,   v' = a,   a' = (a_c - a) / tau

integrated exactly over each physics step for a_c held constant (zero-order
hold), so the result does not depend on the step size beyond the hold itself.

Attitude is not a state: it is the multicopter attitude that would produce the
current acceleration (body z opposite the specific thrust a - g, heading =
yaw), as PX4's ``bodyzToAttitude``; yaw follows the yaw command as a rate
limited first-order loop. Body rates are the finite-difference rates of that
attitude. The ground is the plane down = 0 (home altitude).

Disarmed, the vehicle produces no thrust: on the ground it stays; in the air it
falls (a -> g with the lag).
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_bridge.units import G_M_S2
from sim.autopilot.cascade import Cascade, ControlLimits, SetpointRanges, Vec3, wrap_pi
from sim.vehicle.base import Setpoint, VehicleTruth

DEFAULT_TAU_S = 0.25  # acceleration lag, s (engineering estimate: the JSBSim model's
# closed-loop lateral acceleration rise of ~0.5 s to 90 %)


def _quat_from_thrust_yaw(t: Vec3, yaw: float) -> tuple[float, float, float, float]:
    """Attitude with body z along -t (t = specific thrust, NED) and heading yaw.

    Returns [w, x, y, z] body FRD -> F_L. ``t`` must have an upward part.
    """
    n = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    zx, zy, zz = -t[0] / n, -t[1] / n, -t[2] / n
    yc = (-math.sin(yaw), math.cos(yaw), 0.0)
    # x_B = y_C x z_B
    xx = yc[1] * zz - yc[2] * zy
    xy = yc[2] * zx - yc[0] * zz
    xz = yc[0] * zy - yc[1] * zx
    m = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / m, xy / m, xz / m
    # y_B = z_B x x_B
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    # R = [x_B y_B z_B] as columns -> quaternion (Shepperd)
    r00, r01, r02 = xx, yx, zx
    r10, r11, r12 = xy, yy, zy
    r20, r21, r22 = xz, yz, zz
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def _body_rates(q0, q1, dt: float) -> Vec3:
    """Body rates (FRD, rad/s) taking attitude q0 to q1 in dt: 2 * vec(q0^* q1) / dt."""
    w0, x0, y0, z0 = q0
    w1, x1, y1, z1 = q1
    # conj(q0) * q1
    w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
    x = w0 * x1 - x0 * w1 - y0 * z1 + z0 * y1
    y = w0 * y1 + x0 * z1 - y0 * w1 - z0 * x1
    z = w0 * z1 - x0 * y1 + y0 * x1 - z0 * w1
    if w < 0:
        x, y, z = -x, -y, -z
    return (2.0 * x / dt, 2.0 * y / dt, 2.0 * z / dt)


class PointMassVehicle:
    """Point-mass vehicle behind the :class:`sim.vehicle.base.Vehicle` seam.

    position_ned_m, velocity_ned_m_s: (3,) initial state in F_L (SI).
    yaw_rad: initial heading. airborne: start flying (armed, velocity setpoint =
    initial velocity, so an uncommanded vehicle keeps flying straight and level)
    or resting on the ground (disarmed, idle). physics_hz: step rate, Hz.
    tau_s: acceleration lag time constant, s. limits: outer-loop limits and
    gains (default: ControlLimits with the reference model matched to tau_s).
    """

    def __init__(
        self,
        position_ned_m: Vec3 = (0.0, 0.0, 0.0),
        velocity_ned_m_s: Vec3 = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        *,
        airborne: bool = True,
        physics_hz: float = 120.0,
        tau_s: float = DEFAULT_TAU_S,
        limits: ControlLimits | None = None,
        ranges: SetpointRanges | None = None,
    ):
        if not (math.isfinite(physics_hz) and physics_hz > 0):
            raise ValueError(f"physics_hz must be > 0, got {physics_hz!r}")
        if not (math.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"tau_s must be > 0, got {tau_s!r}")
        self.physics_hz = float(physics_hz)
        self.dt = 1.0 / self.physics_hz
        self.tau_s = float(tau_s)
        self._p = [float(x) for x in position_ned_m]
        self._v = [float(x) for x in velocity_ned_m_s]
        self._a = [0.0, 0.0, 0.0]
        self._yaw = float(yaw_rad)
        self._k = 0
        if limits is None:  # reference model matched to this vehicle's own lag
            limits = ControlLimits(
                accel_ref_tau_xy_s=self.tau_s, accel_ref_tau_z_s=self.tau_s, accel_ref_zeta=0.0
            )
        self.ctrl = Cascade(limits, ranges or SetpointRanges())
        self.ctrl.yaw_target_rad = self._yaw
        self._on_ground = not airborne
        if airborne:
            if self._p[2] >= 0.0:
                raise ValueError("airborne start needs the vehicle above the ground (down < 0)")
            self.armed = True
            self.ctrl.set_setpoint(
                Setpoint(velocity_ned_m_s=tuple(self._v), yaw_rad=wrap_pi(self._yaw))  # type: ignore[arg-type]
            )
        else:
            self._p[2] = 0.0  # on the ground plane below the start's north/east
            self._v = [0.0, 0.0, 0.0]
            self._on_ground = True
            self.armed = False
        self._q = _quat_from_thrust_yaw((0.0, 0.0, -G_M_S2), self._yaw)
        self._rates: Vec3 = (0.0, 0.0, 0.0)
        self._truth = self._make_truth()

    # -- Vehicle protocol -------------------------------------------------------
    @property
    def mode(self) -> str:
        """The controller mode: idle | setpoint | hold | takeoff | land."""
        return self.ctrl.mode

    def set_setpoint(self, sp: Setpoint) -> None:
        """Fly ``sp``; SetpointError (previous kept) if invalid."""
        self.ctrl.set_setpoint(sp)

    def hold(self) -> None:
        """Position hold at the current position (on the ground: stay landed, idle)."""
        if self._on_ground and self.ctrl.mode in ("idle", "land"):
            self.ctrl.idle()
        else:
            self.ctrl.hold(tuple(self._p))  # type: ignore[arg-type]

    def set_armed(self, armed: bool) -> None:
        """Arm (thrust available) or disarm (no thrust; controller idle)."""
        self.armed = bool(armed)
        if not self.armed:
            self.ctrl.idle()

    def takeoff(self, altitude_m: float) -> None:
        """Climb vertically to ``altitude_m`` above home and hold (must be armed)."""
        self.ctrl.takeoff(tuple(self._p), altitude_m)  # type: ignore[arg-type]

    def land(self) -> None:
        """Descend at the current north/east until on the ground, then idle."""
        self.ctrl.land(tuple(self._p))  # type: ignore[arg-type]

    def truth(self) -> VehicleTruth:
        """Current truth (no step)."""
        return self._truth

    def step(self) -> VehicleTruth:
        """Advance one physics step of 1/physics_hz s; returns the new truth."""
        dt = self.dt
        p, v, a = self._p, self._v, self._a
        if self.armed:
            if self.ctrl.mode == "idle" and not self._on_ground:
                self.ctrl.hold((p[0], p[1], p[2]))  # armed in the air: never idle
            ac = self.ctrl.update((p[0], p[1], p[2]), (v[0], v[1], v[2]), self._yaw, dt)
        else:
            ac = (0.0, 0.0, G_M_S2)  # no thrust: gravity only
        # exact ZOH solution of p'=v, v'=a, a'=(ac-a)/tau over dt
        tau = self.tau_s
        e = math.exp(-dt / tau)
        c1 = tau * (1.0 - e)  # int_0^dt e^{-s/tau} ds
        c2 = tau * (dt - c1)  # int_0^dt int_0^s ...
        for i in range(3):
            d = a[i] - ac[i]
            p[i] += v[i] * dt + 0.5 * ac[i] * dt * dt + d * c2
            v[i] += ac[i] * dt + d * c1
            a[i] = ac[i] + d * e
        # ground
        if p[2] >= 0.0:  # touchdown (or still resting): the ground stops everything
            p[2] = 0.0
            v[0] = v[1] = v[2] = 0.0
            a[0] = a[1] = a[2] = 0.0
            if self.ctrl.mode == "land":
                self.ctrl.idle()
            self._on_ground = True
        else:
            self._on_ground = False
        # yaw: first-order towards the target at the rate the controller asks
        if self.armed and not self._on_ground:
            self._yaw = wrap_pi(self._yaw + self.ctrl.yaw_rate_ff_rad_s * dt)
        self._k += 1
        if self._on_ground:
            t = (0.0, 0.0, -G_M_S2)
        else:
            t = (a[0], a[1], a[2] - G_M_S2)
            if -t[2] < 0.05 * G_M_S2:  # free fall or pushing down: keep the last attitude
                t = None
        q_new = self._q if t is None else _quat_from_thrust_yaw(t, self._yaw)
        self._rates = _body_rates(self._q, q_new, dt)
        self._q = q_new
        self._truth = self._make_truth()
        return self._truth

    def _make_truth(self) -> VehicleTruth:
        return VehicleTruth(
            time_s=self._k * self.dt,
            position_ned_m=np.array(self._p),
            velocity_ned_m_s=np.array(self._v),
            accel_ned_m_s2=np.array(self._a),
            q_LB=np.array(self._q),
            rates_frd_rad_s=np.array(self._rates),
            on_ground=self._on_ground,
        )
