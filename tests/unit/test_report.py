"""Metrics joins (measurements vs the renderer's truth) and the report page."""

import math

import numpy as np
import pytest

from sim.flights.metrics import associate, compute_metrics, judge
from sim.flights.report import write_report
from sim.scenarios.scenario import load_scenario


def _truth_frames(n_frames):
    # two obstacles seen in every frame at fixed pixels, radius 10 px
    seq = np.repeat(np.arange(n_frames), 2).astype(float)
    return {
        "seq": seq,
        "t_s": seq / 30.0,
        "obstacle": np.tile([0.0, 1.0], n_frames),
        "u_px": np.tile([100.0, 400.0], n_frames),
        "v_px": np.tile([200.0, 240.0], n_frames),
        "radius_px": np.full(2 * n_frames, 10.0),
        "drawn": np.ones(2 * n_frames),
    }


def _meas(rows):
    a = np.array(rows, dtype=float)
    return {"seq": a[:, 0], "u_px": a[:, 1], "v_px": a[:, 2], "track": a[:, 3]}


def test_association_counts_swaps_false_and_duplicate_tracks():
    cam = _truth_frames(5)
    good = [(k, 101.0, 199.0, 0) for k in range(5)] + [(k, 399.0, 241.0, 1) for k in range(5)]
    a = associate(_meas(good), cam, 2)
    assert a["association_errors"] == 0 and a["track_obstacle"] == {0: 0, 1: 1}
    swapped = [*good, (5, 400.0, 240.0, 0)]  # obstacle 2 given to obstacle 1's track
    cam6 = _truth_frames(6)
    a = associate(_meas(swapped), cam6, 2)
    assert a["association_errors"] == 1
    false = [*good, (3, 250.0, 50.0, -1)]  # near no obstacle
    assert associate(_meas(false), cam, 2)["false_measurements"] == 1
    dup = [*good, (4, 100.0, 200.0, 7)]  # a second track for obstacle 1
    a = associate(_meas(dup), cam, 2)
    assert a["duplicate_tracks"] == 1 and a["association_errors"] == 0


def test_a_track_of_false_detections_belongs_to_no_obstacle():
    """A track fed mostly by measurements near no obstacle (a red box's) that once took
    one near a sphere is not that sphere's track, so its estimate is not the sphere's
    (regression layout 0 under distractors: 1558 ft of estimation error); a track with
    as many of the sphere's measurements as false ones still is."""
    cam = _truth_frames(12)
    good = [(k, 101.0, 199.0, 0) for k in range(12)] + [(k, 399.0, 241.0, 1) for k in range(12)]
    box = [(k, 250.0, 50.0 + k, 5) for k in range(10)] + [(11, 100.5, 200.5, 5)]
    a = associate(_meas(good + box), cam, 2)
    assert a["track_obstacle"] == {0: 0, 1: 1}
    assert a["false_measurements"] == 10 and a["duplicate_tracks"] == 0
    even = [(k, 250.0, 50.0, 6) for k in range(2)] + [(k, 100.0, 200.0, 6) for k in (2, 3)]
    assert associate(_meas(good + even), cam, 2)["track_obstacle"][6] == 0


