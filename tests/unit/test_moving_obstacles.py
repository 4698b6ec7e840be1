"""Moving obstacles, simulator side (issue 21): the scenario schema, the renderer at each
frame's capture time, the truth log and the metrics against a moving centre."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavlink_bridge.rotations import euler_to_quat
from mavlink_bridge.units import FT_TO_M
from sim.camera.in_loop import SimCamera
from sim.flights.fly_serve import write_obstacles
from sim.flights.metrics import compute_metrics, read_obstacles
from sim.scenarios.scenario import SCENARIO_DIR, ScenarioError, load_scenario
from sim.vehicle.base import VehicleTruth

CAL = SCENARIO_DIR.parent / "data" / "cameras" / "default_640x480.yaml"

BASE = f"""
name = "mover"
mission = "{(SCENARIO_DIR / "missions" / "paper.toml").as_posix()}"
[vehicle]
model = "point_mass"
[start]
position_ft = [200.0, 0.0, -400.0]
velocity_ft_s = [50.0, 0.0, 0.0]
[camera]
calibration = "{CAL.as_posix()}"
noise_px = 0.0
[pass]
min_separation_ft = 100.0
"""


def _scenario(tmp_path, obstacles: str, extra: str = ""):
    p = tmp_path / "s.toml"
    p.write_text(BASE + extra + obstacles)
    return load_scenario(p)


MOVER = """
[[obstacles]]
name = "intruder"
position_ft = [1000.0, 440.0, -400.0]
radius_ft = 20.0
velocity_ft_s = [0.0, -30.0, 5.0]
"""

# ---- schema ---------------------------------------------------------------------------


def test_a_moving_obstacle_loads_in_si_and_moves_at_constant_velocity(tmp_path):
    sc = _scenario(tmp_path, MOVER)
    ob = sc.obstacles[0]
    assert ob.moving
    np.testing.assert_allclose(ob.velocity_ned_m_s, np.array([0.0, -30.0, 5.0]) * FT_TO_M)
    np.testing.assert_allclose(ob.position_at(0.0), np.array([1000, 440, -400]) * FT_TO_M)
    np.testing.assert_allclose(ob.position_at(2.0), np.array([1000, 380, -390]) * FT_TO_M)
    P = ob.position_at(np.array([0.0, 1.0, 2.0]))
    assert P.shape == (3, 3)
    np.testing.assert_allclose(P[2], ob.position_at(2.0))
    si = _scenario(
        tmp_path,
        MOVER.replace("velocity_ft_s = [0.0, -30.0, 5.0]", "velocity_m_s = [0.0, -9.144, 1.524]"),
    )
    np.testing.assert_allclose(si.obstacles[0].velocity_ned_m_s, ob.velocity_ned_m_s)


def test_without_velocity_a_sphere_is_exactly_static():
    sc = load_scenario("paper")
    for ob in sc.obstacles:
        assert not ob.moving
        assert np.array_equal(ob.velocity_ned_m_s, np.zeros(3))
        for t in (0.0, 17.3, 1e6):
            assert np.array_equal(ob.position_at(t), ob.position_ned_m)  # bit for bit
        assert np.array_equal(ob.position_at(np.array([0.0, 40.0]))[1], ob.position_ned_m)


@pytest.mark.parametrize(
    ("velocity", "match"),
    [
        ("velocity_ft_s = [0.0, nan, 0.0]", r"obstacles\[0\]\.velocity_ft_s.*finite"),
        ("velocity_ft_s = [0.0, 1.0]", r"obstacles\[0\]\.velocity_ft_s.*3 finite"),
        ('velocity_ft_s = [0.0, "1", 0.0]', r"obstacles\[0\]\.velocity_ft_s"),
        ("velocity_ft_s = 3.0", r"obstacles\[0\]\.velocity_ft_s"),
        ("velocity_ft_s = [0.0, true, 0.0]", r"obstacles\[0\]\.velocity_ft_s"),
        (
            "velocity_ft_s = [0.0, 1.0, 0.0]\nvelocity_m_s = [0.0, 1.0, 0.0]",
            r"obstacles\[0\]\.velocity.*not both",
        ),
        ("velocity_fts = [0.0, 1.0, 0.0]", r"obstacles\[0\]\.velocity_fts.*unknown key"),
    ],
)
def test_bad_velocities_name_the_file_and_key(tmp_path, velocity, match):
    text = f"\n[[obstacles]]\nposition_ft = [600.0, 0.0, -400.0]\nradius_ft = 20.0\n{velocity}\n"
    with pytest.raises(ScenarioError, match=match) as e:
        _scenario(tmp_path, text)
    assert str(tmp_path / "s.toml") in str(e.value)


def test_distractors_are_static(tmp_path):
    text = (
        "\n[[distractors]]\nposition_ft = [600.0, 0.0, -400.0]\nradius_ft = 20.0\n"
        "velocity_ft_s = [0.0, 1.0, 0.0]\n"
    )
    with pytest.raises(ScenarioError, match=r"distractors\[0\]\.velocity_ft_s.*static"):
        _scenario(tmp_path, text)


# ---- renderer -------------------------------------------------------------------------


def _red_centroid(img: np.ndarray) -> tuple[float, float]:
    """Centroid (u, v) px of the red sphere's pixels (sky and ground are not red)."""
    r, b = img[..., 2].astype(float), img[..., 0].astype(float)
    w = (r - b) > 60.0
    vv, uu = np.nonzero(w)
    return float(uu.mean()), float(vv.mean())


