"""Golden-flight diff: it names the metric that moved and refuses what it cannot compare."""

import json

import pytest

from sim.flights.golden import TOLERANCES, GoldenError, compare, main, reference_path


def _metrics(**over):
    m = {
        "min_separation_m": [33.44, 33.48],
        "closest_approach_time_s": [7.45, 20.125],
        "waypoint_miss_m": 0.0001,
        "final_position_error_m": 0.04,
        "estimation_error_at_closest_m": [0.017, 0.026],
        "association_errors": 0,
        "false_measurements": 0,
        "duplicate_tracks": 0,
        "measurements": 658,
        "lockstep_stalls": 0,
        "scenario": "paper",
        "seed": 1,
    }
    m.update(over)
    return m


def test_identical_figures_do_not_move():
    drifts = compare(_metrics(), _metrics())
    assert drifts and not any(d.moved for d in drifts)
    assert {d.key for d in drifts} == set(TOLERANCES)


def test_the_moved_metric_and_obstacle_are_named():
    moved = [d for d in compare(_metrics(min_separation_m=[33.44, 31.0]), _metrics()) if d.moved]
    assert [(d.key, d.index) for d in moved] == [("min_separation_m", 1)]
    assert "min_separation_m[1]: 33.48 -> 31" in moved[0].describe()
    # within tolerance is not a move; a count moves by one
    assert not any(d.moved for d in compare(_metrics(waypoint_miss_m=0.03), _metrics()))
    moved = [d.key for d in compare(_metrics(association_errors=1), _metrics()) if d.moved]
    assert moved == ["association_errors"]


def test_nan_counts_as_moved():
    moved = [d for d in compare(_metrics(waypoint_miss_m=float("nan")), _metrics()) if d.moved]
    assert [d.key for d in moved] == ["waypoint_miss_m"]


def test_missing_key_or_length_mismatch_is_an_error():
    m = _metrics()
    del m["measurements"]
    with pytest.raises(GoldenError, match="run has no 'measurements'"):
        compare(m, _metrics())
    with pytest.raises(GoldenError, match="min_separation_m"):
        compare(_metrics(min_separation_m=[1.0]), _metrics())


def test_cli_check_exit_codes(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    ref = tmp_path / "ref.json"
    (run / "metrics.json").write_text(json.dumps(_metrics()))
    assert main(["update", str(run), "--reference", str(ref)]) == 0
    assert main(["check", str(run), "--reference", str(ref)]) == 0
    (run / "metrics.json").write_text(json.dumps(_metrics(final_position_error_m=0.5)))
    assert main(["check", str(run), "--reference", str(ref)]) == 1
    assert "MOVED final_position_error_m" in capsys.readouterr().out
    assert main(["check", str(tmp_path / "nope"), "--reference", str(ref)]) == 2


def test_paper_reference_is_checked_in():
    ref = json.loads(reference_path("paper").read_text())
    assert ref["scenario"] == "paper" and set(TOLERANCES) <= set(ref)