def test_a_sphere_wholly_hidden_behind_a_nearer_one_is_no_measurements_source():
    """Regression layout 68 of seed 16: a far sphere (7 px) exactly behind a near one
    (19 px); the blob there is the near one's, though the far centre is a hair nearer it."""
    cam = _truth_frames(5)
    cam["range_m"] = np.tile([100.0, 200.0], 5)
    near, far = dict(u=300.0, v=240.0, r=19.0), dict(u=300.1, v=240.0, r=7.0)
    for key, col in (("u", "u_px"), ("v", "v_px"), ("r", "radius_px")):
        cam[col] = np.tile([near[key], far[key]], 5)
    rows = [(k, 300.2, 240.0, 0) for k in range(5)]  # track 0: the near sphere's blob
    a = associate(_meas(rows), cam, 2)
    assert a["association_errors"] == 0 and a["track_obstacle"] == {0: 0}, a
    # a far sphere only partly behind (its disc sticks out) is still a source
    cam["u_px"] = np.tile([near["u"], near["u"] + 15.0], 5)
    rows = [(k, 315.0, 240.0, 1) for k in range(5)]
    assert associate(_meas(rows), cam, 2)["track_obstacle"] == {1: 1}
    # a small sphere in front of a larger one of its colour, its disc inside the other's
    # (turned layout 26 of seed 17): no outline of its own, the blob is the far one's
    cam["range_m"] = np.tile([300.0, 200.0], 5)
    cam["u_px"] = np.tile([near["u"], far["u"]], 5)
    rows = [(k, 300.2, 240.0, 0) for k in range(5)]
    red = [(30, 30, 220)] * 2
    a = associate(_meas(rows), cam, 2, red)
    assert a["association_errors"] == 0 and a["track_obstacle"] == {0: 0}, a
    # without the colours, or with two colours, it is a source (nearest centre)
    assert associate(_meas(rows), cam, 2)["track_obstacle"] == {0: 1}
    assert associate(_meas(rows), cam, 2, [(30, 30, 220), (220, 30, 30)])["track_obstacle"] == {
        0: 1
    }
    cam["range_m"] = np.tile([100.0, 200.0], 5)
    # without range_m (an older log) the rule cannot apply: nearest centre, as before
    del cam["range_m"]
    cam["u_px"] = np.tile([near["u"], far["u"]], 5)
    rows = [(k, 300.2, 240.0, 0) for k in range(5)]
    assert associate(_meas(rows), cam, 2)["track_obstacle"] == {0: 1}


def test_a_measurement_of_two_overlapping_discs_as_near_both_is_ambiguous():
    """Random layout 327 of seed 16: two spheres 16 px in radius, centres 4 px apart, seen
    as one round blob; its measurement lies 1.5 px from one centre and 2.9 px from the
    other (sigma 2 px). Given to the other sphere's track it is no association error (it is
    of both); a track that swaps spheres once they are apart still errs."""
    cam = _truth_frames(10)
    cam["u_px"] = np.tile([300.0, 304.0], 10)
    cam["v_px"] = np.full(20, 240.0)
    cam["radius_px"] = np.full(20, 16.0)
    sigma = 2.0
    # track 0: the first sphere's blob for 6 frames, then 4 union measurements nearer the
    # second centre (302.6: 2.6 from the first, 1.4 from the second)
    rows = [(k, 300.0, 240.0, 0) for k in range(6)] + [(k, 302.6, 240.0, 0) for k in range(6, 10)]
    m = _meas(rows)
    m["sigma_px"] = np.full(len(rows), sigma)
    a = associate(m, cam, 2)
    assert a["association_errors"] == 0 and a["ambiguous_measurements"] == 4, a
    assert a["track_obstacle"] == {0: 0}
    # without sigma_px (an older log) the rule cannot apply: 4 errors, as before
    assert associate(_meas(rows), cam, 2)["association_errors"] == 4
    # measured nearly on the second centre (more than one sigma nearer it): an error
    rows = [(k, 300.0, 240.0, 0) for k in range(6)] + [(k, 304.0, 240.0, 0) for k in range(6, 10)]
    m = _meas(rows)
    m["sigma_px"] = np.full(len(rows), sigma)
    a = associate(m, cam, 2)
    assert a["association_errors"] == 4 and a["ambiguous_measurements"] == 0, a
    # two discs apart (no overlap), the measurement midway: not ambiguous, nearest centre
    cam["u_px"] = np.tile([300.0, 334.0], 10)
    rows = [(k, 300.0, 240.0, 0) for k in range(6)] + [(k, 317.5, 240.0, 0) for k in range(6, 10)]
    m = _meas(rows)
    m["sigma_px"] = np.full(len(rows), sigma)
    assert associate(m, cam, 2)["ambiguous_measurements"] == 0


