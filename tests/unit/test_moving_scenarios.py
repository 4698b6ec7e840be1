"""The five moving-obstacle scenarios (issue 21) as geometry: each loads, has the pass
criteria asked for, is on or near a collision course without avoidance, is in view early
enough, and (mixed) has a clean path. Their flights belong to the integration tests."""

from __future__ import annotations

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.camera.in_loop import mount_R_BC
from sim.camera.render import Calibration
from sim.scenarios.layouts import Intruder, clean_path_witness_moving, intruder_in_view, route_of
from sim.scenarios.scenario import SCENARIO_DIR, load_scenario

#: scenario -> the unavoided closest approach of its moving obstacle (ft), computed here
MOVING = {
    "crossing_right": 0.0,
    "head_on": 20.0,
    "overtaking": 10.0,
    "descending_intruder": 0.0,
    "mixed": 0.0,
}


def test_the_moving_mission_estimates_velocities_on_the_scenarios_camera():
    from visavoid.companion.mission import load_mission

    m = load_mission(SCENARIO_DIR / "missions" / "moving.toml")
    assert m.avoidance.obstacle_motion == "constant_velocity"
    for name in MOVING:
        assert load_scenario(name).camera.calibration.resolve() == m.calibration, name


@pytest.mark.parametrize("name", sorted(MOVING))
def test_moving_scenario_geometry(name):
    sc = load_scenario(name)
    assert sc.mission is not None and sc.mission.name == "moving.toml"
    pc = sc.pass_criteria
    assert pc["min_separation_m"] == pytest.approx(100 * FT_TO_M)
    assert pc["waypoint_miss_m"] == pytest.approx(5 * FT_TO_M)
    np.testing.assert_allclose(sc.start.position_ned_m, np.array([200, 0, -400]) * FT_TO_M)
    np.testing.assert_allclose(sc.start.velocity_ned_m_s, np.array([50, 0, 0]) * FT_TO_M)
    route, _ = route_of(name)
    U = route.cruise_m_s
    x = (route.waypoint_m - route.start_m) / route.length_m
    movers = [o for o in sc.obstacles if o.moving]
    assert len(movers) == 1
    ob = movers[0]
    r0, v_rel = ob.position_ned_m - route.start_m, ob.velocity_ned_m_s - U * x
    t_cpa = -float(r0 @ v_rel) / float(v_rel @ v_rel)
    miss_ft = float(np.linalg.norm(r0 + t_cpa * v_rel)) / FT_TO_M
    assert miss_ft == pytest.approx(MOVING[name], abs=0.1)
    assert miss_ft < 100.0  # on or near a collision course without avoidance
    assert 0.3 * 32.0 <= t_cpa <= 0.8 * 32.0  # mid-leg (the leg is 32 s)
    cal, R_BC = Calibration.from_file(sc.camera.calibration), mount_R_BC(sc.camera)
    it = Intruder(ob.position_ned_m, ob.velocity_ned_m_s, ob.radius_m, miss_ft, t_cpa)
    # its whole disc in view from the start until at least 6 s before the meeting
    assert intruder_in_view(route, cal, R_BC, it, 0.0, t_cpa - 6.0), name
    centres = np.array([o.position_ned_m for o in sc.obstacles])
    vels = np.array([o.velocity_ned_m_s for o in sc.obstacles])
    radii = np.array([o.radius_m for o in sc.obstacles])
    assert clean_path_witness_moving(route, centres, radii, vels) is not None, name
    if name == "mixed":
        assert sum(not o.moving for o in sc.obstacles) == 2


def test_an_exact_90_degree_collision_course_at_30_ft_s_is_out_of_the_default_view():
    """Why the moving scenarios fly the wide camera: on crossing_right's collision course
    the bearing is atan(30/50) = 31 deg, beyond the default camera's 30 deg half-width."""
    sc = load_scenario("crossing_right")
    route, _ = route_of("crossing_right")
    R_BC = mount_R_BC(sc.camera)
    narrow = Calibration.from_file(
        SCENARIO_DIR.parent / "data" / "cameras" / "default_640x480.yaml"
    )
    wide = Calibration.from_file(sc.camera.calibration)
    ob = sc.obstacles[0]
    exact = Intruder(ob.position_ned_m, ob.velocity_ned_m_s, ob.radius_m, 0.0, 16.0)
    assert not intruder_in_view(route, narrow, R_BC, exact, 0.0, 10.0)
    assert intruder_in_view(route, wide, R_BC, exact, 0.0, 10.0)
