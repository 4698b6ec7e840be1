"""MAVSDK-Python's twelve example flows, in this project's words, against
``visavoid-sim serve ground_start --realtime`` (JSBSim, PX4 SITL's home) through MAVSDK
3.17.4's bundled mavsdk_server.

Each flow makes the calls its example makes, with the example's arguments (the goto and
orbit coordinates, the three mission items near PX4's home, the polygon fence around
home with its placeholder circle, a QGroundControl plan with rally points, the attitude
sequence), and then checks what the vehicle did. Where an example sleeps, the flow waits
for the state the sleep is meant to reach, with a deadline.

Default suite: the flows that need no long flight (firmware_version, geofence,
mission_import) share one served vehicle. The flights (offboard_attitude, do_orbit,
takeoff_and_land, telemetry_takeoff_and_land, the three offboard examples, goto,
mission) are ``-m slow``, to keep the default suite under ten minutes; the shim's own
tests of orbit and attitude offboard (``tests/unit/test_shim_services.py``) stay in it.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import socket
import warnings

import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    from mavsdk import System
    from mavsdk.action import OrbitYawBehavior
    from mavsdk.geofence import Circle, FenceType, GeofenceData, Point, Polygon
    from mavsdk.mission import MissionItem, MissionPlan
    from mavsdk.offboard import (
        Attitude,
        PositionNedYaw,
        VelocityBodyYawspeed,
        VelocityNedYaw,
    )
    from mavsdk.telemetry import FlightMode

from sim.vehicle.geodesy import LocalLevelMap
from tests.integration.test_serve import Serve
from tests.shim_helpers import first_async, free_port

pytestmark = [
    pytest.mark.filterwarnings("ignore::FutureWarning"),
    pytest.mark.filterwarnings("ignore:path is deprecated:DeprecationWarning"),
]

HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home
GEO = LocalLevelMap(*HOME)  # the vehicle's map (sim.vehicle.geodesy)


def _ne(lat: float, lon: float) -> tuple[float, float]:
    """(lat, lon) deg -> (north, east) m from PX4's home, through the vehicle's map."""
    n, e, _ = GEO.geodetic_to_ned(lat, lon, HOME[2])
    return n, e


async def _connected(grpc: int, udp: int) -> System:
    """Connect as the examples do, and wait for the health they wait for."""
    drone = System(port=grpc)
    await drone.connect(system_address=f"udpin://127.0.0.1:{udp}")
    await first_async(drone.core.connection_state(), lambda s: s.is_connected, 20.0)
    await first_async(
        drone.telemetry.health(),
        lambda h: h.is_global_position_ok and h.is_home_position_ok,
        20.0,
    )
    return drone


async def _pos(drone):
    return await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 5.0)


async def _up_to(drone, alt_m: float, timeout_s: float):
    return await first_async(
        drone.telemetry.position(), lambda p: p.relative_altitude_m > alt_m, timeout_s
    )


async def _landed(drone, timeout_s: float) -> bool:
    return await first_async(drone.telemetry.in_air(), lambda a: not a, timeout_s) is False


def _run(flows, timeout_s: float) -> dict:
    """Serve ground_start in real time, run each flow (async (drone, out)) in turn on
    one MAVSDK connection; returns what the flows stored."""
    udp, grpc = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    srv = Serve(["ground_start", "--realtime", "--offboard-port", "0",
                 "--offboard-to", f"127.0.0.1:{udp}", "--no-gcs", "--no-camera"])  # fmt: skip
    out: dict = {}

    async def main():
        drone = await _connected(grpc, udp)
        try:
            for flow in flows:
                await flow(drone, out)
        finally:
            drone._stop_mavsdk_server()

    try:
        srv.read_until("offboard link", 30.0)
        asyncio.run(asyncio.wait_for(main(), timeout_s))
    finally:
        rc, text, err = srv.stop(signal.SIGTERM)
        srv.kill()
    assert rc == 0, err
    out["serve_stdout"] = text
    return out


# ---- the flows --------------------------------------------------------------------


async def firmware_version(drone, out):
    out["version"] = await drone.info.get_version()


async def geofence(drone, out):
    home = await first_async(drone.telemetry.home(), lambda h: True, 5.0)
    lat, lon = home.latitude_deg, home.longitude_deg
    pts = [Point(lat - 0.0001, lon - 0.0001), Point(lat + 0.0001, lon - 0.0001),
           Point(lat + 0.0001, lon + 0.0001), Point(lat - 0.0001, lon + 0.0001)]  # fmt: skip
    polygon = Polygon(pts, FenceType.INCLUSION)
    circle = Circle(Point(0, 0), 0, FenceType.INCLUSION)  # the example's placeholder
    await drone.geofence.upload_geofence(GeofenceData([polygon], [circle]))
    out["fence"] = await drone.mission_raw.download_geofence()


def qgc_plan(path) -> None:
    """A QGroundControl plan file (its JSON format) near PX4's home: takeoff, three
    waypoints, return, and two rally points."""

    def item(seq, cmd, frame, params):
        return {"autoContinue": True, "command": cmd, "doJumpId": seq + 1, "frame": frame,
                "params": params, "type": "SimpleItem"}  # fmt: skip

    lat0, lon0 = HOME[0], HOME[1]
    items = [item(0, 22, 3, [0, 0, 0, None, lat0, lon0, 30])]
    for k, (dn, de) in enumerate(((0.0009, 0.0), (0.0009, -0.0006), (0.0, -0.0006))):
        items.append(item(k + 1, 16, 3, [0, 0, 0, None, lat0 + dn, lon0 + de, 30]))
    items.append(item(4, 20, 2, [0, 0, 0, 0, 0, 0, 0]))
    plan = {
        "fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "mission": {"cruiseSpeed": 15, "firmwareType": 12, "hoverSpeed": 5, "items": items,
                    "plannedHomePosition": [lat0, lon0, HOME[2]], "vehicleType": 2,
                    "version": 2, "globalPlanAltitudeMode": 1},
        "rallyPoints": {"points": [[lat0 - 0.0002, lon0 - 0.0003, 20],
                                   [lat0 + 0.001, lon0 - 0.0003, 20]], "version": 2},
    }  # fmt: skip
    path.write_text(json.dumps(plan))


def mission_import(plan_path):
    async def flow(drone, out):
        imported = await drone.mission_raw.import_qgroundcontrol_mission(str(plan_path))
        await drone.mission_raw.upload_mission(imported.mission_items)
        await drone.mission_raw.upload_rally_points(imported.rally_items)
        out["imported"] = imported
        out["mission_back"] = await drone.mission_raw.download_mission()
        out["rally_back"] = await drone.mission_raw.download_rallypoints()

    return flow


async def offboard_attitude(drone, out):
    await drone.action.arm()
    await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    out["att_mode"] = await first_async(
        drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0
    )
    await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.7))
    out["att_climb"] = await _up_to(drone, 3.0, 15.0)
    rolls = {}
    for roll in (30.0, -30.0):
        await drone.offboard.set_attitude(Attitude(roll, 0.0, 0.0, 0.6))
        rolls[roll] = await first_async(
            drone.telemetry.attitude_euler(), lambda a, r=roll: abs(a.roll_deg - r) < 3.0, 5.0
        )
    out["att_rolls"] = rolls
    await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
    out["att_level"] = await first_async(
        drone.telemetry.attitude_euler(), lambda a: abs(a.roll_deg) < 3.0, 5.0
    )
    await drone.offboard.stop()
    await drone.action.land()
    out["att_landed"] = await _landed(drone, 120.0)


async def do_orbit(drone, out):
    position = await first_async(drone.telemetry.position(), lambda p: True, 5.0)
    orbit_height = position.absolute_altitude_m + 10
    await drone.action.arm()
    await drone.action.takeoff()
    await _up_to(drone, 2.0, 30.0)
    await first_async(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 30.0)
    lat, lon = 47.398036222362471, 8.5450146439425509
    await drone.action.do_orbit(
        radius_m=10,
        velocity_ms=2,
        yaw_behavior=OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER,
        latitude_deg=lat,
        longitude_deg=lon,
        absolute_altitude_m=orbit_height,
    )
    cn, ce = _ne(lat, lon)

    def on_circle(pv) -> bool:
        p, v = pv.position, pv.velocity
        r = math.hypot(p.north_m - cn, p.east_m - ce)
        return abs(r - 10.0) < 0.7 and abs(math.hypot(v.north_m_s, v.east_m_s) - 2.0) < 0.3

    run = 0

    def settled(pv) -> bool:  # on the circle at speed for 2 s (past the approach's end)
        nonlocal run
        run = run + 1 if on_circle(pv) else 0
        return run >= 60

    out["orbit_on"] = await first_async(drone.telemetry.position_velocity_ned(), settled, 90.0)
    # the yaw turns to the centre at MPC_YAWRAUTO_MAX once the circle is reached
    for _ in range(40):
        pv = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 2.0)
        att = await first_async(drone.telemetry.attitude_euler(), lambda a: True, 2.0)
        to_c = math.degrees(math.atan2(ce - pv.position.east_m, cn - pv.position.north_m))
        if abs(math.remainder(att.yaw_deg - to_c, 360.0)) < 5.0:
            break
        await asyncio.sleep(0.25)
    samples = []
    for _ in range(10):  # a quarter of a turn or so
        pv = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 2.0)
        att = await first_async(drone.telemetry.attitude_euler(), lambda a: True, 2.0)
        samples.append((pv, att))
        await asyncio.sleep(0.5)
    out["orbit_samples"], out["orbit_centre"] = samples, (cn, ce)
    out["orbit_alt"] = await first_async(drone.telemetry.position(), lambda p: True, 2.0)
    await drone.action.return_to_launch()
    out["orbit_rtl"] = await first_async(
        drone.telemetry.flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5.0
    )


async def takeoff_and_land(drone, out):
    await drone.action.arm()
    await drone.action.takeoff()
    out["tl_hold"] = await first_async(
        drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 30.0
    )
    out["tl_alt"] = (
        await first_async(drone.telemetry.position(), lambda p: True, 2.0)
    ).relative_altitude_m
    await drone.action.land()
    out["tl_landed"] = await _landed(drone, 60.0)
    out["tl_disarmed"] = await first_async(drone.telemetry.armed(), lambda a: not a, 10.0) is False


async def telemetry_takeoff_and_land(drone, out):
    await drone.action.arm()
    await drone.action.set_takeoff_altitude(10.0)
    await drone.action.takeoff()
    out["ttl_alt"] = await _up_to(drone, 9.5, 30.0)
    await drone.action.land()
    out["ttl_landed"] = await _landed(drone, 90.0)


async def offboard_velocity_ned(drone, out):
    await drone.action.arm()
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
    await _up_to(drone, 3.0, 15.0)
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
    out["vn_yaw"] = await first_async(
        drone.telemetry.attitude_euler(), lambda a: abs(a.yaw_deg - 90.0) < 3.0, 15.0
    )
    await drone.offboard.set_velocity_ned(VelocityNedYaw(5.0, 0.0, 0.0, 90.0))
    out["vn_fwd"] = await first_async(
        drone.telemetry.velocity_ned(), lambda v: abs(v.north_m_s - 5.0) < 0.3, 10.0
    )
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.stop()
    await drone.action.land()
    out["vn_landed"] = await _landed(drone, 90.0)


async def offboard_position_ned(drone, out):
    await drone.action.arm()
    await drone.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    reached = []
    for target in ((0.0, 0.0, -5.0), (5.0, 0.0, -5.0), (5.0, 10.0, -5.0), (0.0, 0.0, -10.0)):
        await drone.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
        reached.append(await first_async(
            drone.telemetry.position_velocity_ned(),
            lambda pv, t=target: math.dist(
                (pv.position.north_m, pv.position.east_m, pv.position.down_m), t) < 0.5,
            30.0,
        ))  # fmt: skip
    out["pn_reached"] = reached
    await drone.offboard.stop()
    await drone.action.land()
    out["pn_landed"] = await _landed(drone, 90.0)


async def offboard_velocity_body(drone, out):
    await drone.action.arm()
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, -1.0, 60.0))
    await _up_to(drone, 3.0, 15.0)
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(5.0, 0.0, 0.0, 30.0))
    out["vb_speed"] = await first_async(
        drone.telemetry.velocity_ned(),
        lambda v: abs(math.hypot(v.north_m_s, v.east_m_s) - 5.0) < 0.4,
        15.0,
    )
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.stop()
    await drone.action.land()
    out["vb_landed"] = await _landed(drone, 90.0)


async def goto(drone, out):
    home = await first_async(drone.telemetry.home(), lambda h: True, 5.0)
    await drone.action.arm()
    await drone.action.takeoff()
    await _up_to(drone, 2.0, 30.0)
    await first_async(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 30.0)
    await drone.action.goto_location(47.397606, 8.543060, home.absolute_altitude_m + 20.0, 0)
    tn, te = _ne(47.397606, 8.543060)
    out["goto_at"] = await first_async(
        drone.telemetry.position_velocity_ned(),
        lambda pv: (
            math.hypot(pv.position.north_m - tn, pv.position.east_m - te) < 1.0
            and abs(pv.position.down_m + 20.0) < 1.0
        ),
        120.0,
    )


async def mission(drone, out):
    def item(lat, lon):
        nan = float("nan")
        return MissionItem(lat, lon, 25, 10, True, nan, nan, MissionItem.CameraAction.NONE,
                           nan, nan, nan, nan, nan, MissionItem.VehicleAction.NONE)  # fmt: skip

    plan = MissionPlan([item(47.398039859999997, 8.5455725400000002),
                        item(47.398036222362471, 8.5450146439425509),
                        item(47.397825620791885, 8.5450092830163271)])  # fmt: skip
    await drone.mission.set_return_to_launch_after_mission(True)
    await drone.mission.upload_mission(plan)
    await drone.action.arm()
    await drone.mission.start_mission()
    out["mis_progress"] = await first_async(
        drone.mission.mission_progress(), lambda p: p.current == p.total == 3, 120.0
    )
    await first_async(drone.telemetry.in_air(), lambda a: a, 5.0)
    out["mis_landed"] = await _landed(drone, 240.0)
    out["mis_end"] = await _pos(drone)


# ---- the tests --------------------------------------------------------------------


def test_examples_firmware_version_geofence_and_mission_import(tmp_path):
    plan = tmp_path / "example-mission.plan"
    qgc_plan(plan)
    out = _run([firmware_version, geofence, mission_import(plan)], 90.0)
    v = out["version"]
    assert (v.flight_sw_major, v.flight_sw_minor) == (1, 15)
    fence = out["fence"]
    assert [it.command for it in fence] == [5001] * 4 + [5003]
    assert all(it.mission_type == 1 for it in fence)
    assert {round(it.x * 1e-7, 4) for it in fence[:4]} == {
        round(HOME[0] - 0.0001, 4),
        round(HOME[0] + 0.0001, 4),
    }
    imported = out["imported"]
    assert len(imported.mission_items) == len(out["mission_back"]) >= 5
    rally = out["rally_back"]
    assert len(rally) == 2 and all(it.command == 5100 and it.mission_type == 2 for it in rally)
    assert rally[0].x == round((HOME[0] - 0.0002) * 1e7)


@pytest.mark.slow
def test_example_offboard_attitude_rolls_both_ways_and_lands(tmp_path):
    out = _run([offboard_attitude], 150.0)
    assert out["att_mode"] == FlightMode.OFFBOARD
    assert out["att_climb"].relative_altitude_m > 3.0
    assert set(out["att_rolls"]) == {30.0, -30.0} and all(out["att_rolls"].values())
    assert out["att_level"] is not None and out["att_landed"]


@pytest.mark.slow
def test_example_do_orbit_flies_px4s_orbit_facing_the_centre(tmp_path):
    out = _run([do_orbit], 150.0)
    assert out["orbit_on"] is not None
    cn, ce = out["orbit_centre"]
    for pv, att in out["orbit_samples"]:
        p, v = pv.position, pv.velocity
        assert abs(math.hypot(p.north_m - cn, p.east_m - ce) - 10.0) < 1.0
        assert abs(math.hypot(v.north_m_s, v.east_m_s) - 2.0) < 0.4
        to_centre = math.degrees(math.atan2(ce - p.east_m, cn - p.north_m))
        assert abs(math.remainder(att.yaw_deg - to_centre, 360.0)) < 8.0
    assert abs(out["orbit_alt"].relative_altitude_m - 10.0) < 1.0
    assert out["orbit_rtl"] == FlightMode.RETURN_TO_LAUNCH


@pytest.mark.slow
def test_examples_takeoff_and_land_and_telemetry_takeoff_and_land(tmp_path):
    out = _run([takeoff_and_land, telemetry_takeoff_and_land], 300.0)
    assert out["tl_hold"] == FlightMode.HOLD and abs(out["tl_alt"] - 2.5) < 0.6
    assert out["tl_landed"] and out["tl_disarmed"]
    assert out["ttl_alt"] is not None and out["ttl_landed"]


@pytest.mark.slow
def test_examples_offboard_velocity_ned_position_ned_velocity_body(tmp_path):
    out = _run([offboard_velocity_ned, offboard_position_ned, offboard_velocity_body], 500.0)
    assert out["vn_yaw"] is not None and out["vn_fwd"] is not None and out["vn_landed"]
    assert all(out["pn_reached"]) and out["pn_landed"]
    assert out["vb_speed"] is not None and out["vb_landed"]


@pytest.mark.slow
def test_examples_goto_and_mission_near_px4s_home(tmp_path):
    out = _run([goto, mission], 600.0)
    assert out["goto_at"] is not None
    assert out["mis_progress"].total == 3 and out["mis_landed"]
    p = out["mis_end"].position
    assert math.hypot(p.north_m, p.east_m) < 1.0  # returned home after the mission
