"""Vehicle factory: the scenario picks the model, this builds it.

``make_vehicle(scenario)`` returns a :class:`sim.vehicle.base.Vehicle`:

* ``vehicle_model = "point_mass"`` -> :class:`sim.vehicle.point_mass.PointMassVehicle`
* ``vehicle_model = "jsbsim"`` -> :class:`sim.vehicle.jsbsim_model.JSBSimVehicle`
  (the GTMax-class rotorcraft in ``aircraft/gtmax``, with the PX4-like cascade)

Initial state: ``scenario.start`` in F_L (origin ``scenario.home``); heading is
the start attitude's yaw. An airborne start (``start.airborne = true``) begins
trimmed at the start velocity, armed, flying that velocity as a velocity
setpoint with the start heading held, so a vehicle nobody commands yet keeps
flying straight and level (the start attitude's roll and pitch are replaced by
the trimmed ones; the point mass is unaccelerated). A ground start rests on the ground plane
(down = 0, home altitude) below the start's north/east, disarmed and idle.
Physics rate: ``scenario.sim.physics_hz``. Wind and turbulence (``scenario.wind``) act on
the JSBSim rotorcraft through JSBSim's atmosphere (turbulence seeded with the scenario's
seed); the point mass has no aerodynamics and flies in still air whatever [wind] says.
"""

from __future__ import annotations

from sim.scenarios.scenario import Scenario
from sim.vehicle.base import Vehicle


def make_vehicle(scenario: Scenario) -> Vehicle:
    """Build the vehicle named by ``scenario.vehicle_model`` at ``scenario.start``."""
    st = scenario.start
    p = tuple(float(x) for x in st.position_ned_m)
    v = tuple(float(x) for x in st.velocity_ned_m_s)
    yaw = float(st.attitude_rad[2])
    if scenario.vehicle_model == "point_mass":
        from sim.vehicle.point_mass import PointMassVehicle

        return PointMassVehicle(p, v, yaw, airborne=st.airborne, physics_hz=scenario.sim.physics_hz)  # type: ignore[arg-type]
    if scenario.vehicle_model == "jsbsim":
        from sim.vehicle.jsbsim_model import JSBSimVehicle

        return JSBSimVehicle(
            home=scenario.home,
            position_ned_m=p,  # type: ignore[arg-type]
            velocity_ned_m_s=v,  # type: ignore[arg-type]
            yaw_rad=yaw,
            airborne=st.airborne,
            physics_hz=scenario.sim.physics_hz,
            wind=scenario.wind,
            seed=scenario.seed,
        )
    raise ValueError(
        f"scenario {scenario.name!r}: unknown vehicle_model {scenario.vehicle_model!r}"
    )
