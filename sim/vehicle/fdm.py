"""JSBSim adapter: the one place where feet, ft/s and geodetic coordinates appear.

:class:`GTMaxFdm` owns one fresh ``jsbsim.FGFDMExec`` (one per flight: JSBSim
state survives re-initialisation) loaded with ``aircraft/gtmax`` from the
project's own folder (:data:`aircraft.AIRCRAFT_ROOT`, so it works from any
working directory and from an installed package), banner and reports silenced.
Everything it hands out is SI in F_L (NED, origin at the scenario's home point).

Position mapping (F_L <-> geodetic): the fixed local-level map about home of
:class:`sim.vehicle.geodesy.LocalLevelMap` (the shim reports positions through the
same one),
    north = (lat - lat0) * (M0 + h0),   east = (lon - lon0) * (N0 + h0) * cos(lat0),
    down = -(h - h0),
with M0, N0 the WGS-84 meridian and prime-vertical radii at the home latitude and
h0 the home altitude. Height is geodetic height above the ellipsoid (JSBSim's
``h-sl-ft``; the home altitude is taken as such). Down is not JSBSim's
``from-start-neu-u-ft`` (that includes earth curvature). Velocity is JSBSim's
local NED velocity; acceleration is the kinematic acceleration d(v)/dt =
R_LB (v_b' + w x v_b) from JSBSim's body-axis derivatives (earth-relative; the
transport-rate terms, ~v^2/R_earth, are left out). ``gravity_m_s2`` is the
plumb-line gravity a hovering vehicle must hold up: JSBSim's gravitational
acceleration less the vertical part of the centrifugal one.

Property nodes are resolved once at construction; a missing property raises
:class:`FdmError` (writing an unknown JSBSim property would silently create it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jsbsim
import numpy as np

from aircraft import AIRCRAFT_ROOT
from mavlink_bridge.rotations import euler_to_quat_f, euler_to_R_f
from mavlink_bridge.units import FT_TO_M, M_TO_FT
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import VehicleTruth
from sim.vehicle.geodesy import WGS84_A_M, LocalLevelMap

LBF_TO_N = 4.4482216152605  # pound-force, N
SLUG_TO_KG = 14.593902937206364  # slug, kg
RHO_SL_SLUG_FT3 = 0.0023769  # ISA sea-level density as in gtmax.xml's thrust law
EARTH_RATE_RAD_S = 7.292115e-5  # WGS-84 earth rotation rate

MODEL = "gtmax"
#: CG height above the skid contact plane, m (gtmax.xml: contacts 22 in below the CG)
SKID_HEIGHT_M = 22.0 * 0.0254

_LAG_BANDWIDTHS = (
    "fcs/servo-bw-rad_sec",
    "fcs/rotor-spool-bw-rad_sec",
    "fcs/inflow-bw-rad_sec",
    "fcs/flap-bw-rad_sec",
)
_CONTROLS = (
    "fcs/collective-cmd-norm",
    "fcs/lon-cyclic-cmd-norm",
    "fcs/lat-cyclic-cmd-norm",
    "fcs/pedal-cmd-norm",
    "fcs/rotor-engage-cmd",
)
_STATE = (
    "position/lat-geod-rad",
    "position/long-gc-rad",
    "position/h-sl-ft",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "attitude/phi-rad",
    "attitude/theta-rad",
    "attitude/psi-rad",
    "velocities/p-rad_sec",
    "velocities/q-rad_sec",
    "velocities/r-rad_sec",
    "velocities/u-aero-fps",
    "velocities/v-aero-fps",
    "velocities/w-aero-fps",
    "velocities/u-fps",
    "velocities/v-fps",
    "velocities/w-fps",
    "accelerations/udot-ft_sec2",
    "accelerations/vdot-ft_sec2",
    "accelerations/wdot-ft_sec2",
    "accelerations/gravity-ft_sec2",
    "atmosphere/rho-slugs_ft3",
    "fcs/rotor-speed-norm",
)
_RESIDUALS = (
    "accelerations/udot-ft_sec2",
    "accelerations/vdot-ft_sec2",
    "accelerations/wdot-ft_sec2",
    "accelerations/pdot-rad_sec2",
    "accelerations/qdot-rad_sec2",
    "accelerations/rdot-rad_sec2",
)
_IC = (
    "ic/lat-geod-rad",
    "ic/long-gc-rad",
    "ic/h-sl-ft",
    "ic/terrain-elevation-ft",
    "ic/vn-fps",
    "ic/ve-fps",
    "ic/vd-fps",
    "ic/phi-rad",
    "ic/theta-rad",
    "ic/psi-true-rad",
    "ic/p-rad_sec",
    "ic/q-rad_sec",
    "ic/r-rad_sec",
)
_WIND = ("atmosphere/wind-north-fps", "atmosphere/wind-east-fps", "atmosphere/wind-down-fps")
#: run_ic resets the atmosphere's wind to the IC's: both are written. The IC's
#: ic/vw-north-fps etc. are read-only; magnitude then direction (the azimuth the wind
#: blows towards, deg: measured, JSBSim 1.3) set it
_IC_WIND = ("ic/vw-mag-fps", "ic/vw-dir-deg")
_TOTAL_WIND = (
    "atmosphere/total-wind-north-fps",
    "atmosphere/total-wind-east-fps",
    "atmosphere/total-wind-down-fps",
)
_TURB = (
    "atmosphere/turb-type",
    "atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps",
    "atmosphere/turbulence/milspec/severity",
    "simulation/randomseed",
)
#: JSBSim's atmosphere/turb-type for the MIL-F-8785C Dryden model (MIL-STD-1797A form)
TURB_TYPE_MILSPEC = 3
N_SKIDS = 4  # gtmax.xml: contacts 0-3 are the skids, 4-6 hub, nose and tail structure
N_CONTACTS = 7


class FdmError(RuntimeError):
    """The JSBSim model could not be loaded or lacks a property the adapter needs."""


@dataclass(frozen=True)
class FdmState:
    """Fast state snapshot for the controller (SI, F_L NED, body FRD).

    position_ned_m, velocity_ned_m_s, accel_ned_m_s2: 3-tuples; euler_rad:
    (roll, pitch, yaw); rates_frd_rad_s: (p, q, r); air_velocity_frd_m_s: body
    air-relative velocity (u, v, w); density_ratio: rho / rho_SL; rotor_speed_norm:
    rotor speed / nominal; gravity_m_s2: local plumb-line gravity; time_s;
    on_ground: any contact point (skid or structure) touches; contacts: how many
    of the four skid points touch.
    """

    time_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    accel_ned_m_s2: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    rates_frd_rad_s: tuple[float, float, float]
    air_velocity_frd_m_s: tuple[float, float, float]
    density_ratio: float
    rotor_speed_norm: float
    gravity_m_s2: float
    on_ground: bool
    contacts: int


class GTMaxFdm:
    """One flight of the GTMax-class JSBSim model.

    home: geodetic origin of F_L. physics_hz: fixed JSBSim rate, Hz (default 120).
    root: JSBSim root holding ``<model>/<model>.xml`` (default AIRCRAFT_ROOT).
    """

    def __init__(self, home: HomePoint, physics_hz: float = 120.0, root=AIRCRAFT_ROOT):
        if not (math.isfinite(physics_hz) and physics_hz > 0):
            raise ValueError(f"physics_hz must be > 0, got {physics_hz!r}")
        self.home = home
        self.physics_hz = float(physics_hz)
        self.dt = 1.0 / self.physics_hz
        jsbsim.set_logger(jsbsim.DefaultLogger(jsbsim.LogLevel.WARN))
        try:
            fdm = jsbsim.FGFDMExec(str(root), None)
        except OSError as e:
            raise FdmError(f"JSBSim root {root}: {e}") from None
        fdm.set_debug_level(0)
        fdm.set_aircraft_path(".")
        fdm.set_engine_path("engine")
        fdm.set_systems_path("systems")
        # before load_model: the FCS lag filters take their step size from it
        fdm.set_dt(self.dt)
        try:
            loaded = fdm.load_model(MODEL)
        except Exception as e:  # JSBSim raises its own LogExceptionError / BaseError
            raise FdmError(f"JSBSim could not load model {MODEL!r} from {root}: {e}") from None
        if not loaded:
            raise FdmError(f"JSBSim could not load model {MODEL!r} from {root}")
        self.fdm = fdm
        # one run_ic now: JSBSim resolves the model's own property references
        # lazily, so a model naming an unknown property fails here, not mid-flight
        self._run_ic_checked(f"JSBSim model {MODEL!r} from {root} failed its first run_ic")
        pm = fdm.get_property_manager()

        def node(name: str):
            n = pm.get_node(name, False)
            if n is None:
                raise FdmError(f"JSBSim model {MODEL!r} has no property {name!r}")
            return n

        self._bw = [node(n) for n in _LAG_BANDWIDTHS]
        self._bw_nominal = [n.get_double_value() for n in self._bw]
        self._ctl = [node(n) for n in _CONTROLS]
        self._st = [node(n) for n in _STATE]
        self._res = [node(n) for n in _RESIDUALS]
        self._ic = {n: node(n) for n in _IC}
        self._wow = [node(f"contact/unit[{i}]/WOW") for i in range(N_CONTACTS)]
        self._wind = [node(n) for n in _WIND]
        self._ic_wind = [node(n) for n in _IC_WIND]
        self._total_wind = [node(n) for n in _TOTAL_WIND]
        self._turb = [node(n) for n in _TURB]
        #: F_L <-> geodetic (JSBSim's lat/lon in rad, height in m)
        self.map = LocalLevelMap.about(home)
        lat0 = self.map.lat0_rad
        self._h0_m = self.map.h0_m
        self._centrifugal_down_m_s2 = (
            EARTH_RATE_RAD_S**2 * (WGS84_A_M + self._h0_m) * math.cos(lat0) ** 2
        )
        self._t0 = 0.0
        self._sim_time_node = node("simulation/sim-time-sec")
        self._state: FdmState | None = None

    # -- initial conditions ---------------------------------------------------
    def set_initial_state(
        self,
        position_ned_m,
        velocity_ned_m_s,
        euler_rad,
    ) -> None:
        """Write the initial conditions (SI, F_L) and run JSBSim's IC once.

        position_ned_m, velocity_ned_m_s: (3,) in F_L; euler_rad: (roll, pitch, yaw).
        Terrain is at the home altitude. Body rates start at zero.
        """
        n, e, d = (float(x) for x in position_ned_m)
        ic = self._ic
        ic["ic/terrain-elevation-ft"].set_double_value(self._h0_m * M_TO_FT)
        lat, lon, h_m = self.map.rad_from_ned(n, e, d)
        ic["ic/lat-geod-rad"].set_double_value(lat)
        ic["ic/long-gc-rad"].set_double_value(lon)
        ic["ic/h-sl-ft"].set_double_value(h_m * M_TO_FT)
        vn, ve, vd = (float(x) * M_TO_FT for x in velocity_ned_m_s)
        ic["ic/vn-fps"].set_double_value(vn)
        ic["ic/ve-fps"].set_double_value(ve)
        ic["ic/vd-fps"].set_double_value(vd)
        ic["ic/phi-rad"].set_double_value(float(euler_rad[0]))
        ic["ic/theta-rad"].set_double_value(float(euler_rad[1]))
        ic["ic/psi-true-rad"].set_double_value(float(euler_rad[2]))
        for k in ("ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec"):
            ic[k].set_double_value(0.0)
        self.run_ic()

    def _run_ic_checked(self, what: str) -> None:
        try:
            ok = self.fdm.run_ic()
        except Exception as e:  # JSBSim's LogExceptionError / BaseError
            raise FdmError(f"{what}: {e}") from None
        if not ok:
            raise FdmError(what)

    def run_ic(self) -> None:
        """Apply the initial conditions (JSBSim run_ic); FCS lags step once."""
        self._run_ic_checked("JSBSim run_ic failed")
        self._t0 = self._sim_time_node.get_double_value()
        self._state = None

    def settle(self, passes: int = 4) -> None:
        """Bring every FCS lag to its input exactly, without moving the body.

        Each lag's bandwidth is set to 2/dt (its Tustin form then has no memory
        beyond one step), run_ic is repeated, and the flying bandwidths are restored.
        """
        fast = 2.0 / self.dt
        for b in self._bw:
            b.set_double_value(fast)
        for _ in range(passes):
            self.run_ic()
        for b, v in zip(self._bw, self._bw_nominal, strict=True):
            b.set_double_value(v)
        self.run_ic()

    # -- the atmosphere ---------------------------------------------------------
    def set_wind(self, wind_ned_m_s) -> None:
        """Steady wind: the air's velocity over the ground, (3,) F_L NED, m/s. Written to the
        atmosphere and to the initial conditions (JSBSim's run_ic resets the one from the
        other), so it survives trim and re-initialisation."""
        w = [float(x) * M_TO_FT for x in wind_ned_m_s]
        if abs(w[2]) > 1e-9:
            raise ValueError("a steady vertical wind is not supported (JSBSim's IC drops it)")
        for n, x in zip(self._wind, w, strict=True):
            n.set_double_value(x)
        mag, to = self._ic_wind
        mag.set_double_value(math.hypot(w[0], w[1]))
        to.set_double_value(math.degrees(math.atan2(w[1], w[0])))

    def set_turbulence(self, wind_at_20ft_m_s: float, poe_index: int, seed: int) -> None:
        """JSBSim's MIL-F-8785C Dryden turbulence: intensity set by the wind speed at 20 ft
        (m/s, low altitude) and the probability-of-exceedance curve (1-7, high altitude;
        0 = off); its Gaussian draws seeded with ``seed`` (simulation/randomseed)."""
        kind, w20, sev, rs = self._turb
        rs.set_double_value(float(int(seed) % (2**31 - 1)))
        on = poe_index > 0
        kind.set_double_value(TURB_TYPE_MILSPEC if on else 0)
        w20.set_double_value(float(wind_at_20ft_m_s) * M_TO_FT)
        sev.set_double_value(float(poe_index))

    def wind_ned_m_s(self) -> tuple[float, float, float]:
        """The wind at the vehicle now, steady + turbulence (JSBSim's total wind), F_L NED m/s."""
        return tuple(n.get_double_value() * FT_TO_M for n in self._total_wind)  # type: ignore[return-value]

    # -- controls -------------------------------------------------------------
    def set_controls(self, collective: float, lon: float, lat: float, pedal: float) -> None:
        """Normalised controls in [-1, 1] (clipped by the servos); see gtmax.xml."""
        c = self._ctl
        c[0].set_double_value(collective)
        c[1].set_double_value(lon)
        c[2].set_double_value(lat)
        c[3].set_double_value(pedal)

    def set_rotor_engaged(self, on: bool) -> None:
        """Rotor on (armed) or off; the rotor speed follows with its spool lag."""
        self._ctl[4].set_double_value(1.0 if on else 0.0)

    def controls(self) -> tuple[float, float, float, float]:
        """The last commanded (collective, lon, lat, pedal)."""
        return tuple(c.get_double_value() for c in self._ctl[:4])  # type: ignore[return-value]

    # -- stepping and reading ---------------------------------------------------
    def run(self) -> None:
        """Advance one physics step (1/physics_hz s)."""
        try:
            ok = self.fdm.run()
        except Exception as e:  # JSBSim's LogExceptionError / BaseError
            raise FdmError(f"JSBSim run() failed: {e}") from None
        if not ok:
            raise FdmError("JSBSim run() returned false")
        self._state = None

    def state(self) -> FdmState:
        """Current state, SI in F_L (cached until the next run / IC)."""
        if self._state is not None:
            return self._state
        (
            lat,
            lon,
            h_ft,
            vn,
            ve,
            vd,
            phi,
            theta,
            psi,
            p,
            q,
            r,
            u,
            v,
            w,
            ub,
            vb,
            wb,
            udot,
            vdot,
            wdot,
            g_fps2,
            rho,
            rotor_n,
        ) = (n.get_double_value() for n in self._st)
        if not (math.isfinite(h_ft + lat + lon + vn + ve + vd + phi + theta + psi)):
            raise FdmError(
                f"JSBSim state is not finite at t={self._sim_time_node.get_double_value():.3f} s"
            )
        R = euler_to_R_f(phi, theta, psi)
        # kinematic acceleration: d(R v_b)/dt = R (v_b' + w x v_b), ft/s^2 -> m/s^2
        ax = (udot + q * wb - r * vb) * FT_TO_M
        ay = (vdot + r * ub - p * wb) * FT_TO_M
        az = (wdot + p * vb - q * ub) * FT_TO_M
        acc = (
            R[0] * ax + R[1] * ay + R[2] * az,
            R[3] * ax + R[4] * ay + R[5] * az,
            R[6] * ax + R[7] * ay + R[8] * az,
        )
        wow = [n.get_double_value() > 0.5 for n in self._wow]
        contacts = sum(wow[:N_SKIDS])
        self._state = FdmState(
            time_s=self._sim_time_node.get_double_value() - self._t0,
            position_ned_m=self.map.ned_from_rad(lat, lon, h_ft * FT_TO_M),
            velocity_ned_m_s=(vn * FT_TO_M, ve * FT_TO_M, vd * FT_TO_M),
            accel_ned_m_s2=acc,
            euler_rad=(phi, theta, psi),
            rates_frd_rad_s=(p, q, r),
            air_velocity_frd_m_s=(u * FT_TO_M, v * FT_TO_M, w * FT_TO_M),
            density_ratio=rho / RHO_SL_SLUG_FT3,
            rotor_speed_norm=rotor_n,
            gravity_m_s2=g_fps2 * FT_TO_M - self._centrifugal_down_m_s2,
            on_ground=any(wow),
            contacts=contacts,
        )
        return self._state

    def body_accel_residuals(self) -> tuple[float, ...]:
        """JSBSim's body-axis derivatives (udot, vdot, wdot) in m/s^2 and
        (pdot, qdot, rdot) in rad/s^2, as computed for the current state."""
        u, v, w, p, q, r = (n.get_double_value() for n in self._res)
        return (u * FT_TO_M, v * FT_TO_M, w * FT_TO_M, p, q, r)

    def truth(self) -> VehicleTruth:
        """Current truth as the shared frozen dataclass (numpy arrays, SI, F_L)."""
        s = self.state()
        return VehicleTruth(
            time_s=s.time_s,
            position_ned_m=np.array(s.position_ned_m),
            velocity_ned_m_s=np.array(s.velocity_ned_m_s),
            accel_ned_m_s2=np.array(s.accel_ned_m_s2),
            q_LB=np.array(euler_to_quat_f(*s.euler_rad)),
            rates_frd_rad_s=np.array(s.rates_frd_rad_s),
            on_ground=s.on_ground,
        )