def test_a_moving_sphere_is_drawn_where_it_is_at_each_capture_time(tmp_path):
    """The same vehicle pose at two capture times: the sphere's projected centre moves as
    the companion's camera model (visavoid.core.camera, OpenCV's projectPoints) predicts for
    its centre at those times, in the truth and in the drawn pixels."""
    from visavoid.core.camera import CameraModel

    ob = """
[[obstacles]]
name = "intruder"
position_ft = [500.0, 60.0, -410.0]
radius_ft = 10.0
velocity_ft_s = [0.0, -30.0, 10.0]
[[distractors]]
name = "box"
position_ft = [700.0, -150.0, -400.0]
radius_ft = 10.0
color = "white"
"""
    sc = _scenario(tmp_path, ob)
    cam = SimCamera(sc, np.random.default_rng(0))
    model = CameraModel.from_file(CAL)
    p_veh = np.array([200.0, 0.0, -400.0]) * FT_TO_M
    moved = []
    for t_s in (0.0, 2.5):
        tr = VehicleTruth(
            t_s, p_veh, np.zeros(3), np.zeros(3), euler_to_quat(0.0, 0.0, 0.0), np.zeros(3)
        )
        fr = cam.render(tr)
        truth = fr.obstacle_truth()[0]
        # yaw 0, level, camera along body x: F_C = (north, east, down) of the relative vector
        X_C = sc.obstacles[0].position_at(t_s) - p_veh
        u, v = model.project(X_C[None])[0]
        assert (truth.u_px, truth.v_px) == pytest.approx((u, v), abs=1e-6)
        cu, cv = _red_centroid(fr.image_bgr)
        assert (cu, cv) == pytest.approx((u, v), abs=0.5)  # a pixel: the drawn disc too
        moved.append((u, v))
        dis = fr.truth[1]
        assert dis.kind == "distractor"
        X_d = sc.distractors[0].position_ned_m - p_veh
        assert (dis.u_px, dis.v_px) == pytest.approx(tuple(model.project(X_d[None])[0]))
    du, dv = np.subtract(moved[1], moved[0])
    assert du < -60 and dv > 15  # westwards (left) and down: it moved, as predicted


# ---- truth log ------------------------------------------------------------------------


def test_the_truth_log_gives_back_the_trajectory(tmp_path):
    sc = _scenario(tmp_path, MOVER + "\n[[obstacles]]\nposition_ft = [600.0, 50.0, -420.0]\n"
                   "radius_ft = 20.0\n")  # fmt: skip
    write_obstacles(tmp_path / "obstacles.csv", sc)
    back = read_obstacles(tmp_path)
    assert [o.name for o in back] == [o.name for o in sc.obstacles]
    for a, b in zip(back, sc.obstacles, strict=True):
        assert a.radius_m == b.radius_m and a.moving == b.moving
        for t in (0.0, 9.5):
            assert np.array_equal(a.position_at(t), b.position_at(t))
    assert read_obstacles(tmp_path / "nowhere") == ()


# ---- metrics --------------------------------------------------------------------------


