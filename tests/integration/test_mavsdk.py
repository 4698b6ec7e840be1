"""MAVSDK-Python (mavsdk 3.17.4 with its bundled mavsdk_server) flies ``serve``.

It connects to the running ``visavoid-sim serve`` (JSBSim vehicle, real time) on the
offboard link, arms, starts offboard with ``set_velocity_ned`` and then
``set_acceleration_ned``, and reads flight mode and position/velocity NED back.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import warnings

import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)  # the package's rename notice
    from mavsdk import System
    from mavsdk.offboard import AccelerationNed, VelocityNedYaw
    from mavsdk.telemetry import FlightMode

from tests.integration.test_serve import Serve
from tests.shim_helpers import first_async, free_port, write_scenario

# mavsdk 3.17.4 itself: a rename notice on import, importlib.resources.path() on start
pytestmark = [
    pytest.mark.filterwarnings("ignore::FutureWarning"),
    pytest.mark.filterwarnings("ignore:path is deprecated:DeprecationWarning"),
]


async def _sim_sleep(drone, dt_s: float, deadline_s: float = 60.0) -> None:
    """Wait for dt_s (s) of the vehicle's clock (ODOMETRY time_usec): a busy machine runs
    the real-time sim slower than the wall clock, so asyncio.sleep would be too short."""
    t0 = (await first_async(drone.telemetry.odometry(), lambda o: True, 10.0)).time_usec
    t1 = t0 + round(dt_s * 1e6)
    await first_async(drone.telemetry.odometry(), lambda o: o.time_usec >= t1, deadline_s)


async def _fly(udp_port: int, grpc_port: int) -> dict:
    drone = System(port=grpc_port)
    out: dict = {}
    try:
        await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")
        await first_async(drone.core.connection_state(), lambda s: s.is_connected, 15.0)
        await drone.action.arm()
        out["armed"] = await first_async(drone.telemetry.armed(), lambda a: a, 5.0)
        pv = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 5.0)
        out["start"] = pv
        await drone.offboard.set_velocity_ned(VelocityNedYaw(3.0, 1.5, 0.0, 0.0))
        await drone.offboard.start()
        out["mode_vel"] = await first_async(
            drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0
        )
        await _sim_sleep(drone, 4.0)
        out["vel"] = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 2.0)
        await drone.offboard.set_acceleration_ned(AccelerationNed(0.0, -0.8, 0.0))
        await _sim_sleep(drone, 2.5)
        out["acc"] = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 2.0)
        out["mode_acc"] = await first_async(drone.telemetry.flight_mode(), lambda m: True, 2.0)
        await drone.offboard.stop()
        out["mode_stop"] = await first_async(
            drone.telemetry.flight_mode(), lambda m: m != FlightMode.OFFBOARD, 5.0
        )
    finally:
        drone._stop_mavsdk_server()
    return out


def test_mavsdk_arms_flies_offboard_velocity_and_acceleration(tmp_path):
    path = write_scenario(tmp_path, model="jsbsim", velocity_m_s=(0.0, 0.0, 0.0))
    udp = free_port(socket.SOCK_DGRAM)
    grpc = free_port(socket.SOCK_STREAM)
    srv = Serve(
        [
            str(path),
            "--realtime",
            "--offboard-port",
            "0",
            "--offboard-to",
            f"127.0.0.1:{udp}",
            "--no-gcs",
            "--no-camera",
        ]
    )
    try:
        srv.read_until("offboard link", 20.0)
        out = asyncio.run(asyncio.wait_for(_fly(udp, grpc), 180.0))
    finally:
        rc, text, err = srv.stop(signal.SIGTERM)
        srv.kill()
    assert rc == 0, err
    assert out["armed"] is True
    assert out["mode_vel"] == FlightMode.OFFBOARD
    v = out["vel"].velocity
    assert abs(v.north_m_s - 3.0) < 0.3 and abs(v.east_m_s - 1.5) < 0.3 and abs(v.down_m_s) < 0.3
    # moved along the commanded velocity
    p0, p1 = out["start"].position, out["vel"].position
    assert p1.north_m - p0.north_m > 6.0 and p1.east_m - p0.east_m > 3.0
    # acceleration-only: east velocity falls by 0.8 m/s^2 x 2.5 s = 2 m/s (less the
    # vehicle's lag of a few tenths of a second), north holds
    va = out["acc"].velocity
    assert out["mode_acc"] == FlightMode.OFFBOARD
    dv_east = va.east_m_s - v.east_m_s
    assert -2.3 < dv_east < -1.5, dv_east
    assert abs(va.north_m_s - v.north_m_s) < 0.6
    # offboard.stop() puts PX4 in Hold
    assert out["mode_stop"] == FlightMode.HOLD
    assert "setpoints accepted" in text


async def _mission(udp_port: int, grpc_port: int, lat0: float, lon0: float) -> dict:
    from mavsdk.mission import MissionItem, MissionPlan

    from sim.vehicle.geodesy import LocalLevelMap

    geo = LocalLevelMap(lat0, lon0, 100.0)  # the vehicle's map (home alt_m in shim_helpers)

    def item(north_m: float, east_m: float, speed_m_s: float) -> MissionItem:
        lat, lon, _ = geo.ned_to_geodetic(north_m, east_m, 0.0)
        nan = float("nan")
        return MissionItem(
            lat, lon, 20.0, speed_m_s, True, nan, nan, MissionItem.CameraAction.NONE,
            nan, nan, 1.0, nan, nan, MissionItem.VehicleAction.NONE,
        )  # fmt: skip

    drone = System(port=grpc_port)
    out: dict = {}
    try:
        await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")
        await first_async(drone.core.connection_state(), lambda s: s.is_connected, 15.0)
        plan = MissionPlan([item(25.0, 0.0, 5.0), item(25.0, 20.0, 3.0)])
        await drone.mission.upload_mission(plan)
        out["downloaded"] = await drone.mission.download_mission()
        await drone.mission.start_mission()
        out["mode"] = await first_async(
            drone.telemetry.flight_mode(), lambda m: m == FlightMode.MISSION, 5.0
        )
        out["progress"] = await first_async(
            drone.mission.mission_progress(), lambda p: p.current == p.total, 120.0
        )
        out["finished"] = await drone.mission.is_mission_finished()
        out["pos"] = await first_async(drone.telemetry.position_velocity_ned(), lambda p: True, 2.0)
    finally:
        drone._stop_mavsdk_server()
    return out


def test_mavsdk_uploads_and_flies_a_mission(tmp_path):
    """MAVSDK's mission plugin: upload (with its DO_CHANGE_SPEED items), download it
    back, start it, follow its progress to the end; the vehicle ends at the last point."""
    path = write_scenario(tmp_path, model="point_mass", position_m=(0.0, 0.0, -20.0))
    udp = free_port(socket.SOCK_DGRAM)
    grpc = free_port(socket.SOCK_STREAM)
    srv = Serve([str(path), "--realtime", "--speed", "3", "--offboard-port", "0",
                 "--offboard-to", f"127.0.0.1:{udp}", "--no-gcs", "--no-camera"])  # fmt: skip
    try:
        srv.read_until("offboard link", 20.0)
        out = asyncio.run(asyncio.wait_for(_mission(udp, grpc, 32.3589, -84.9485), 180.0))
    finally:
        rc, _, err = srv.stop(signal.SIGTERM)
        srv.kill()
    assert rc == 0, err
    items = out["downloaded"].mission_items
    assert len(items) == 2 and items[1].speed_m_s == pytest.approx(3.0)
    assert out["mode"] == FlightMode.MISSION
    assert out["progress"].total == 2 and out["finished"]
    p = out["pos"].position
    assert (p.north_m, p.east_m, p.down_m) == pytest.approx((25.0, 20.0, -20.0), abs=1.0)