def _flight(tmp_path):
    sc = load_scenario("paper")
    t = np.arange(0.0, 40.0, 1 / 30)
    n = len(t)
    pos = np.stack([61.0 + 15.24 * t, np.zeros(n), np.full(n, -121.92)], axis=1)
    truth = {"t_s": t, "mode": np.array(["OFFBOARD"] * n)}
    for k, a in enumerate("ned"):
        truth[f"pos_{a}_m"] = pos[:, k]
        truth[f"vel_{a}_m_s"] = np.full(n, 15.24 if a == "n" else 0.0)
        truth[f"acc_{a}_m_s2"] = np.zeros(n)
    comp = tmp_path / "companion"
    comp.mkdir()
    (comp / "frames.csv").write_text(
        "seq,t_s,latency_ms,n_meas,aim_n_m,aim_e_m,aim_d_m,vref_n_m_s,vref_e_m_s,vref_d_m_s,"
        "acmd_n_m_s2,acmd_e_m_s2,acmd_d_m_s2\n"
        + "".join(f"{i},{t[i]},{1 + i % 3},1,nan,nan,nan,15.24,0,0,0,0,0\n" for i in range(n))
    )
    ob = sc.obstacles[1].position_ned_m
    lines = ["seq,t_s,track,rel_n_m,rel_e_m,rel_d_m,sigma_n_m,sigma_e_m,sigma_d_m,critical\n"]
    lines += [
        f"{i},{t[i]},0,{ob[0] - pos[i, 0] + 1.0},{ob[1]},{ob[2] - pos[i, 2]},3,1,1,0\n"
        for i in range(n)
    ]
    (comp / "tracks.csv").write_text("".join(lines))
    (comp / "measurements.csv").write_text(
        "seq,t_s,meas,u_px,v_px,sigma_px,track,new_track\n"
        + "".join(f"{i},{t[i]},0,319.5,239.5,2,0,{int(i == 0)}\n" for i in range(n))
    )
    (comp / "ztest.csv").write_text("seq,t_s,meas,track,ztest\n")
    cam = {
        "seq": np.arange(n, dtype=float),
        "t_s": t,
        "obstacle": np.ones(n),
        "u_px": np.full(n, 319.5),
        "v_px": np.full(n, 239.5),
        "radius_px": np.full(n, 5.0),
        "drawn": np.ones(n),
    }
    return sc, truth, cam, comp


def test_a_restarted_companions_log_is_read_without_the_rows_of_its_kill(tmp_path):
    # killed at 12 s on the answer to a frame that it was still logging: that frame's rows
    # are in the log or not as the wall clock has it. Read without the last frames before
    # the kill (one latency back, and a physics step) and the 2 s dead time
    import dataclasses

    from sim.flights.faults import COMPANION_RESTART_S

    sc, truth, cam, comp = _flight(tmp_path)
    base = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=4.0)
    kill = dataclasses.replace(sc.faults, companion_kill_at_s=12.0)
    killed = dataclasses.replace(sc, faults=kill)
    m = compute_metrics(killed, truth, cam, comp, sc.mission, wall_time_s=4.0)
    t = np.arange(0.0, 40.0, 1 / 30)
    back = max(sc.sim.latency_s, 1 / 30) + 1 / sc.sim.physics_hz
    left_out = np.sum((t >= 12.0 - back) & (t < 12.0 + COMPANION_RESTART_S))
    assert 60 < left_out < 70  # 2 s at 30 Hz, and 4 frames before the kill
    assert m["measurements"] == base["measurements"] - left_out, (m["measurements"], left_out)
    # the same figures whether the killed frame's rows made it into the log or not
    meas = comp / "measurements.csv"
    rows = meas.read_text().splitlines()
    cut = [r for r in rows[1:] if abs(float(r.split(",")[1]) - 11.9667) < 1e-3]
    assert len(cut) == 1
    meas.write_text("\n".join(r for r in rows if r not in cut) + "\n")
    again = compute_metrics(killed, truth, cam, comp, sc.mission, wall_time_s=4.0)
    assert again["measurements"] == m["measurements"]


