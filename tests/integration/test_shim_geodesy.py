"""One geodetic map: what the shim reports in latitude/longitude is JSBSim's own position.

The shim flies the JSBSim rotorcraft in process (sim clock stepped directly, messages
collected in a sink) on a DO_REPOSITION about 2 km from home at 20 m/s. Every
GLOBAL_POSITION_INT along the way is compared with JSBSim's ``position/lat-geod-deg``,
``position/long-gc-deg`` and ``position/h-sl-meters`` at the same step, and the
reposition's target latitude/longitude with where JSBSim ends up. (The shim's former
spherical flat-earth map was off by about 3 m at 2 km here.)"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from sim.autopilot.shim import AutopilotShim, ShimConfig
from sim.scenarios.scenario import PX4_SITL_HOME
from sim.vehicle.geodesy import LocalLevelMap
from sim.vehicle.jsbsim_model import JSBSimVehicle
from tests.shim_helpers import MessageSink

#: the reposition target: 0.015 deg north and east of PX4 SITL's home, ~2.0 km away
D_DEG = 0.015
HEIGHT_M = 30.0


@pytest.fixture(scope="module")
def flight():
    home = PX4_SITL_HOME
    veh = JSBSimVehicle(home=home, position_ned_m=(0.0, 0.0, -HEIGHT_M), airborne=True)
    sink = MessageSink()
    shim = AutopilotShim(veh, ShimConfig(home=home), {"offboard": sink}, airborne_start=True)
    jsb = veh.fdm.fdm
    lat_t, lon_t = home.lat_deg + D_DEG, home.lon_deg + D_DEG
    shim.handle(
        "offboard",
        mavlink2.MAVLink_command_int_message(
            1, 1, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, px4.MAV_CMD_DO_REPOSITION, 0, 0,
            20.0, 0, 0, math.nan, round(lat_t * 1e7), round(lon_t * 1e7), HEIGHT_M,
        ),
    )  # fmt: skip
    assert sink.msgs[-1].get_type() == "COMMAND_ACK"
    assert sink.msgs[-1].result == px4.MAV_RESULT_ACCEPTED
    samples = []  # (GLOBAL_POSITION_INT, JSBSim lat deg, lon deg, h m, shim's float lat/lon)
    for _ in range(round(150.0 * veh.physics_hz)):
        n = len(sink.msgs)
        shim.before_step()
        truth = veh.step()
        shim.after_step(truth)
        for m in sink.msgs[n:]:
            if m.get_type() == "GLOBAL_POSITION_INT":
                samples.append(
                    (
                        m,
                        jsb.get_property_value("position/lat-geod-deg"),
                        jsb.get_property_value("position/long-gc-deg"),
                        jsb.get_property_value("position/h-sl-meters"),
                        shim.ned_to_geodetic(truth.position_ned_m),
                    )
                )
    end = (
        jsb.get_property_value("position/lat-geod-deg"),
        jsb.get_property_value("position/long-gc-deg"),
    )
    return shim, veh, samples, (lat_t, lon_t), end


def _err_m(m: LocalLevelMap, lat_a, lon_a, lat_b, lon_b) -> float:
    dn = math.radians(lat_a - lat_b) * m.north_radius_m
    de = math.radians(lon_a - lon_b) * m.east_radius_m
    return math.hypot(dn, de)


def test_global_position_int_is_jsbsims_geodetic_position_to_1_cm_over_2_km(flight):
    shim, veh, samples, _target, _end = flight
    m = shim.map
    fm = veh.fdm.map  # the FDM reads JSBSim's position through the same map
    assert (m.north_radius_m, m.east_radius_m, m.h0_m) == (
        fm.north_radius_m,
        fm.east_radius_m,
        fm.h0_m,
    )
    p = veh.truth().position_ned_m
    assert math.hypot(float(p[0]), float(p[1])) > 1950.0  # the flight went ~2 km
    assert len(samples) > 5000  # 50 Hz all the way
    worst = max(_err_m(m, g.lat * 1e-7, g.lon * 1e-7, la, lo) for g, la, lo, _h, _f in samples)
    # degE7 rounding alone is up to ~0.7 cm here (0.56 cm north, 0.38 cm east)
    assert worst < 0.01, f"GLOBAL_POSITION_INT off JSBSim by {worst * 100:.3f} cm"
    # before the rounding, the shim's map is JSBSim's exactly (floating point)
    worst_f = max(_err_m(m, f[0], f[1], la, lo) for _g, la, lo, _h, f in samples)
    assert worst_f < 1e-6, worst_f
    worst_h = max(abs(g.alt * 1e-3 - h) for g, _la, _lo, h, _f in samples)
    assert worst_h < 0.002, worst_h


def test_reposition_target_is_where_jsbsim_arrives(flight):
    shim, _veh, _samples, (lat_t, lon_t), (lat, lon) = flight
    assert shim.mode == px4.AUTO_LOITER
    # degE7 target, flown to by the position loop: within centimetres of JSBSim's lat/lon
    assert _err_m(shim.map, lat, lon, lat_t, lon_t) < 0.05


def test_the_map_round_trips_about_home():
    home = PX4_SITL_HOME
    m = LocalLevelMap.about(home)
    lat, lon, h = m.ned_to_geodetic(1500.0, -1200.0, -40.0)
    assert h == pytest.approx(home.alt_m + 40.0)
    assert m.geodetic_to_ned(lat, lon, h) == pytest.approx((1500.0, -1200.0, -40.0), abs=1e-6)
    assert m.ned_to_geodetic(0.0, 0.0, 0.0) == (home.lat_deg, home.lon_deg, home.alt_m)
    # WGS-84 at 47.4 deg: a degree of latitude is ~111.2 km, of longitude ~75.5 km
    assert math.radians(1.0) * m.north_radius_m == pytest.approx(111_200.0, rel=1e-3)
    assert math.radians(1.0) * m.east_radius_m == pytest.approx(75_490.0, rel=1e-3)
