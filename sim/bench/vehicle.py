"""``visavoid-sim bench vehicle``: closed-loop vehicle steps per second.

Flies, on one core, the trimmed 50 ft/s start of the paper scenario for
``--seconds`` of simulated time at ``--hz`` and prints, per case, steps/s and the
real-time factor (simulated s per wall s):

* ``jsbsim raw``: JSBSim ``run()`` alone, controls frozen (the floor);
* ``jsbsim hold``: physics + controller, setpoint unchanged;
* ``jsbsim companion``: physics + controller + a fresh velocity+acceleration
  setpoint every step (validation included; the worst case);
* ``point_mass companion``: the point-mass vehicle, same setpoint stream.
"""

from __future__ import annotations

import argparse
import math
import time

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import HomePoint
from sim.vehicle.base import Setpoint
from sim.vehicle.fdm import GTMaxFdm
from sim.vehicle.jsbsim_model import JSBSimVehicle
from sim.vehicle.point_mass import PointMassVehicle
from sim.vehicle.trim import trim_flight

HOME = HomePoint(32.3589, -84.9485, 100.0)
P0 = (200 * FT_TO_M, 0.0, -400 * FT_TO_M)
V0 = (50 * FT_TO_M, 0.0, 0.0)


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    fn(n)
    return time.perf_counter() - t0


def _companion(veh, hz: float):
    def run(n: int) -> None:
        for k in range(n):
            ay = 0.5 * math.sin(0.5 * k / hz)
            veh.set_setpoint(
                Setpoint(
                    velocity_ned_m_s=(V0[0], -math.cos(0.5 * k / hz), 0.0),
                    accel_ned_m_s2=(0.0, ay, 0.0),
                )
            )
            veh.step()

    return run


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints one line per case. Returns 0."""
    ap = argparse.ArgumentParser(prog="visavoid-sim bench vehicle", description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per case")
    ap.add_argument("--hz", type=float, default=120.0, help="physics rate, Hz")
    args = ap.parse_args(argv)
    n = max(1, round(args.seconds * args.hz))

    fdm = GTMaxFdm(HOME, args.hz)
    trim_flight(fdm, P0, V0, 0.0)

    def raw(k: int) -> None:
        for _ in range(k):
            fdm.run()

    hold = JSBSimVehicle(HOME, P0, V0, 0.0, physics_hz=args.hz)

    def hold_run(k: int) -> None:
        for _ in range(k):
            hold.step()

    cases = [
        ("jsbsim raw", raw),
        ("jsbsim hold", hold_run),
        (
            "jsbsim companion",
            _companion(JSBSimVehicle(HOME, P0, V0, 0.0, physics_hz=args.hz), args.hz),
        ),
        (
            "point_mass companion",
            _companion(PointMassVehicle(P0, V0, 0.0, physics_hz=args.hz), args.hz),
        ),
    ]
    print(
        f"vehicle benchmark: {args.seconds:g} s simulated at {args.hz:g} Hz ({n} steps), one core"
    )
    for name, fn in cases:
        wall = _time(fn, n)
        print(
            f"  {name:22s} {n / wall:10.0f} steps/s   {1e6 * wall / n:7.1f} us/step   "
            f"real-time factor {args.seconds / wall:7.0f}x"
        )
    return 0
