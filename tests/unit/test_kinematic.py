"""The kinematic paper flight (point mass, ideal pinhole, 1 px noise) vs the paper's criteria."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

import visavoid.core.avoider
from visavoid.core.avoider import AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.guidance import meg_accel_printed_eq27
from visavoid.kinematic import fly_paper, main

FT = 0.3048


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_paper_flight_meets_the_paper_criteria_with_the_default_margin(seed):
    res = fly_paper(seed=seed)
    m = res.metrics
    assert m["n_tracks"] == 2  # one track per obstacle, no spurious ones
    for o in m["obstacles"]:
        assert o["min_separation_ft"] >= 100.0, o
        assert o["estimation_error_at_closest_ft"] < 10.0, o
        assert o["measurements_not_on_its_track"] == 0, o
        assert o["n_measurements"] > 100
    assert m["obstacles"][0]["track_id"] != m["obstacles"][1]["track_id"]
    assert m["waypoint_miss_ft"] < 1.0
    assert m["final_position_error_ft"] < 0.5  # stopped at (2000, 0, -400) ft
    assert res.passed


def test_paper_flight_through_a_distorted_lens_on_a_pitched_body():
    """The undistortion and R_CL = (R_LB R_BC)ᵀ paths in the loop: detections projected by
    OpenCV through barrel distortion, body pitched 5° nose down, camera mounted 3° up."""
    K = np.array([[560.0, 0.0, 322.0], [0.0, 558.0, 236.0], [0.0, 0.0, 1.0]])
    up = np.radians(3.0)
    R_BC = np.array([[np.cos(up), 0, -np.sin(up)], [0, 1, 0], [np.sin(up), 0, np.cos(up)]])
    cam = CameraModel(640, 480, K, np.array([-0.12, 0.03, 0.0005, -0.0003, 0.0]), R_BC=R_BC)
    p = np.radians(-5.0)
    R_LB = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    res = fly_paper(seed=5, camera=cam, R_LB=R_LB)
    m = res.metrics
    assert m["n_tracks"] == 2 and res.passed, m
    for o in m["obstacles"]:
        assert o["measurements_not_on_its_track"] == 0


GENERIC = AvoiderConfig(  # sim/scenarios/missions/generic.toml: one range guess for all
    d_m=100 * FT,
    margin_m=10 * FT,
    T_s=7.0,
    r0_guess_m=600 * FT,
    sigma_r_m=300 * FT,
    sigma_px=2.0,
    sigma_X=0.03,
    accel_limit_m_s2=4.0,
)


@pytest.mark.parametrize(
    "name, obstacles_ft",
    [
        ("dead_ahead", ((800.0, 0.0, -400.0),)),
        ("two_in_view", ((900.0, -70.0, -400.0), (1000.0, 110.0, -420.0))),
        ("three", ((600.0, 40.0, -410.0), (1000.0, -50.0, -390.0), (1400.0, 30.0, -400.0))),
    ],
)
def test_generic_scenarios_with_processing_latency(name, obstacles_ft):
    """The sim's other scenarios, kinematic, with the paper's 0.12 s latency. Before the
    birth gate these made duplicate tracks (5 for 3 obstacles); before the side check
    two_in_view passed its second obstacle at 84 ft; before range_sigma_k dead_ahead
    with seed 2 passed at 82 ft (range unobservable, estimate 150 ft too far)."""
    for seed in (1, 2):
        res = fly_paper(seed=seed, config=GENERIC, obstacles_ft=obstacles_ft, latency_s=0.12)
        m = res.metrics
        assert m["n_tracks"] == len(obstacles_ft), m
        for o in m["obstacles"]:
            assert o["min_separation_ft"] >= 100.0, o
            assert o["measurements_not_on_its_track"] == 0, o
        assert res.passed, m
        if name == "dead_ahead":  # the defined degenerate answer: level, on the right
            P = np.array(res.log.pos_m) / FT
            assert P[:, 1].max() > 90.0 and np.abs(P[:, 2] + 400.0).max() < 2.0


def shortest_guidance_episode(modes: list[str]) -> int:
    """Frames in the shortest run of "meg" or "pn" that is followed by the other one."""
    runs, n = [], 1
    for a, b in itertools.pairwise(modes):
        if a == b:
            n += 1
            continue
        if {a, b} == {"meg", "pn"}:
            runs.append(n)
        n = 1
    return min(runs, default=len(modes))


def test_no_meg_pn_chatter_while_riding_the_cone_boundary():
    """Without aim_search, hysteresis: with hysteresis=0 the mode flips MEG/PN frame by
    frame around t = 6-7 s (episodes of one frame); with the default, every episode
    lasts several frames. With aim_search (the default) an obstacle stays critical until
    the direct plan to the waypoint is clear, and nothing chatters either. The PN before
    the first track is confirmed is not counted."""

    def after_first_manoeuvre(modes: list[str]) -> list[str]:
        return modes[next(i for i, m in enumerate(modes) if m != "pn") :]

    def shortest(config: AvoiderConfig) -> int:
        return shortest_guidance_episode(
            after_first_manoeuvre(fly_paper(seed=1, config=config).log.mode)
        )

    assert shortest(AvoiderConfig.paper()) >= 5
    assert shortest(AvoiderConfig.paper(aim_search=False)) >= 5
    assert shortest(AvoiderConfig.paper(aim_search=False, hysteresis=0.0)) <= 2


def test_paper_flight_with_zero_margin_passes_at_about_d(record_property):
    res = fly_paper(seed=1, margin_m=0.0)
    seps = [o["min_separation_ft"] for o in res.metrics["obstacles"]]
    record_property("min_separation_ft_margin0", seps)
    print(f"margin 0: min separation {seps[0]:.1f} ft, {seps[1]:.1f} ft (d = 100 ft)")
    assert min(seps) == pytest.approx(100.0, abs=5.0)  # guided to the cone of d itself


def test_printed_eq27_breaks_the_separation(monkeypatch):
    """DESIGN errata 1 in flight: flying the printed (27) passes obstacle 1 well inside d."""
    monkeypatch.setattr(visavoid.core.avoider, "meg_accel", meg_accel_printed_eq27)
    res = fly_paper(seed=1, margin_m=0.0)
    assert res.metrics["obstacles"][0]["min_separation_ft"] < 90.0
    assert not res.passed


def test_command_writes_metrics_and_plots_and_exits_0(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["--out", str(out), "--seed", "4"])
    text = capsys.readouterr().out
    assert rc == 0 and "PASS" in text and str(out / "metrics.json") in text
    m = json.loads((out / "metrics.json").read_text())
    assert m["passed"] and m["seed"] == 4
    for o in m["obstacles"]:
        assert o["min_separation_m"] == pytest.approx(o["min_separation_ft"] * FT)
    for name in ("trajectory.png", "distance.png", "estimation_error.png", "acceleration.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_command_exits_1_when_the_criteria_fail(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(visavoid.core.avoider, "meg_accel", meg_accel_printed_eq27)
    rc = main(["--out", str(tmp_path / "bad"), "--margin-ft", "0"])
    assert rc == 1 and "FAIL" in capsys.readouterr().out


def test_command_rejects_a_negative_margin(tmp_path):
    with pytest.raises(SystemExit) as ei:
        main(["--out", str(tmp_path), "--margin-ft", "-3"])
    assert ei.value.code == 2


@pytest.mark.slow
def test_paper_flight_passes_on_30_seeds():
    """Monte Carlo over the pixel noise (about 15 s): every seed meets the paper's criteria."""
    worst = []
    for seed in range(10, 40):
        res = fly_paper(seed=seed)
        assert res.passed and res.metrics["n_tracks"] == 2, (seed, res.metrics)
        worst.append(min(o["min_separation_ft"] for o in res.metrics["obstacles"]))
    print(f"30 seeds: worst min separation {min(worst):.1f} ft")