def test_metrics_and_report_from_logs(tmp_path):
    sc, truth, cam, comp = _flight(tmp_path)
    m = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=4.0)
    # straight through obstacle 2's centre: separation 0, obstacle 1 at 50 ft east / 20 ft up
    assert m["min_separation_m"][1] == pytest.approx(0.0, abs=0.3)
    assert m["min_separation_m"][0] == pytest.approx(np.hypot(50, 20) * 0.3048, abs=0.3)
    assert m["estimation_error_at_closest_m"][1] == pytest.approx(1.0, abs=1e-6)
    assert np.isnan(m["estimation_error_at_closest_m"][0])  # never tracked
    assert m["waypoint_miss_m"] == pytest.approx(0.0, abs=1e-6)
    assert m["realtime_factor"] == pytest.approx(t_last(truth) / 4.0)
    assert m["companion_latency_ms"]["median"] == pytest.approx(2.0)
    assert not m["passed"]
    assert not m["criteria"]["min_separation_m"]["ok"]
    assert not m["criteria"]["estimation_error_at_closest_m"]["ok"]
    assert m["min_separation_ft"][0] == pytest.approx(m["min_separation_m"][0] / 0.3048)
    page = write_report(tmp_path, sc, truth, cam, m, sc.mission)
    html = page.read_text()
    assert "FAILED" in html
    figs = sorted((tmp_path / "figures").glob("*.png"))
    assert len(figs) == 10
    for f in figs:
        assert f.stat().st_size > 5000
        assert f"figures/{f.name}" in html


def test_of_two_tracks_of_a_sphere_the_one_updated_last_is_its_estimate(tmp_path):
    """A duplicate track born of three measurements at the sphere's disc and coasted far
    off since (layout 0297 under distractors: 300 m) is not the sphere's estimate: of its
    tracks at the closest approach, the one a measurement updated last is, whichever the
    log lists last at that frame."""
    sc, truth, cam, comp = _flight(tmp_path)
    t = np.arange(0.0, 40.0, 1 / 30)
    tracks = comp / "tracks.csv"
    rows = tracks.read_text().splitlines()
    mine = [f"{r},1" for r in rows[1:]]  # the sphere's own track, updated every frame
    dup = [f"{i},{t[i]},7,{250.0 + i},0,-60,9,6,2,0,{int(i in (3, 4, 5))}" for i in range(len(t))]
    # each frame's track-0 row, then the duplicate's
    body = "".join(f"{a}\n{b}\n" for a, b in zip(mine, dup, strict=True))
    tracks.write_text(f"{rows[0]},updated\n{body}")
    meas = comp / "measurements.csv"
    mrows = meas.read_text().splitlines(keepends=True)
    born = [f"{i},{t[i]},1,321.0,241.0,2,7,{int(i == 3)}\n" for i in (3, 4, 5)]
    meas.write_text("".join(mrows[:4] + born + mrows[4:]))
    m = compute_metrics(sc, truth, cam, comp, sc.mission, wall_time_s=4.0)
    assert m["duplicate_tracks"] == 1
    assert m["track_obstacle"] == {"0": "obstacle2", "7": "obstacle2"}
    err = m["estimation_error_at_closest_m"][1]
    assert err == pytest.approx(1.0, abs=1e-6), f"estimation_error_at_closest_m[1] = {err}"


def t_last(truth):
    return float(truth["t_s"][-1] - truth["t_s"][0])


def test_judge_only_the_named_criteria():
    sc = load_scenario("paper")
    m = {
        "min_separation_m": [31.0, 40.0],
        "waypoint_miss_m": 0.1,
        "final_position_error_m": 2.0,
        "estimation_error_at_closest_m": [1.0, 2.0],
        "association_errors": 0,
        "realtime_factor": 9.0,
    }
    c = judge(sc, m)
    assert set(c) == {
        "min_separation_m",
        "waypoint_miss_m",
        "final_position_error_m",
        "estimation_error_at_closest_m",
        "max_association_errors",
        "min_realtime_factor",
    }
    assert [k for k, v in c.items() if not v["ok"]] == ["final_position_error_m"]


def _legs_table(heading_deg: float, origin_ned_m, length_m: float) -> dict:
    psi = np.radians(heading_deg)
    x = np.array([np.cos(psi), np.sin(psi), 0.0])
    y = np.array([-np.sin(psi), np.cos(psi), 0.0])
    row = {"leg": 0, "t_s": 0.0, "length_m": length_m, "heading_deg": heading_deg}
    row |= {f"origin_{a}_m": origin_ned_m[i] for i, a in enumerate("ned")}
    row |= {f"x_{a}": x[i] for i, a in enumerate("ned")}
    row |= {f"y_{a}": y[i] for i, a in enumerate("ned")}
    return {k: np.array([v], dtype=float) for k, v in row.items()}


