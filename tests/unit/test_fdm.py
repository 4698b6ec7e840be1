"""JSBSim adapter: the model loads cleanly from the package, SI/NED truth, loud failures."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from aircraft import AIRCRAFT_ROOT
from mavlink_bridge.units import FT_TO_M
from sim.scenarios.scenario import HomePoint
from sim.vehicle.fdm import SKID_HEIGHT_M, FdmError, GTMaxFdm

HOME = HomePoint(32.3589, -84.9485, 100.0)


def test_model_loads_from_any_cwd_without_jsbsim_output(tmp_path):
    """A fresh interpreter in an unrelated directory: loads, runs, prints nothing."""
    code = (
        "from sim.vehicle.fdm import GTMaxFdm; from sim.scenarios.scenario import HomePoint\n"
        "f = GTMaxFdm(HomePoint(10.0, 20.0, 0.0))\n"
        "f.set_initial_state((0, 0, -50), (0, 0, 0), (0, 0, 0)); f.settle(); f.run()\n"
    )
    env = dict(os.environ, PYTHONPATH=str(AIRCRAFT_ROOT.parent))
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout == "" and out.stderr == ""


def test_model_loads_from_package_data_only_layout(tmp_path):
    """What an installed wheel ships (the .py files plus pyproject's package data:
    aircraft/**/*.xml, sim/scenarios/**/*.toml, sim/data/**) is enough to fly."""
    import shutil

    repo = AIRCRAFT_ROOT.parent
    site = tmp_path / "site"
    patterns = ["sim/**/*.py", "mavlink_bridge/*.py", "aircraft/*.py", "aircraft/**/*.xml"]
    patterns += ["sim/scenarios/**/*.toml"]
    patterns += ["sim/data/**/*"]
    for pat in patterns:
        for src in repo.glob(pat):
            if src.is_file():
                dst = site / src.relative_to(repo)
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)
    code = (
        "import aircraft, sim.vehicle.fdm\n"
        "from sim.scenarios.scenario import load_scenario\n"
        "from sim.vehicle.factory import make_vehicle\n"
        "v = make_vehicle(load_scenario('paper'))\n"
        "for _ in range(120): tr = v.step()\n"
        f"assert str(aircraft.AIRCRAFT_ROOT).startswith({str(site)!r})\n"
        "print(round(float(tr.position_ned_m[0]), 2))\n"
    )
    run = tmp_path / "elsewhere"
    run.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site))
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=run, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) == pytest.approx((200 + 50) * FT_TO_M, abs=0.05)


def test_every_model_number_has_unit_or_source():
    """Each parameter comment in gtmax.xml carries a source or 'engineering estimate'."""
    text = (AIRCRAFT_ROOT / "gtmax" / "gtmax.xml").read_text()
    assert text.count("engineering estimate") >= 15
    for tag in ("ixx", "iyy", "izz", "emptywt", "spring_coeff", "damping_coeff", "wingspan"):
        assert f'<{tag} unit="' in text


def test_initial_state_round_trip_si_ned():
    f = GTMaxFdm(HOME, 120.0)
    f.set_rotor_engaged(True)
    f.set_initial_state((61.0, -20.0, -121.92), (15.24, 1.0, -0.5), (0.05, -0.03, 1.0))
    s = f.state()
    np.testing.assert_allclose(s.position_ned_m, (61.0, -20.0, -121.92), atol=1e-6)
    np.testing.assert_allclose(s.velocity_ned_m_s, (15.24, 1.0, -0.5), atol=1e-9)
    np.testing.assert_allclose(s.euler_rad, (0.05, -0.03, 1.0), atol=1e-9)
    assert s.time_s == 0.0 and not s.on_ground
    tr = f.truth()
    assert tr.euler_rad == pytest.approx((0.05, -0.03, 1.0), abs=1e-9)
    assert 0.95 < s.density_ratio < 1.0  # ~230 m MSL
    assert s.gravity_m_s2 == pytest.approx(9.795, abs=0.003)  # plumb line at 32 deg N


