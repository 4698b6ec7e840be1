"""Scenario files: the shared schema loads, converts units once, and names bad keys."""

from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import ScenarioError, load_scenario


def test_paper_scenario_loads_in_si():
    sc = load_scenario("paper")
    np.testing.assert_allclose(sc.start.position_ned_m, np.array([200, 0, -400]) * FT_TO_M)
    np.testing.assert_allclose(sc.start.velocity_ned_m_s, np.array([50, 0, 0]) * FT_TO_M)
    assert [o.name for o in sc.obstacles] == ["obstacle1", "obstacle2"]
    np.testing.assert_allclose(sc.obstacles[0].position_ned_m, np.array([600, 50, -420]) * FT_TO_M)
    assert sc.obstacles[1].radius_m == pytest.approx(20 * FT_TO_M)
    assert sc.pass_criteria["min_separation_m"] == pytest.approx(100 * FT_TO_M)
    assert sc.camera.calibration.is_file()


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


BASE = """
[vehicle]
model = "point_mass"
[home]
lat_deg = 10.0
lon_deg = 20.0
alt_m = 0.0
[start]
position_m = [0.0, 0.0, -10.0]
"""


def test_minimal_scenario(tmp_path):
    sc = load_scenario(_write(tmp_path, BASE))
    assert sc.vehicle_model == "point_mass"
    assert sc.obstacles == ()


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        ("[camera]\nrate = 3\n", "camera.rate"),
        ("bogus = 1\n", "bogus"),
        ("[[obstacles]]\nposition_m = [1, 2, 3]\nradius_m = -1\n", "obstacles[0].radius_m"),
        ("[[obstacles]]\nposition_m = [1, 2, 3]\nradius_m = 1\nradius_ft = 3\n", "radius"),
        ("[[obstacles]]\nposition_m = [1, 2]\nradius_m = 1\n", "obstacles[0].position_m"),
        ("[camera]\ncalibration = 'nope.yaml'\n", "camera.calibration"),
    ],
)
def test_bad_keys_are_named(tmp_path, extra, names):
    text = BASE + extra if not extra.startswith("bogus") else extra + BASE
    with pytest.raises(ScenarioError, match=names.replace("[", r"\[").replace("]", r"\]")):
        load_scenario(_write(tmp_path, text))


def test_missing_file_and_unknown_name(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no-such-scenario")


def test_a_misspelt_scenario_key_is_named_with_the_key_meant(tmp_path):
    src = Path(__file__).resolve().parents[2] / "sim/scenarios/paper.toml"
    text = src.read_text().replace('calibration = "../data', f'calibration = "{src.parent}/../data')
    text = text.replace(
        'mission = "missions/paper.toml"', f'mission = "{src.parent}/missions/paper.toml"'
    )
    bad = tmp_path / "s.toml"
    bad.write_text(text.replace("radius_ft = 20.0", "radius_fit = 20.0", 1))
    with pytest.raises(
        ScenarioError,
        match=r"'obstacles\[0\]\.radius_fit': unknown key "
        r"\(did you mean 'radius_ft'\?\)",
    ):
        load_scenario(bad)
    bad.write_text(text.replace("noise_px = 1.0", "nois_px = 1.0"))
    with pytest.raises(
        ScenarioError,
        match=r"'camera\.nois_px': unknown key "
        r"\(did you mean 'noise_px'\?\)",
    ):
        load_scenario(bad)
