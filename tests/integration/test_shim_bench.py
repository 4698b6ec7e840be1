"""``visavoid-sim bench shim`` runs end to end (figures themselves are not asserted)."""

from __future__ import annotations

import json

from sim.bench.shim import main


def test_bench_shim_runs_and_reports_median_and_p99(capsys, tmp_path):
    assert main(["--steps", "20", "--round-trips", "10", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for k in (
        "shim_overhead_posctl",
        "shim_overhead_offboard",
        "command_to_ack",
        "timesync_round_trip",
        "setpoint_to_telemetry",
    ):
        assert res[k]["n"] in (10, 20)
        assert 0 < res[k]["median_us"] <= res[k]["p99_us"]


def test_bench_shim_rejects_tiny_runs(capsys):
    assert main(["--steps", "2"]) == 2
