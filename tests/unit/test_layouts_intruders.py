"""The random-intruder family (sim/scenarios/layouts.py, issue 21): seeded, of the family, each
one seen in time, on a near-collision course, with a clean path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.camera.in_loop import mount_R_BC
from sim.camera.render import Calibration
from sim.scenarios.layouts import (
    Intruder,
    IntruderFamily,
    clean_path_witness,
    clean_path_witness_moving,
    intruder_in_view,
    main,
    route_of,
    write_intruders,
)
from sim.scenarios.scenario import SCENARIO_DIR, load_scenario

WIDE = (SCENARIO_DIR.parent / "data" / "cameras" / "wide_640x480.yaml").resolve()


def test_intruders_are_deterministic_of_the_family_and_load(tmp_path):
    fam = IntruderFamily()
    a = write_intruders("paper", 15, 5, tmp_path / "a", fam)
    b = write_intruders("paper", 15, 5, tmp_path / "b", fam)
    assert [p.read_text() for p in a] == [p.read_text() for p in b]  # same seed, same files
    c = write_intruders("paper", 3, 6, tmp_path / "c", fam)
    assert [p.read_text() for p in c] != [p.read_text() for p in a[:3]]
    route, _ = route_of("paper")
    U, T_leg = route.cruise_m_s, route.length_m / route.cruise_m_s
    x = (route.waypoint_m - route.start_m) / route.length_m
    sc0 = load_scenario("paper")
    cal, R_BC = Calibration.from_file(WIDE), mount_R_BC(sc0.camera)
    n_static, headings = set(), []
    for path in a:
        sc = load_scenario(path)
        it, statics = sc.obstacles[0], sc.obstacles[1:]
        assert it.name == "intruder" and it.moving and not any(s.moving for s in statics)
        assert it.radius_m == pytest.approx(fam.radius_ft * FT_TO_M, abs=1e-4)
        v = it.velocity_ned_m_s
        assert np.linalg.norm(v) <= fam.speed_max_ft_s * FT_TO_M + 1e-3
        gamma = math.degrees(math.asin(-v[2] / np.linalg.norm(v)))
        assert abs(gamma) <= fam.gamma_max_deg + 1e-3
        headings.append(math.degrees(math.atan2(v[1], v[0])) % 360.0)
        # the unavoided path's closest approach: within the family's offset and times
        r0, v_rel = it.position_ned_m - route.start_m, v - U * x
        t_cpa = -float(r0 @ v_rel) / float(v_rel @ v_rel)
        miss = float(np.linalg.norm(r0 + t_cpa * v_rel))
        assert miss <= fam.cpa_offset_max_ft * FT_TO_M + 1e-3, path.name
        assert fam.cpa_min * T_leg - 1e-3 <= t_cpa <= fam.cpa_max * T_leg + 1e-3, path.name
        drawn = Intruder(it.position_ned_m, v, it.radius_m, miss, t_cpa)
        lo, hi = t_cpa - fam.see_before_s, t_cpa - fam.late_s
        assert intruder_in_view(route, cal, R_BC, drawn, lo, hi), path.name
        n_static.add(len(statics))
        assert fam.n_static_min <= len(statics) <= fam.n_static_max
        centres = np.array([o.position_ned_m for o in sc.obstacles])
        vels = np.array([o.velocity_ned_m_s for o in sc.obstacles])
        radii = np.array([o.radius_m for o in sc.obstacles])
        assert clean_path_witness_moving(route, centres, radii, vels) is not None
        assert "min_realtime_factor" not in sc.pass_criteria
        # rendered with the camera the mission (missions/moving.toml) believes in
        assert sc.camera.calibration.resolve() == WIDE
        assert sc.mission is not None and sc.mission.name == "moving.toml"
    assert len(n_static) >= 2, "the static sphere counts do not vary"
    assert np.ptp(headings) > 90.0, "the headings do not vary"
    assert sorted((tmp_path / "a").glob("*.toml")) == sorted(a)


def test_the_moving_witness_is_the_static_one_for_static_spheres_and_sees_a_mover():
    route, _ = route_of("paper")
    L = route.length_m
    ax = (route.waypoint_m - route.start_m) / L
    on = route.start_m + 0.5 * L * ax
    w_static = clean_path_witness(route, on[None], np.array([5.0]))
    w_moving = clean_path_witness_moving(route, on[None], np.array([5.0]), np.zeros((1, 3)))
    assert w_moving == w_static
    # a sphere that starts on the route half way but leaves it sideways at 20 m/s is
    # long gone when the vehicle gets there: the straight route is clean
    fast = clean_path_witness_moving(route, on[None], np.array([5.0]), np.array([[0, 20, 0]]))
    assert fast == (0.0, 0.0)
    # one that arrives there, crossing, just when the vehicle does needs an offset
    t_meet = 0.5 * L / route.cruise_m_s
    crossing = on - t_meet * np.array([0.0, 10.0, 0.0])
    w = clean_path_witness_moving(route, crossing[None], np.array([5.0]), np.array([[0, 10, 0]]))
    assert w is not None and w[1] > 0.0


def test_layouts_cli_intruders(tmp_path, capsys):
    assert main(["intruders", "--n", "2", "--seed", "1", "--out", str(tmp_path / "i")]) == 0
    assert "2 intruder scenarios" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "i").glob("*.toml")) == [
        "intruder_0000.toml",
        "intruder_0001.toml",
    ]
    assert main(["intruders", "--n", "0", "--seed", "1", "--out", str(tmp_path / "j")]) == 2
    # a base whose first avoiding leg is not flown from the start is refused
    assert main(["intruders", "--n", "1", "--seed", "1", "--out", str(tmp_path / "k"),
                 "--base", "ground_start"]) == 2  # fmt: skip