def _moving_flight(tmp_path, with_velocity: bool):
    """A straight flight north at 15.24 m/s past an obstacle crossing west at 10 m/s;
    the track's estimate is 1 m north of the true relative position, and (with_velocity)
    its velocity estimate 0.5 m/s east of the truth."""
    ob_text = """
[[obstacles]]
name = "intruder"
position_m = [305.0, 150.0, -121.92]
radius_m = 6.0
velocity_m_s = [0.0, -10.0, 0.0]
"""
    sc = _scenario(tmp_path, ob_text)
    ob = sc.obstacles[0]
    t = np.arange(0.0, 30.0, 1 / 120)
    n = len(t)
    pos = np.stack([61.0 + 15.24 * t, np.zeros(n), np.full(n, -121.92)], axis=1)
    truth = {"t_s": t, "mode": np.array(["OFFBOARD"] * n)}
    for k, a in enumerate("ned"):
        truth[f"pos_{a}_m"] = pos[:, k]
        truth[f"vel_{a}_m_s"] = np.full(n, 15.24 if a == "n" else 0.0)
        truth[f"acc_{a}_m_s2"] = np.zeros(n)
    comp = tmp_path / "companion"
    comp.mkdir()
    tf = np.arange(0.0, 30.0, 1 / 30)
    nf = len(tf)
    (comp / "frames.csv").write_text(
        "seq,t_s,latency_ms,n_meas,aim_n_m,aim_e_m,aim_d_m,vref_n_m_s,vref_e_m_s,vref_d_m_s,"
        "acmd_n_m_s2,acmd_e_m_s2,acmd_d_m_s2\n"
        + "".join(f"{i},{float(tf[i])!r},1,1,nan,nan,nan,15.24,0,0,0,0,0\n" for i in range(nf))
    )
    cols = "seq,t_s,track,rel_n_m,rel_e_m,rel_d_m,sigma_n_m,sigma_e_m,sigma_d_m,critical"
    cols += ",obs_vel_n_m_s,obs_vel_e_m_s,obs_vel_d_m_s" if with_velocity else ""
    lines = [cols + "\n"]
    for i, ti in enumerate(tf):
        p_v = np.array([61.0 + 15.24 * ti, 0.0, -121.92])
        rel = ob.position_at(ti) - p_v + np.array([1.0, 0.0, 0.0])
        row = [i, repr(float(ti)), 0, *map(repr, rel.tolist()), 3, 1, 1, 1]
        if with_velocity:
            row += [repr(x) for x in (ob.velocity_ned_m_s + np.array([0.0, 0.5, 0.0])).tolist()]
        lines.append(",".join(map(str, row)) + "\n")
    (comp / "tracks.csv").write_text("".join(lines))
    (comp / "measurements.csv").write_text(
        "seq,t_s,meas,u_px,v_px,sigma_px,track,new_track\n"
        + "".join(f"{i},{float(tf[i])!r},0,320,240,2,0,{int(i == 0)}\n" for i in range(nf))
    )
    cam = {
        "seq": np.arange(nf, dtype=float),
        "t_s": tf,
        "obstacle": np.zeros(nf),
        "u_px": np.full(nf, 320.0),
        "v_px": np.full(nf, 240.0),
        "radius_px": np.full(nf, 5.0),
        "drawn": np.ones(nf),
    }
    return sc, truth, cam, comp


def test_separation_estimation_and_velocity_error_against_the_moving_centre(tmp_path):
    sc, truth, cam, comp = _moving_flight(tmp_path, with_velocity=True)
    m = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=1.0)
    # closed form: relative position r0 + v_rel t, r0 = (244, 150, 0), v_rel = (-15.24, -10, 0)
    r0, v_rel = np.array([244.0, 150.0, 0.0]), np.array([-15.24, -10.0, 0.0])
    t_cpa = -float(r0 @ v_rel) / float(v_rel @ v_rel)
    miss = float(np.linalg.norm(np.cross(r0, v_rel))) / float(np.linalg.norm(v_rel))
    assert m["min_separation_m"][0] == pytest.approx(miss, abs=1e-3)
    assert m["closest_approach_time_s"][0] == pytest.approx(t_cpa, abs=1 / 120)
    assert m["estimation_error_at_closest_m"][0] == pytest.approx(1.0, abs=1e-6)
    assert m["velocity_error_at_closest_m_s"][0] == pytest.approx(0.5, abs=1e-9)
    assert m["velocity_error_at_closest_ft_s"][0] == pytest.approx(0.5 / FT_TO_M)
    assert m["min_separation_ft"][0] == pytest.approx(miss / FT_TO_M, abs=1e-2)
    assert not m["criteria"]["min_separation_m"]["ok"]
    # against the centre where it was at t = 0 the separation would be far off
    static = np.linalg.norm(
        np.stack([truth[f"pos_{a}_m"] for a in "ned"], 1) - sc.obstacles[0].position_ned_m, axis=1
    ).min()
    assert static > miss + 100.0


def test_a_log_without_velocity_columns_reports_nan(tmp_path):
    sc, truth, cam, comp = _moving_flight(tmp_path, with_velocity=False)
    m = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=1.0)
    assert math.isnan(m["velocity_error_at_closest_m_s"][0])
    assert m["estimation_error_at_closest_m"][0] == pytest.approx(1.0, abs=1e-6)
    from sim.flights.metrics import METRIC_UNITS

    assert "m/s" in METRIC_UNITS["velocity_error_at_closest_m_s"]


def test_the_report_draws_a_moving_obstacle(tmp_path):
    from sim.flights.report import write_report

    sc, truth, cam, comp = _moving_flight(tmp_path, with_velocity=True)
    m = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=1.0)
    page = write_report(tmp_path, sc, truth, cam, m, sc.mission).read_text()
    assert "fig08b_obs_velocity.png" in page and "velocity_error_at_closest_m_s" in page
    assert (tmp_path / "figures" / "fig10_trajectory.png").stat().st_size > 5000
