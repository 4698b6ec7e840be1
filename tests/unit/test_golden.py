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


def _campaign(tmp_path, flights: dict[str, dict]):
    """A campaign directory: campaign.json's results and each flight's metrics.json."""
    tmp_path.mkdir()
    results = []
    for key, m in flights.items():
        run = tmp_path / key.replace(" ", "_").replace("=", "-")
        run.mkdir()
        (run / "metrics.json").write_text(json.dumps(m))
        results.append({"key": key, "scenario": m["scenario"], "seed": m["seed"],
                        "run_dir": str(run)})  # fmt: skip
    (tmp_path / "campaign.json").write_text(json.dumps({"results": results}))
    return tmp_path


def test_a_fault_campaign_reference_keeps_every_preset_and_names_the_one_that_moved(
    tmp_path, capsys
):
    # one layout and seed under two presets: two flights, not one under the scenario's name
    flights = {
        "paper faults=gusty seed 1": _metrics(passed=True),
        "paper faults=noisy_nav seed 1": _metrics(passed=True, waypoint_miss_m=0.11),
    }
    c = _campaign(tmp_path / "c", flights)
    ref = tmp_path / "ref.json"
    assert main(["update-campaign", str(c), "--reference", str(ref)]) == 0
    assert sorted(json.loads(ref.read_text())) == sorted(flights)
    assert len(ref.read_text().splitlines()) == 2 + 2  # braces, and a line a flight
    assert main(["check-campaign", str(c), "--reference", str(ref)]) == 0
    (c / "paper_faults-noisy_nav_seed_1" / "metrics.json").write_text(
        json.dumps(_metrics(passed=False, waypoint_miss_m=2.0))
    )
    assert main(["check-campaign", str(c), "--reference", str(ref)]) == 1
    out = capsys.readouterr().out
    assert "MOVED paper faults=noisy_nav seed 1: verdict True -> False" in out
    assert "MOVED paper faults=noisy_nav seed 1: waypoint_miss_m" in out
    assert not [line for line in out.splitlines() if line.startswith("MOVED") and "gusty" in line]
