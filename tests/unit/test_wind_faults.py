"""[wind] and [faults]: parsing (errors naming the key, before anything flies), presets,
and the JSBSim wind: the cascade holds its velocity in a crosswind with turbulence."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.units import KT_TO_M_S
from sim.flights.faults import WindSpec, parse_preset_list, preset_names
from sim.scenarios.scenario import ScenarioError, load_scenario

PAPER = Path(__file__).resolve().parents[2] / "sim" / "scenarios" / "paper.toml"


def _scenario(tmp_path: Path, extra: str) -> Path:
    text = PAPER.read_text().replace('mission = "missions/paper.toml"', "")
    p = tmp_path / "s.toml"
    mission = PAPER.parent / "missions" / "paper.toml"
    cal = PAPER.parent.parent / "data" / "cameras" / "default_640x480.yaml"
    text = text.replace(
        'calibration = "../data/cameras/default_640x480.yaml"', f'calibration = "{cal}"'
    )
    p.write_text(f'mission = "{mission}"\n' + text + "\n" + extra)
    return p


def test_wind_table_parsed_in_si(tmp_path):
    sc = load_scenario(
        _scenario(tmp_path, '[wind]\nspeed_ft_s = 33.76\nfrom_deg = 90\nturbulence = "moderate"\n')
    )
    assert sc.wind.speed_m_s == pytest.approx(33.76 * 0.3048)
    n, e, d = sc.wind.velocity_ned_m_s()
    # from the east: the air moves west
    assert e == pytest.approx(-33.76 * 0.3048) and abs(n) < 1e-9 and d == 0.0
    assert sc.wind.turbulence == "moderate"


@pytest.mark.parametrize(
    "extra, key",
    [
        ("[wind]\nspeed_kt = 20\n", "wind.speed_kt"),
        ("[wind]\nspeed_m_s = 5\nspeed_ft_s = 16\n", "wind.speed"),
        ('[wind]\nturbulence = "strong"\n', "wind.turbulence"),
        ("[wind]\nspeed_m_s = -3\n", "wind.speed_m_s"),
        ("[wind]\nfrom_dge = 90\n", "wind.from_dge"),
        ("[faults]\nframe_drop_prob = 1.5\n", "faults.frame_drop_prob"),
        ("[faults]\nframe_drop_prb = 0.1\n", "faults.frame_drop_prb"),
        ("[faults]\nframe_drop_burst = 2.5\n", "faults.frame_drop_burst"),
        ("[faults]\nmount_error_deg = [1, 1]\n", "faults.mount_error_deg"),
        ("[faults]\nmotion_blur = 1\n", "faults.motion_blur"),
        ("[faults]\noffboard_outage_at_s = 10\n", "faults.offboard_outage_s"),
        ("[faults]\ndistractors = -1\n", "faults.distractors"),
        ("[faults]\ncompanion_kill_at_s = 0\n", "faults.companion_kill_at_s"),
    ],
)
def test_bad_wind_or_fault_key_is_named(tmp_path, extra, key):
    with pytest.raises(ScenarioError) as e:
        load_scenario(_scenario(tmp_path, extra))
    assert f"'{key}" in str(e.value)


def test_misspelt_fault_key_suggests_the_real_one(tmp_path):
    with pytest.raises(ScenarioError, match="did you mean 'telemetry_drop_prob'"):
        load_scenario(_scenario(tmp_path, "[faults]\ntelemetry_drop_prb = 0.1\n"))


def test_presets_exist_and_apply_over_a_scenario():
    assert {
        "gusty", "lossy_camera", "noisy_nav", "miscalibrated", "link_outage",
        "companion_restart", "distractors",
    } <= set(preset_names())  # fmt: skip
    sc = load_scenario("paper", faults=("gusty", "lossy_camera"))
    assert sc.wind.speed_m_s == pytest.approx(15 * KT_TO_M_S, rel=1e-3)
    assert sc.wind.turbulence == "moderate"
    assert sc.faults.frame_drop_prob == 0.1 and sc.faults.frame_drop_burst == 3
    assert sc.fault_presets == ("gusty", "lossy_camera")
    assert load_scenario("paper").faults.active() == []


def test_unknown_preset_is_named():
    with pytest.raises(
        ValueError, match=r"unknown fault preset 'lossy_camra'.*did you mean 'lossy_camera'"
    ):
        parse_preset_list("gusty,lossy_camra")


def test_cascade_rejects_crosswind_and_turbulence():
    """20 kt from the east across a northbound 50 ft/s cruise, moderate turbulence: the
    velocity loop's integral and the drag feed-forward on the air-relative velocity keep
    the ground velocity on its setpoint; without the drag feed-forward it is worse."""
    from sim.autopilot.cascade import AttitudeGains
    from sim.scenarios.scenario import PX4_SITL_HOME
    from sim.vehicle.jsbsim_model import JSBSimVehicle

    wind = WindSpec(20 * KT_TO_M_S, 90.0, "moderate")
    v0 = (15.24, 0.0, 0.0)
    errs = {}
    for comp in (True, False):
        veh = JSBSimVehicle(
            PX4_SITL_HOME, (0.0, 0.0, -122.0), v0, wind=wind, seed=5,
            gains=AttitudeGains(drag_compensation=comp),
        )  # fmt: skip
        e, winds = [], []
        for _ in range(int(8 * veh.physics_hz)):
            tr = veh.step()
            e.append(np.linalg.norm(tr.velocity_ned_m_s - v0))
            winds.append(veh.wind_ned_m_s())
        errs[comp] = max(e)
        w = np.array(winds)
    # the wind is there: steady part from the east, turbulence on top
    assert w[:, 1].mean() == pytest.approx(-20 * KT_TO_M_S, abs=1.5)
    assert w.std(axis=0).max() > 0.3
    assert errs[True] < 0.15, errs
    assert errs[False] > 2 * errs[True], errs
    assert math.isfinite(errs[False])


def test_campaign_fault_arms_and_breakdown(tmp_path):
    from sim.campaign.run import parse_fault_arms, sweep_factors
    from sim.campaign.stats import pass_rates_by_factor

    assert parse_fault_arms("gusty,lossy_camera+noisy_nav") == ["gusty", "lossy_camera+noisy_nav"]
    assert set(parse_fault_arms("all")) == set(preset_names())
    with pytest.raises(ValueError, match="gustyy"):
        parse_fault_arms("gustyy")
    (f,) = sweep_factors(argparse.Namespace(faults="gusty,noisy_nav"))
    assert (f.name, f.values, f.fly_option) == ("faults", ("gusty", "noisy_nav"), "--faults")
    res = [
        {"factors": {"faults": "gusty"}, "passed": True},
        {"factors": {"faults": "gusty"}, "passed": False},
        {"factors": {"faults": "noisy_nav"}, "passed": True},
    ]
    br = pass_rates_by_factor(res)["faults"]
    assert br["gusty"]["flights"] == 2 and br["gusty"]["flights_passed"] == 1
    assert br["noisy_nav"]["pass_rate"] == 1.0
    lo, hi = br["gusty"]["pass_rate_interval"]
    assert 0.0 < lo < 0.5 < hi < 1.0


@pytest.mark.parametrize("psi_deg", [90.0, -135.0, 333.0])
def test_a_turned_scenarios_wind_turns_with_its_route(tmp_path, psi_deg):
    """``turn`` rotates the world about the vertical: the steady wind, a velocity of that
    world, turns as the start velocity does, so a turned paper_wind meets the same
    crosswind relative to its route (the turbulence and its speed unchanged)."""
    from sim.scenarios.turn import R_turn, turn_scenario

    base = load_scenario("paper_wind")
    turned = load_scenario(turn_scenario("paper_wind", psi_deg, tmp_path))
    want = R_turn(psi_deg) @ base.wind.velocity_ned_m_s()
    got = turned.wind.velocity_ned_m_s()
    assert np.allclose(got, want, atol=1e-9), f"wind {got} m/s turned {psi_deg} deg, want {want}"
    assert 0.0 <= turned.wind.from_deg < 360.0, turned.wind.from_deg
    assert (turned.wind.speed_m_s, turned.wind.turbulence) == (
        base.wind.speed_m_s,
        base.wind.turbulence,
    )
