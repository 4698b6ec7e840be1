"""The JSBSim GTMax-class rotorcraft with its PX4-like controller, behind the Vehicle seam.

Each step: read the FDM state, run the outer loops (:class:`sim.autopilot.cascade.Cascade`:
position -> velocity -> acceleration, limits, modes), the inner loops
(:class:`sim.autopilot.cascade.AttitudeController`: acceleration -> thrust vector ->
attitude -> rotor controls), write the controls, advance JSBSim one step.

Airborne start: trimmed (:func:`sim.vehicle.trim.trim_flight`) at the start position,
velocity and heading, armed, flying the start velocity as a velocity setpoint
with the heading held, so an uncommanded vehicle keeps flying straight and
level. Ground start: resting on its skids on the terrain (home altitude) below
the start's north/east (its CG ``SKID_HEIGHT_M`` above the ground), disarmed.

Measured at 120 Hz (tests/flights/test_controller.py): velocity + acceleration
feed-forward steps rise to 90 % in 0.47 s lateral / 0.17 s vertical with about
9 % / 2.5 % overshoot; acceleration-only steps have steady errors of ~0.02 /
~0.005 ft/s^2. As any lagging vehicle, a manoeuvre flown from velocity +
acceleration leaves the position behind the commanded double integral by about
tau x (velocity change), tau = the reference model's 0.27 s lateral / 0.1 s
vertical; guidance that closes on position (the companion's) removes it.
Gains are tuned for 120 Hz; 100-400 Hz keep the acceptance figures (lateral
overshoot 10 % at 100 Hz, 5 % at 400 Hz); below that the one-step control delay
shows (14 % at 60 Hz, 17 % at 50 Hz).
"""

from __future__ import annotations

import logging
import math

from mavlink_bridge.rotations import euler_to_R_f
from sim.autopilot.cascade import (
    AttitudeController,
    AttitudeGains,
    Cascade,
    ControlLimits,
    SetpointRanges,
    wrap_pi,
)
from sim.flights.faults import TURBULENCE_POE_INDEX, TURBULENCE_W20_M_S, WindSpec
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import Setpoint, VehicleTruth
from sim.vehicle.fdm import SKID_HEIGHT_M, FdmState, GTMaxFdm
from sim.vehicle.trim import TrimResult, trim_flight

Vec3 = tuple[float, float, float]
log = logging.getLogger(__name__)