def test_the_kinematic_flight_reads_its_geometry_from_the_scenario_file():
    """No second copy of the paper's scenario: start, obstacles, waypoints, noise and the
    separation criterion come from sim/scenarios/paper.toml and its mission."""
    from visavoid.kinematic import PAPER_SCENARIO, load_kinematic_scenario

    sc = load_kinematic_scenario(PAPER_SCENARIO)
    assert sc.start_position_ned_m / FT == pytest.approx([200.0, 0.0, -400.0])
    assert sc.start_velocity_ned_m_s / FT == pytest.approx([50.0, 0.0, 0.0])
    assert [list(o / FT) for o in sc.obstacle_centres_ned_m] == [
        pytest.approx([600.0, 50.0, -420.0]),
        pytest.approx([1200.0, 0.0, -400.0]),
    ]
    assert sc.waypoint_ned_m / FT == pytest.approx([1800.0, 0.0, -400.0])
    assert sc.terminal_ned_m / FT == pytest.approx([2000.0, 0.0, -400.0])
    assert sc.noise_px == 1.0 and sc.min_separation_m / FT == pytest.approx(100.0)
    assert np.array_equal(sc.R_LB, np.eye(3))


@pytest.mark.parametrize("psi_deg", [90.0, -135.0])
def test_paper_kinematic_flies_the_paper_turned_to_any_heading(tmp_path, capsys, psi_deg):
    """``--scenario`` takes any scenario file: the paper's turned about down flies the
    same way (same separations to within the noise's different draws), and the run
    directory says which scenario it flew."""
    from sim.scenarios.turn import turn_scenario

    path = turn_scenario("paper", psi_deg, tmp_path / "scn")
    assert main(["--scenario", str(path), "--out", str(tmp_path / "run")]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    base = fly_paper(seed=1).metrics
    assert m["scenario"].startswith(path.stem)
    for o, b in zip(m["obstacles"], base["obstacles"], strict=True):
        assert o["min_separation_ft"] == pytest.approx(b["min_separation_ft"], abs=3.0), o
    assert m["waypoint_miss_ft"] < 1.0


def test_paper_kinematic_names_a_missing_scenario_file(tmp_path, capsys):
    assert main(["--scenario", str(tmp_path / "nope.toml"), "--out", str(tmp_path)]) == 2
    assert "scenario file not found" in capsys.readouterr().err