def test_leg_view_shows_a_turned_flight_as_the_unturned_one():
    """Fig. 10 and 12-14's axes: a flight to the east in its leg frame is the same flight
    to the north in its own (the paper's north, east, down)."""
    from sim.flights.report import LegView
    from sim.scenarios.turn import R_turn

    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 30.0, 50)
    P = np.stack([61.0 + 15.0 * t, 5.0 * np.sin(t / 5), -122.0 + rng.normal(0, 1, 50)], axis=1)
    V = rng.normal(0.0, 3.0, (50, 3))
    north = LegView(_legs_table(0.0, [61.0, 0.0, -122.0], 488.0))
    for psi in (90.0, 217.0):
        R = R_turn(psi)
        turned = LegView(_legs_table(psi, R @ [61.0, 0.0, -122.0], 488.0))
        np.testing.assert_allclose(turned.position(t, P @ R.T), north.position(t, P), atol=1e-9)
        np.testing.assert_allclose(turned.rotate(t, V @ R.T), north.rotate(t, V), atol=1e-9)
    # a level leg north from home: along the route = north, right = east, height = up
    np.testing.assert_allclose(north.position(t, P), P * [1.0, 1.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(north.rotate(t, V), V, atol=1e-12)
    # no leg frames (no avoiding leg): plain NED
    assert LegView({}).axes == ("north", "east", "down")


def test_estimation_error_is_judged_for_the_obstacles_that_mattered():
    """A sphere passed without a manoeuvre needs no good estimate (a bearings-only range
    of a sphere never approached is poor by nature); one the avoidance acted on does, and
    one passed within d that was never tracked fails."""
    sc = load_scenario("paper")  # d = 100 ft, limit 10 ft
    d = sc.pass_criteria["min_separation_m"]
    base = {
        "waypoint_miss_m": 0.1,
        "final_position_error_m": 0.1,
        "association_errors": 0,
        "realtime_factor": 9.0,
        "min_separation_m": [1.1 * d, 1.8 * d],
        "estimation_error_at_closest_m": [0.5, 200.0],
    }
    passed_by = judge(sc, base | {"avoided": [True, False]})
    assert passed_by["estimation_error_at_closest_m"]["ok"]
    acted_on = judge(sc, base | {"avoided": [True, True]})
    assert not acted_on["estimation_error_at_closest_m"]["ok"]
    breach = base | {"min_separation_m": [1.1 * d, 0.9 * d], "avoided": [True, False]}
    untracked = judge(sc, breach | {"estimation_error_at_closest_m": [0.5, math.nan]})
    assert not untracked["estimation_error_at_closest_m"]["ok"]
    assert judge(sc, base)["estimation_error_at_closest_m"]["ok"] is False  # no flags: all


def test_an_estimate_is_judged_less_the_clearance_it_was_passed_with_beyond_d():
    """A sphere acted on and passed at 1.75 d: an error below 0.75 d + the limit could not
    have brought the vehicle within d, and passes; more fails; at d it is the paper's."""
    sc = load_scenario("paper")  # d = 100 ft, limit 10 ft
    d = sc.pass_criteria["min_separation_m"]
    lim = sc.pass_criteria["estimation_error_at_closest_m"]
    base = {
        "waypoint_miss_m": 0.1,
        "final_position_error_m": 0.1,
        "association_errors": 0,
        "realtime_factor": 9.0,
        "min_separation_m": [1.1 * d, 1.75 * d],
        "avoided": [True, True],
    }
    ok = judge(sc, base | {"estimation_error_at_closest_m": [0.5, 0.75 * d + 0.9 * lim]})
    assert ok["estimation_error_at_closest_m"]["ok"], ok["estimation_error_at_closest_m"]
    bad = judge(sc, base | {"estimation_error_at_closest_m": [0.5, 0.75 * d + 1.1 * lim]})
    assert not bad["estimation_error_at_closest_m"]["ok"]
    near = base | {"min_separation_m": [1.0 * d, 1.75 * d]}
    paper = judge(sc, near | {"estimation_error_at_closest_m": [1.1 * lim, 0.5]})
    assert not paper["estimation_error_at_closest_m"]["ok"], "at d: the paper's limit"