class JSBSimVehicle:
    """GTMax-class JSBSim rotorcraft + controller (one fresh FGFDMExec per instance).

    home: geodetic origin of F_L; position_ned_m, velocity_ned_m_s: start state in
    F_L (SI); yaw_rad: heading; airborne: trimmed flight or on the ground;
    physics_hz: JSBSim rate. ``trim`` holds the TrimResult of an airborne start.
    """

    def __init__(
        self,
        home: HomePoint,
        position_ned_m: Vec3 = (0.0, 0.0, 0.0),
        velocity_ned_m_s: Vec3 = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        *,
        airborne: bool = True,
        physics_hz: float = 120.0,
        limits: ControlLimits | None = None,
        ranges: SetpointRanges | None = None,
        gains: AttitudeGains | None = None,
        wind: WindSpec | None = None,
        seed: int = 0,
    ):
        self.fdm = GTMaxFdm(home, physics_hz)
        self.wind = wind or WindSpec()
        # the steady wind before the trim (trimmed in the moving air); turbulence after it
        self.fdm.set_wind(self.wind.velocity_ned_m_s())
        self.physics_hz = self.fdm.physics_hz
        self.dt = self.fdm.dt
        lim = limits or ControlLimits()
        self.ctrl = Cascade(lim, ranges or SetpointRanges())
        self.att = AttitudeController(gains, lim.tilt_max_rad)
        yaw = wrap_pi(float(yaw_rad))
        self.ctrl.yaw_target_rad = yaw
        self.trim: TrimResult | None = None
        p = tuple(float(x) for x in position_ned_m)
        if airborne:
            if p[2] > -2.0 * SKID_HEIGHT_M:
                raise ValueError(
                    "airborne start needs the vehicle above the ground (down < -1.2 m)"
                )
            v = tuple(float(x) for x in velocity_ned_m_s)
            self.trim = trim_flight(self.fdm, p, v, yaw)
            t = self.trim
            log.info(
                "trimmed at %s m NED, %s m/s: roll %.2f deg, pitch %.2f deg, controls %s, "
                "residual body accel %s m/s^2 (%d Newton steps)",
                [round(x, 2) for x in p],
                [round(x, 2) for x in v],
                math.degrees(t.euler_rad[0]),
                math.degrees(t.euler_rad[1]),
                [round(c, 4) for c in t.controls],
                [f"{x:.1e}" for x in t.residual_accel_m_s2],
                t.iterations,
            )
            self.armed = True
            self.ctrl.set_setpoint(Setpoint(velocity_ned_m_s=v, yaw_rad=yaw))  # type: ignore[arg-type]
        else:
            self.fdm.set_rotor_engaged(False)
            self.fdm.set_controls(-1.0, 0.0, 0.0, 0.0)
            self.fdm.set_initial_state((p[0], p[1], -SKID_HEIGHT_M), (0, 0, 0), (0.0, 0.0, yaw))
            self.fdm.settle()
            self.armed = False
        lvl = self.wind.turbulence
        self.fdm.set_turbulence(TURBULENCE_W20_M_S[lvl], TURBULENCE_POE_INDEX[lvl], seed)
        self._truth = self.fdm.truth()

    def wind_ned_m_s(self) -> tuple[float, float, float]:
        """The wind at the vehicle (steady + turbulence), F_L NED, m/s (for the truth log)."""
        return self.fdm.wind_ned_m_s()

    # -- Vehicle protocol -------------------------------------------------------
    @property
    def mode(self) -> str:
        """The controller mode: idle | setpoint | hold | takeoff | land."""
        return self.ctrl.mode

    def set_setpoint(self, sp: Setpoint) -> None:
        """Fly ``sp``; SetpointError (previous kept) if invalid."""
        self.ctrl.set_setpoint(sp)

    def hold(self) -> None:
        """Position hold at the current position (resting on the ground: stay landed, idle)."""
        s = self.fdm.state()
        if s.contacts == 4 and self.ctrl.mode in ("idle", "land"):
            self.ctrl.idle()
        else:
            self.ctrl.hold(s.position_ned_m)

    def set_armed(self, armed: bool) -> None:
        """Rotor on (armed) or off; disarming idles the controller."""
        self.armed = bool(armed)
        self.fdm.set_rotor_engaged(self.armed)
        if not self.armed:
            self.ctrl.idle()
            self.att.reset()

    def takeoff(self, altitude_m: float) -> None:
        """Climb vertically to ``altitude_m`` above home (CG height) and hold."""
        self.ctrl.takeoff(self.fdm.state().position_ned_m, altitude_m)

    def land(self) -> None:
        """Descend at the current north/east until on the ground, then idle."""
        self.ctrl.land(self.fdm.state().position_ned_m)

    def truth(self) -> VehicleTruth:
        """Current truth (no step)."""
        return self._truth

    def step(self) -> VehicleTruth:
        """One control + physics step of 1/physics_hz s; returns the new truth."""
        fdm = self.fdm
        s = fdm.state()
        ctrl = self.ctrl
        if self.armed:
            if ctrl.mode == "land" and s.contacts == 4 and s.velocity_ned_m_s[2] < 0.2:
                ctrl.idle()  # touched down on all skids: rotor to idle thrust
                self.att.reset()
            elif ctrl.mode == "idle" and not s.on_ground:
                ctrl.hold(s.position_ned_m)  # armed in the air: never idle
        if self.armed and ctrl.mode != "idle":
            roll, pitch, yaw = s.euler_rad
            acc = ctrl.update(
                s.position_ned_m, s.velocity_ned_m_s, yaw, self.dt, freeze_integrator=s.on_ground
            )
            R = euler_to_R_f(roll, pitch, yaw)
            c = self.att.update(
                acc,
                ctrl.yaw_rate_ff_rad_s,
                R,
                s.rates_frd_rad_s,
                s.air_velocity_frd_m_s,
                s.density_ratio,
                s.rotor_speed_norm,
                s.gravity_m_s2,
                self.dt,
                freeze_integrators=s.on_ground,
            )
            if s.on_ground and c[0] < 0.0 and s.contacts == 4:
                c = (c[0], 0.0, 0.0, c[3])  # resting on the skids: no cyclic against friction
            fdm.set_controls(*c)
        else:
            if self.armed:
                ctrl.update(s.position_ned_m, s.velocity_ned_m_s, s.euler_rad[2], self.dt)
            fdm.set_controls(-1.0, 0.0, 0.0, 0.0)
        fdm.run()
        self._truth = fdm.truth()
        return self._truth

    # -- extras for tests and logs ---------------------------------------------
    def state(self) -> FdmState:
        """The FDM's fast state snapshot (:class:`sim.vehicle.fdm.FdmState`)."""
        return self.fdm.state()


__all__ = ["JSBSimVehicle"]
