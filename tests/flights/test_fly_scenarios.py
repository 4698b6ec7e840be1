"""The other scenarios, flown end to end like `paper` (about 5 s each, so in the default suite)."""

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("scenario", ["dead_ahead", "three_obstacles", "two_in_view", "above_path"])
def test_scenario_passes_its_criteria(tmp_path, scenario, run_cli):
    r = run_cli("visavoid-sim", "fly", scenario, "--out", tmp_path, "--no-report")
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = [k for k, c in m["criteria"].items() if not c["ok"]]
    assert not failed, (failed, r.stdout)
    assert r.returncode == 0
    assert min(m["min_separation_m"]) >= m["criteria"]["min_separation_m"]["limit"]


def test_ground_start_arms_takes_off_and_flies_the_mission(tmp_path, run_cli):
    """A PX4 SITL vehicle starts landed and disarmed: the companion arms it, climbs on a
    transit leg to the avoiding leg's height, ramps up to the cruise speed from the hover
    and then flies the mission like the airborne scenarios."""
    import csv

    r = run_cli("visavoid-sim", "fly", "ground_start", "--out", tmp_path, "--no-report")
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = [k for k, c in m["criteria"].items() if not c["ok"]]
    assert not failed and r.returncode == 0, (failed, r.stdout)
    with open(tmp_path / "truth.csv", newline="") as f:
        truth = list(csv.DictReader(f))
    assert float(truth[0]["pos_d_m"]) > -1.0, "did not start on the ground"
    assert abs(float(truth[0]["vel_n_m_s"])) < 0.01
    with open(tmp_path / "companion" / "events.csv", newline="") as f:
        events = [(float(e["t_s"]), e["kind"], e["text"]) for e in csv.DictReader(f)]
    kinds = [k for _, k, _ in events]
    assert kinds.index("command") < kinds.index("arrived")  # armed before it flew
    assert any(k == "command" and t == "arm" for _, k, t in events)
    t_up = next(t for t, k, _ in events if k == "arrived")  # the transit leg settled
    at_top = min(truth, key=lambda row: abs(float(row["t_s"]) - t_up))
    assert float(at_top["pos_d_m"]) == pytest.approx(-100 * 0.3048, abs=0.5)
    assert abs(float(at_top["vel_n_m_s"])) < 0.3  # the avoiding leg began from the hover
    stats = json.loads((tmp_path / "serve_stats.json").read_text())
    assert stats["lockstep_stalls"] == 0


def _fly_regression(run_cli, tmp_path, name: str, preset: str) -> tuple[dict, list[str]]:
    """Fly sim/scenarios/regressions/<name>.toml at seed 1 under the fault ``preset``;
    asserts every criterion passed and returns (metrics, the companion's phase and rejoin
    event texts)."""
    import csv

    scenario = ROOT / "sim" / "scenarios" / "regressions" / f"{name}.toml"
    r = run_cli(
        "visavoid-sim", "fly", scenario, "--seed", "1", "--faults", preset,
        "--out", tmp_path, "--no-report",
    )  # fmt: skip
    m = json.loads((tmp_path / "metrics.json").read_text())
    failed = [k for k, c in m["criteria"].items() if not c["ok"]]
    assert not failed and r.returncode == 0, (failed, m["min_separation_ft"], r.stdout[-1500:])
    with open(tmp_path / "companion" / "events.csv", newline="") as f:
        texts = [e["text"] for e in csv.DictReader(f) if e["kind"] in ("phase", "rejoin")]
    return m, texts


@pytest.mark.parametrize("preset, slows", [("link_outage", True), ("companion_restart", False)])
def test_a_leg_resumed_next_to_a_sphere_slows_for_its_aiming_point(
    tmp_path, run_cli, preset, slows
):
    """Layout 279 of the 1,000-layout acceptance set (sim/scenarios/regressions): the leg
    resumes after the offboard outage (or the companion's restart) from 10 m/s 2 s before
    it passes two spheres. A leg resumed so once ramped up to the cruise speed and passed
    at 95.0 ft (layout 128, 100 ft asked); the resumed leg holds its speed while the
    command asks for half the limit and slows while it is at the limit. Under link_outage
    the aiming point is out of the limit's reach and the leg slows (107.4 ft). Under
    companion_restart, since the resumed reference keeps the vehicle's sideways speed
    (31ccc62), the point is within reach and the leg need not slow (106.4 ft; 103.6 ft
    at 76b14a3, when it slowed); _fly_regression asserts every criterion either way."""
    _, texts = _fly_regression(run_cli, tmp_path, "resume_near_sphere", preset)
    assert any("resumed at" in t for t in texts), f"the leg was not resumed: {texts}"
    slowed = any(t.startswith("ramp: slowing") for t in texts)
    assert slowed == slows, f"slowed: {slowed}, expected {slows}: {texts}"


def test_a_leg_resumed_with_the_holds_yaw_swing_goes_on_without_stopping(tmp_path, run_cli):
    """Layout 9 of the acceptance set under link_outage (sim/scenarios/regressions): the
    Hold leaves the vehicle's yaw 6.4 deg off the leg. Resumed only within 5 deg, it
    stopped to align and its flight ended at the scenario's 50 s limit with the final stop
    unfinished; now it resumes (RESUME_FACING_DEG) and the ramp keeps it clear of sphere3."""
    m, texts = _fly_regression(run_cli, tmp_path, "resume_yawed", "link_outage")
    assert not any(t.startswith("align") for t in texts), f"it stopped to align: {texts}"
    assert any("resumed at" in t for t in texts), texts
    assert m["sim_duration_s"] < 48.0, f"the flight took {m['sim_duration_s']:.1f} s of 50"


@pytest.mark.parametrize(
    "preset", ["link_outage", pytest.param("companion_restart", marks=pytest.mark.slow)]
)
def test_a_leg_resumed_mid_manoeuvre_keeps_its_sideways_speed(tmp_path, run_cli, preset):
    """Layout 349 of the acceptance set (sim/scenarios/regressions): the Hold comes in the
    middle of the manoeuvre round sphere1, and the leg resumes 1.6 s before it while the
    vehicle still moves 2.2 m/s away from the sphere. The resumed reference started at
    zero across the leg, braked that, and the flight passed at 99.4 ft (100 ft asked);
    from the vehicle's velocity it passes at 105 ft. _fly_regression asserts every
    criterion; here also that the first resumed setpoint kept the sideways speed."""
    import csv

    _, texts = _fly_regression(run_cli, tmp_path, "resume_mid_manoeuvre", preset)
    assert any("resumed at" in t for t in texts), f"the leg was not resumed: {texts}"
    with open(tmp_path / "companion" / "events.csv", newline="") as f:
        t_resumed = next(float(e["t_s"]) for e in csv.DictReader(f) if "resumed at" in e["text"])
    with open(tmp_path / "companion" / "frames.csv", newline="") as f:
        first = next(r for r in csv.DictReader(f) if float(r["t_s"]) >= t_resumed - 1e-9)
    v_e, vref_e = float(first["vel_e_m_s"]), float(first["vref_e_m_s"])
    assert v_e > 1.0, f"the vehicle moved {v_e:.2f} m/s east at the resume: not the case kept"
    assert abs(vref_e - v_e) < 0.5, f"east reference {vref_e:.2f} m/s, vehicle {v_e:.2f} m/s"
