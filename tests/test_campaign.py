"""``visavoid-sim campaign``: flights x seeds end to end, one verdict, a summary."""

import csv
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "sim" / "scenarios"


def _campaign(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", "campaign", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_campaign_flies_each_seed_and_fails_on_one_failed_flight(tmp_path):
    # the same obstacle dead ahead, once with a criterion no flight can meet
    text = (SCEN / "dead_ahead.toml").read_text()
    impossible = tmp_path / "impossible.toml"
    impossible.write_text(
        text.replace('name = "dead_ahead"', 'name = "impossible"')
        .replace('"missions/', f'"{SCEN}/missions/')
        .replace('"../data/', f'"{SCEN.parent}/data/')
        .replace("min_separation_ft = 100.0", "min_separation_ft = 10000.0")
    )
    out = tmp_path / "camp"
    r = _campaign("dead_ahead", str(impossible), "--seed-list", "1,2", "--out", str(out),
                  "--vehicle-model", "point_mass")  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert "[4/4]" in r.stdout  # progress, one line per flight
    doc = json.loads((out / "campaign.json").read_text())
    assert (doc["flights"], doc["flights_passed"], doc["passed"]) == (4, 2, False)
    by = {(x["scenario"], x["seed"]): x for x in doc["results"]}
    assert set(by) == {("dead_ahead", 1), ("dead_ahead", 2), ("impossible", 1), ("impossible", 2)}
    for seed in (1, 2):
        ok, bad = by[("dead_ahead", seed)], by[("impossible", seed)]
        assert ok["passed"] and ok["failed"] == [] and ok["min_separation_m"] >= 100 * 0.3048
        assert not bad["passed"] and bad["failed"] == ["min_separation_m"]
        run = Path(ok["run_dir"])
        assert run == out / "dead_ahead" / f"seed_{seed}" and (run / "metrics.json").is_file()
        assert json.loads((run / "metrics.json").read_text())["seed"] == seed
    # the noise differs by seed, so the flights do too; the verdicts do not
    assert (
        by[("dead_ahead", 1)]["estimation_error_at_closest_m"]
        != (by[("dead_ahead", 2)]["estimation_error_at_closest_m"])
    )
    with open(out / "summary.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 4
    assert (out / "campaign.png").stat().st_size > 10_000
    page = (out / "campaign.html").read_text()
    assert "Campaign FAILED: 2/4 flights" in page and "campaign.png" in page
    assert "href='dead_ahead/seed_2/metrics.json'" in page  # each row links its flight
    # a failed flight's own report is drawn (fly --report-if-failed), and linked
    assert (out / "impossible" / "seed_1" / "report.html").is_file()
    assert not (out / "dead_ahead" / "seed_1" / "report.html").exists()
    assert "href='impossible/seed_1/report.html'" in page and "Wilson" in page
    st = doc["statistics"]
    assert (
        st["flights_passed"] == 2
        and st["pass_rate_interval"][0] < 0.5 < st["pass_rate_interval"][1]
    )
    assert st["flights_below_d"] == 2  # d = 10,000 ft in the impossible scenario
    for seed in (1, 2):
        assert by[("impossible", seed)]["causes"] and by[("dead_ahead", seed)]["causes"] == []
    assert sum(g["count"] for g in st["failures_by_cause"].values()) >= 2


def test_campaign_refuses_a_bad_scenario_before_flying(tmp_path):
    r = _campaign("dead_ahead", "no_such_scenario", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "no_such_scenario" in r.stderr
    assert not (tmp_path / "c").exists()
    r = _campaign("dead_ahead", "--seed-list", "1,x", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "seed-list" in r.stderr
