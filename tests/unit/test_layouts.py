"""Random obstacle layouts (sim/scenarios/layouts.py): the family, the clean-path witness, seeds."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.layouts import LayoutFamily, Route, clean_path_witness, route_of, write_layouts
from sim.scenarios.scenario import load_scenario


def _route() -> Route:
    return route_of("paper")[0]


def test_the_papers_route_and_mission_limits():
    r = _route()
    np.testing.assert_allclose(r.start_m, np.array([200.0, 0.0, -400.0]) * FT_TO_M)
    np.testing.assert_allclose(r.waypoint_m, np.array([1800.0, 0.0, -400.0]) * FT_TO_M)
    assert r.clearance_m == pytest.approx(110.0 * FT_TO_M)
    assert r.cruise_m_s == pytest.approx(50.0 * FT_TO_M)


@pytest.mark.parametrize("any_heading", [False, True])
def test_layouts_are_of_the_family_deterministic_and_load(tmp_path, any_heading):
    fam = LayoutFamily()
    a = write_layouts("paper", 12, 7, tmp_path / "a", fam, any_heading=any_heading)
    b = write_layouts("paper", 12, 7, tmp_path / "b", fam, any_heading=any_heading)
    assert [p.read_text() for p in a] == [p.read_text().replace("/b/", "/a/") for p in b]
    counts = set()
    for path in a:
        sc = load_scenario(path)  # every layout is a valid scenario
        start = np.array(sc.start.position_ned_m)
        mission = tomllib.loads(sc.mission.read_text())
        wp = np.array(mission["waypoints"][0]["position_ft"], float) * FT_TO_M
        axis = (wp - start) / np.linalg.norm(wp - start)
        L = float(np.linalg.norm(wp - start))
        counts.add(len(sc.obstacles))
        assert fam.n_min <= len(sc.obstacles) <= fam.n_max
        centres = []
        for ob in sc.obstacles:
            r_ft = ob.radius_m / FT_TO_M
            assert fam.radius_min_ft <= r_ft <= fam.radius_max_ft, ob
            rel = ob.position_ned_m - start
            along = float(rel @ axis)
            off = float(np.linalg.norm(rel - along * axis))
            assert fam.along_min * L <= along <= fam.along_max * L + 1e-6, (ob.name, along / L)
            assert off <= (fam.off_route_ft + r_ft) * FT_TO_M + 1e-6, (ob.name, off)
            centres.append(ob.position_ned_m)
        route = Route(start, wp, 50 * FT_TO_M, 110 * FT_TO_M, 4.0)
        radii = np.array([ob.radius_m for ob in sc.obstacles])
        assert clean_path_witness(route, np.array(centres), radii) is not None, path.name
        assert "min_realtime_factor" not in sc.pass_criteria
        if any_heading:
            assert abs(math.degrees(math.atan2(axis[1], axis[0]))) > 1e-6 or len(a) == 1
    assert len(counts) >= 3, "the sphere counts do not vary"
    # DIR/*.toml are the layouts alone (a turned layout's mission lives in DIR/missions)
    assert sorted((tmp_path / "a").glob("*.toml")) == sorted(a)


def test_the_witness_finds_the_obvious_path_and_refuses_a_blocked_waypoint():
    r = _route()
    L = r.length_m
    ax = (r.waypoint_m - r.start_m) / L
    beside = r.start_m + 0.5 * L * ax + np.array([0.0, 60.0, 0.0])  # 60 m beside the route
    w = clean_path_witness(r, beside[None], np.array([5.0]))
    assert w is not None and w[1] == 0.0, "a sphere far beside the route needs no offset"
    on = r.start_m + 0.5 * L * ax  # on the route, half way: an offset of d + margin
    w = clean_path_witness(r, on[None], np.array([5.0]))
    assert w is not None and w[1] >= r.clearance_m - 1e-9
    # on the route at 85 %: 33.5 m aside and back on the route 73 m later (4.8 s) asks
    # for more than the witness's half of the 4 m/s² limit: no clean path reaches the
    # waypoint, and the generator would not keep the layout
    late = r.start_m + 0.85 * L * ax
    assert clean_path_witness(r, late[None], np.array([5.0])) is None
