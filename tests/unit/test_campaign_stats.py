"""Campaign statistics (sim/campaign/stats.py): the Wilson interval, the failure causes
decided from small synthetic run directories, and a 1,000-flight summary that reads."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.campaign.page import plot_campaign, write_page
from sim.campaign.stats import (
    CAUSES,
    campaign_statistics,
    classify_failure,
    diagnose,
    wilson_interval,
)

D_M = 100 * FT_TO_M  # the required separation of the synthetic scenarios
FPS = 30.0


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [  # (p + z²/2n ± z·sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n), z = 1.96, worked by hand
        (23, 40, 0.42195, 0.71491),
        (0, 10, 0.0, 0.27754),  # upper = z² / (n + z²)
        (10, 10, 0.72246, 1.0),  # lower = n / (n + z²)
    ],
)
def test_wilson_interval_matches_the_textbook_values(k, n, lo, hi):
    got = wilson_interval(k, n, z=1.96)
    assert got == pytest.approx((lo, hi), abs=5e-5)


def test_wilson_interval_narrows_with_n_and_rejects_bad_counts():
    w40 = np.diff(wilson_interval(20, 40))[0]
    w1000 = np.diff(wilson_interval(500, 1000))[0]
    assert w1000 < w40 / 4  # ~1/sqrt(n)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


# --- synthetic run directories -------------------------------------------------------


def _scenario(tmp: Path, obstacles: list[tuple[float, float, float]], top: str = "") -> Path:
    """A scenario (flying north along y = 0 at 15.24 m/s, 400 ft up) with spheres at the
    given NED centres (m) and its mission (margin 10 ft, T = 4 s, 4 m/s² limit; ``top``:
    more of its top-level keys)."""
    mission = tmp / "mission.toml"
    mission.write_text(
        f'name = "syn"\ncalibration = "cal.yaml"\n{top}\n'
        "[[waypoints]]\nposition_ft = [1800.0, 0.0, -400.0]"
        "\n[avoidance]\nd_ft = 100.0\nmargin_ft = 10.0\ntime_to_go_threshold_s = 4.0\n"
        "accel_limit_m_s2 = 4.0\n"
    )
    obs = "".join(
        f'\n[[obstacles]]\nname = "s{i}"\nposition_m = [{n}, {e}, {d}]\nradius_m = 6.0\n'
        for i, (n, e, d) in enumerate(obstacles)
    )
    path = tmp / "syn.toml"
    text = (Path(__file__).resolve().parents[2] / "sim/scenarios/dead_ahead.toml").read_text()
    head = text.split("[[obstacles]]")[0]
    base = Path(__file__).resolve().parents[2] / "sim/scenarios"
    head = head.replace('"missions/', f'"{base}/missions/').replace(
        '"../data/', f'"{base.parent}/data/'
    )
    head = "\n".join(
        f'mission = "{mission}"' if ln.startswith("mission =") else ln for ln in head.splitlines()
    )
    path.write_text(head + "\n" + obs)
    return path


def _write_csv(path: Path, cols: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(cols))
        w.writerows(zip(*cols.values(), strict=True))


def _run(
    tmp: Path,
    *,
    seps_ft: list[float],
    est_ft: list[float | None],
    critical_at_s: float = 4.0,  # before closest approach
    tracks: dict[str, str] | None = None,
    duplicates: int = 0,
    waypoint_miss_ft: float = 0.0,
    last_seen_before_wp_s: float = 1.0,
    vref_d: float = 0.0,
    vel_d: float = 0.0,
    acc_cmd: float = 2.0,
) -> Path:
    """A run directory of a 40 s flight: closest approach to s0 at 10 s, waypoint at 32 s."""
    run = tmp / "run"
    t = np.arange(0.0, 40.0, 1 / FPS)
    t_close, t_wp = 10.0, 32.0
    n = len(seps_ft)
    tob = tracks if tracks is not None else {str(i): f"s{i}" for i in range(n)}
    crit = np.where((t >= t_close - critical_at_s) & (t <= t_close), 0, -1)
    guidance = np.where(crit >= 0, 1, 0)
    seen = t <= t_wp - last_seen_before_wp_s
    acc = np.where(crit >= 0, acc_cmd, 0.0)
    _write_csv(
        run / "companion/frames.csv",
        {
            "seq": np.arange(len(t)),
            "t_s": t,
            "n_meas": seen.astype(int),
            "critical_track": crit,
            "guidance": guidance,
            "acmd_n_m_s2": np.zeros_like(t),
            "acmd_e_m_s2": acc,
            "acmd_d_m_s2": np.zeros_like(t),
            "vref_d_m_s": np.where(crit >= 0, vref_d, 0.0),
        },
    )
    tt = np.arange(0.0, 40.0, 1 / 120)
    _write_csv(run / "truth.csv", {"t_s": tt, "vel_d_m_s": np.where(
        (tt >= t_close - critical_at_s) & (tt <= t_close), vel_d, 0.0)})  # fmt: skip
    criteria = {
        "min_separation_m": {"limit": D_M, "value": min(seps_ft) * FT_TO_M},
        "waypoint_miss_m": {"limit": 5 * FT_TO_M, "value": waypoint_miss_ft * FT_TO_M},
        "estimation_error_at_closest_m": {
            "limit": 10 * FT_TO_M,
            "value": max((e if e is not None else math.inf) for e in est_ft) * FT_TO_M,
        },
    }
    for c in criteria.values():
        c["ok"] = (
            c["value"] >= c["limit"]
            if c is criteria["min_separation_m"]
            else c["value"] <= c["limit"]
        )
    metrics = {
        "min_separation_m": [s * FT_TO_M for s in seps_ft],
        "closest_approach_time_s": [t_close] * n,
        "estimation_error_at_closest_m": [None if e is None else e * FT_TO_M for e in est_ft],
        "waypoint_miss_m": waypoint_miss_ft * FT_TO_M,
        "waypoint_time_s": [t_wp],
        "duplicate_tracks": duplicates,
        "track_obstacle": tob,
        "criteria": criteria,
        "passed": all(c["ok"] for c in criteria.values()),
    }
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


LONE = [(300.0, 0.0, -122.0)]
PAIR = [(300.0, 0.0, -122.0), (300.0, 40.0, -122.0)]  # 131 ft apart < 2·(100 + 10) ft


def test_a_passing_flight_has_no_cause(tmp_path):
    sc = _scenario(tmp_path, PAIR)
    run = _run(tmp_path, seps_ft=[110.0, 150.0], est_ft=[0.5, 0.5])
    assert classify_failure(run, sc) == ()


def test_cluster_needs_a_good_estimate_and_a_near_neighbour(tmp_path):
    run = _run(tmp_path, seps_ft=[60.0, 150.0], est_ft=[0.3, 0.5])
    assert classify_failure(run, _scenario(tmp_path, PAIR)) == ("cluster",)
    # the same flight past a lone sphere: not a cluster, and nothing else explains it
    assert classify_failure(run, _scenario(tmp_path, LONE)) == ("other",)


def test_lost_association_is_duplicates_in_a_flight_that_broke_separation(tmp_path):
    sc = _scenario(tmp_path, LONE)
    run = _run(tmp_path, seps_ft=[40.0], est_ft=[0.3], duplicates=5,
               tracks={"0": "s0", "1": "s0"})  # fmt: skip
    assert "lost_association" in classify_failure(run, sc)
    ok = _run(tmp_path, seps_ft=[110.0], est_ft=[0.3], duplicates=5)
    assert classify_failure(ok, sc) == ()  # duplicates alone do not fail a flight


def test_estimation_error_and_no_detection(tmp_path):
    sc = _scenario(tmp_path, PAIR)
    far = _run(tmp_path, seps_ft=[40.0, 150.0], est_ft=[600.0, 0.5])
    causes = classify_failure(far, sc)
    assert "estimation_error" in causes and "cluster" not in causes
    none = _run(tmp_path, seps_ft=[40.0, 150.0], est_ft=[None, 0.5], tracks={"1": "s1"})
    assert "no_detection" in classify_failure(none, sc)


def test_late_critical(tmp_path):
    sc = _scenario(tmp_path, LONE)
    assert "late_critical" in classify_failure(_run(tmp_path, seps_ft=[50.0], est_ft=[0.3],
                                                    critical_at_s=1.0), sc)  # fmt: skip
    assert "late_critical" not in classify_failure(_run(tmp_path, seps_ft=[50.0], est_ft=[0.3],
                                                        critical_at_s=4.0), sc)  # fmt: skip


def test_acceleration_limited(tmp_path):
    sc = _scenario(tmp_path, LONE)
    at_limit = _run(tmp_path, seps_ft=[50.0], est_ft=[0.3], acc_cmd=4.0)
    assert classify_failure(at_limit, sc) == ("acceleration_limited",)
    below = _run(tmp_path, seps_ft=[50.0], est_ft=[0.3], acc_cmd=3.0)
    assert "acceleration_limited" not in classify_failure(below, sc)


@pytest.mark.parametrize(
    ("vref_d", "vel_d", "mission_top", "limited"),
    [
        (5.0, 2.9, "", True),
        (-6.0, -3.9, "", True),
        (3.0, 2.9, "", True),  # held at the limit: the companion clamps to it (layout 0191)
        (5.0, 1.0, "", False),
        (2.9, 2.9, "", False),
        (1.5, 1.2, "descent_rate_max_m_s = 1.5", True),  # the mission's lower limit
        (1.4, 1.2, "descent_rate_max_m_s = 1.5", False),
        (1.5, 1.2, "", False),  # the shim's 3 m/s: nowhere near it
    ],
)
def test_vertical_rate_limited_needs_the_reference_at_the_vertical_limit(
    tmp_path, vref_d, vel_d, mission_top, limited
):
    sc = _scenario(tmp_path, LONE, top=mission_top)
    run = _run(tmp_path, seps_ft=[50.0], est_ft=[0.3], vref_d=vref_d, vel_d=vel_d)
    assert ("vertical_rate_limited" in classify_failure(run, sc)) is limited


def test_waypoint_miss_with_nothing_in_view(tmp_path):
    sc = _scenario(tmp_path, LONE)
    quiet = _run(tmp_path, seps_ft=[110.0], est_ft=[0.3], waypoint_miss_ft=20.0,
                 last_seen_before_wp_s=15.0)  # fmt: skip
    d = diagnose(quiet, sc)
    assert (
        list(d) == ["waypoint_miss_nothing_in_view"]
        and "15.0 s" in d["waypoint_miss_nothing_in_view"][0]
    )
    busy = _run(tmp_path, seps_ft=[110.0], est_ft=[0.3], waypoint_miss_ft=20.0,
                last_seen_before_wp_s=1.0)  # fmt: skip
    assert classify_failure(busy, sc) == ("other",)


def test_association_errors_are_their_own_cause(tmp_path):
    # layout_0015 of seed 16: passed at 126 ft, estimates good, 65 association errors
    sc = _scenario(tmp_path, LONE)
    run = _run(tmp_path, seps_ft=[126.0], est_ft=[0.3])
    doc = json.loads((run / "metrics.json").read_text())
    doc["association_errors"] = 65
    doc["criteria"]["max_association_errors"] = {"limit": 0, "value": 65, "ok": False}
    doc["passed"] = False
    (run / "metrics.json").write_text(json.dumps(doc))
    d = diagnose(run, sc)
    assert list(d) == ["association"] and "65 measurements" in d["association"][0], d


def test_a_handover_at_the_offboard_loss_failsafe_is_its_own_cause(tmp_path):
    # dead_ahead under link_outage, its generic mission without on_offboard_loss =
    # "reengage": the companion handed over at the failsafe, the vehicle held 352 m short
    sc = _scenario(tmp_path, LONE)
    run = _run(tmp_path, seps_ft=[110.0], est_ft=[0.3], waypoint_miss_ft=math.inf)
    doc = json.loads((run / "metrics.json").read_text())
    doc["criteria"]["waypoint_miss_m"]["ok"] = False
    doc["criteria"]["mission_completed"] = {"limit": True, "value": False, "ok": False}
    doc["passed"] = False
    (run / "metrics.json").write_text(json.dumps(doc))
    assert classify_failure(run, sc) == ("other",)  # no handover logged: unexplained
    _write_csv(run / "companion/events.csv", {
        "t_s": np.array([math.nan, 0.1, 12.966]),
        "wall_s": np.array([1.0, 1.1, 3.2]),
        "kind": np.array(["start", "command", "handover"]),
        "text": np.array(["mission generic", "set mode OFFBOARD",
                          "vehicle left OFFBOARD for AUTO.LOITER"]),
    })  # fmt: skip
    d = diagnose(run, sc)
    assert list(d) == ["handed_over"], d
    assert "t = 13.0 s" in d["handed_over"][0] and "AUTO.LOITER" in d["handed_over"][0], d


def test_a_flight_that_did_not_run(tmp_path):
    sc = _scenario(tmp_path, LONE)
    (tmp_path / "empty").mkdir()
    assert classify_failure(tmp_path / "empty", sc) == ("not_flown",)


def test_every_cause_is_defined_in_the_campaign_docs():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "campaigns.md").read_text()
    for c in CAUSES:
        assert f"`{c}`" in doc, c


# --- 1,000 flights ---------------------------------------------------------------------


def _synthetic_campaign(n: int, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    results = []
    for i in range(n):
        sep = float(rng.normal(33.0, 2.0) if rng.random() > 0.1 else rng.uniform(3, 30))
        miss = float(abs(rng.normal(0, 0.5)) if rng.random() > 0.1 else rng.uniform(2, 40))
        failed = sep < D_M or miss > 1.524
        causes = list(rng.choice(list(CAUSES)[:7], size=2, replace=False)) if failed else []
        results.append({
            "scenario": f"layout_{i:04d}", "seed": 1, "passed": not failed,
            "min_separation_m": sep, "waypoint_miss_m": miss, "separation_limit_m": D_M,
            "waypoint_limit_m": 1.524, "causes": causes, "run_dir": f"/nowhere/layout_{i:04d}",
        })  # fmt: skip
    return results


def test_statistics_of_a_synthetic_campaign(tmp_path):
    results = _synthetic_campaign(1000)
    st = campaign_statistics(results)
    k = sum(r["passed"] for r in results)
    assert st["flights"] == 1000 and st["flights_passed"] == k
    lo, hi = st["pass_rate_interval"]
    p = k / 1000  # at n = 1,000 the Wilson width is close to the normal approximation's
    assert lo < p < hi and hi - lo == pytest.approx(
        2 * 1.96 * math.sqrt(p * (1 - p) / 1000), rel=0.02
    )
    assert st["flights_below_d"] == sum(r["min_separation_m"] < D_M for r in results)
    assert st["min_separation_m"]["min"] == min(r["min_separation_m"] for r in results)
    n_fail = sum(not r["passed"] for r in results)
    by = st["failures_by_cause"]
    assert sum(g["count"] for g in by.values()) == 2 * n_fail  # two causes per failure
    one = next(r for r in results if not r["passed"])
    for c in one["causes"]:
        assert f"{one['scenario']} seed 1" in by[c]["flights"]


def test_the_campaign_figure_and_page_read_at_1000_flights(tmp_path):
    results = _synthetic_campaign(1000)
    doc = {
        "passed": False, "flights": 1000, "flights_passed": sum(r["passed"] for r in results),
        "command": ["visavoid-sim", "campaign"], "statistics": campaign_statistics(results),
        "results": results,
    }  # fmt: skip
    import matplotlib.pyplot as plt

    made = []
    orig = plt.Figure.savefig

    def spy(fig, *a, **k):
        made.append(fig)
        return orig(fig, *a, **k)

    plt.Figure.savefig = spy
    try:
        plot_campaign(doc, tmp_path / "campaign.png")
    finally:
        plt.Figure.savefig = orig
    assert (tmp_path / "campaign.png").stat().st_size > 20_000
    for ax in made[0].axes:  # no per-flight tick labels anywhere: a handful each
        assert len([t for t in ax.get_xticklabels() if t.get_text()]) <= 12
    rows = [{"scenario": r["scenario"], "passed": r["passed"]} for r in results]
    write_page(doc, rows, tmp_path / "campaign.html")
    page = (tmp_path / "campaign.html").read_text()
    lo, hi = doc["statistics"]["pass_rate_interval"]
    assert f"{100 * lo:.1f} % – {100 * hi:.1f} %" in page and "Wilson" in page
    failed = next(r for r in results if not r["passed"])
    assert f"href='/nowhere/{failed['scenario']}/metrics.json'>{failed['scenario']} seed 1" in page
    for c in failed["causes"]:
        assert f"id='cause-{c}'" in page