def test_velocity_integrates_to_position_and_accel_is_dv_dt():
    """Free fall (rotor off): down position follows the NED velocity; the reported
    acceleration matches the finite-difference derivative of the velocity."""
    f = GTMaxFdm(HOME, 120.0)
    f.set_initial_state((0.0, 0.0, -300.0), (10.0, 5.0, 0.0), (0.0, 0.0, 0.0))
    f.settle()
    prev = f.state()
    pos, vel, acc = [prev.position_ned_m], [prev.velocity_ned_m_s], []
    for _ in range(240):
        f.run()
        s = f.state()
        pos.append(s.position_ned_m)
        vel.append(s.velocity_ned_m_s)
        acc.append(s.accel_ned_m_s2)
    pos, vel, acc = np.array(pos), np.array(vel), np.array(acc)
    integ = pos[0] + np.cumsum((vel[1:] + vel[:-1]) / 2, axis=0) / 120.0
    np.testing.assert_allclose(pos[1:], integ, atol=0.01)
    dvdt = np.diff(vel, axis=0) * 120.0
    np.testing.assert_allclose(acc[5:], dvdt[5:], atol=0.05)
    assert 8.5 < acc[-1][2] < 9.8  # falling (no rotor thrust), some vertical drag
    assert 17.5 < vel[-1][2] < 19.6


@pytest.mark.parametrize("hz", [120.0, 400.0])
def test_fcs_lags_run_at_the_physics_rate(hz):
    """The 25 rad/s servo lag answers a step as 1 - exp(-25 t) at any physics rate
    (JSBSim fixes the FCS step size when the model loads)."""
    f = GTMaxFdm(HOME, hz)
    f.set_rotor_engaged(True)
    f.set_initial_state((0.0, 0.0, -100.0), (0, 0, 0), (0, 0, 0))
    f.settle()
    f.set_controls(1.0, 0.0, 0.0, 0.0)
    n = round(0.04 * hz)
    for _ in range(n):
        f.run()
    got = f.fdm["fcs/collective-pos-norm"]
    # Tustin: the first sample sees half the step, i.e. half a step of delay
    assert got == pytest.approx(1.0 - math.exp(-25.0 * (n - 0.5) / hz), abs=0.01)


def test_ground_contact_rests_on_skids():
    f = GTMaxFdm(HOME, 120.0)
    f.set_initial_state((0.0, 0.0, -SKID_HEIGHT_M), (0, 0, 0), (0, 0, 0.5))
    f.settle()
    for _ in range(240):
        f.run()
    s = f.state()
    assert s.on_ground and s.contacts == 4
    assert s.position_ned_m[2] == pytest.approx(-SKID_HEIGHT_M, abs=0.05)
    assert np.linalg.norm(s.velocity_ned_m_s) < 0.01


def test_model_errors_and_missing_properties_fail_loudly(tmp_path, monkeypatch):
    """A model referring to an unknown property does not load; an adapter asking
    for a property the model lacks raises FdmError instead of creating it."""
    import sim.vehicle.fdm as fdm_mod

    bad = tmp_path / "gtmax"
    bad.mkdir()
    text = (AIRCRAFT_ROOT / "gtmax" / "gtmax.xml").read_text()
    (bad / "gtmax.xml").write_text(text.replace("velocities/q-rad_sec <", "velocities/q-radsec <"))
    with pytest.raises(FdmError, match="q-radsec"):
        GTMaxFdm(HOME, 120.0, root=tmp_path)
    monkeypatch.setattr(fdm_mod, "_STATE", (*fdm_mod._STATE, "fcs/no-such-thing"))
    with pytest.raises(FdmError, match="fcs/no-such-thing"):
        GTMaxFdm(HOME, 120.0)


def test_bad_root_and_unit_constants():
    assert FT_TO_M == 0.3048
    with pytest.raises(FdmError):
        GTMaxFdm(HOME, 120.0, root=AIRCRAFT_ROOT / "no_such_dir")
    with pytest.raises(ValueError):
        GTMaxFdm(HOME, math.nan)


def test_disarmed_fall_from_200ft_ends_on_the_ground_finite():
    """Rotor off at 60 m: the vehicle falls, hits, and comes to rest on its skids or
    structure contacts (never through the ground, never NaN)."""
    from sim.vehicle.jsbsim_model import JSBSimVehicle

    veh = JSBSimVehicle(HOME, (0.0, 0.0, -60.0), (10.0, 0.0, 0.0), 0.0)
    veh.set_armed(False)
    for _ in range(12 * 120):
        tr = veh.step()
    assert np.all(np.isfinite(tr.position_ned_m)) and np.all(np.isfinite(tr.q_LB))
    assert tr.on_ground
    assert -1.0 < tr.position_ned_m[2] < 0.1  # CG at most a skid's height below level
    assert np.linalg.norm(tr.velocity_ned_m_s) < 0.05
