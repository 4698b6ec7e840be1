"""filterpy's UKF as the per-track estimator (``estimator = "ukf"``): agreement with the
EKF where h is nearly linear, NEES consistency of both, the seam and the mission key."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.tracker import (
    ESTIMATORS,
    EkfEstimator,
    Tracker,
    cv_init,
    ekf_init,
    ekf_update,
    innovation,
)
from visavoid.core.types import InputError
from visavoid.core.ukf_track import UkfEstimator

CAM = CameraModel.from_hfov(640, 480, 60.0)
I3 = np.eye(3)
DT = 1.0 / 30.0
SPEED = 15.0
EKF, UKF = EkfEstimator(), UkfEstimator(CAM)


def _near_linear_case(sigma_m: float):
    """A track 150 m ahead, 6° right, 2° down, position σ ``sigma_m`` per axis (a
    correlated P), and the linearisation scale ε = (σ / depth)²: h's second-order terms
    relative to its first-order ones."""
    X = 150.0 * np.array([1.0, math.tan(math.radians(6.0)), math.tan(math.radians(2.0))])
    A = np.array([[1.0, 0.3, -0.2], [0.3, 1.0, 0.1], [-0.2, 0.1, 1.0]])
    P = sigma_m**2 * A
    return X, P, (sigma_m / X[0]) ** 2


@pytest.mark.parametrize("sigma_m", [0.5, 2.0])
def test_ukf_innovation_and_update_agree_with_the_ekf_to_linearisation_error(sigma_m):
    """The UKF's predicted measurement and covariances carry h's second-order terms, the
    EKF's do not: they differ by O(ε) relative (measured: 0.23·f·ε px on z_hat, 0.55·ε on
    S and P), so the bounds below are a few times that and scale with ε."""
    X, P, eps = _near_linear_case(sigma_m)
    z_e, H, S_e = innovation(X, P, CAM, I3)
    z_u, _, S_u = UKF.innovation(X, P, CAM, I3)
    assert np.abs(z_u - z_e).max() <= 1.0 * CAM.fx * eps
    np.testing.assert_allclose(S_u, S_e, rtol=0, atol=2.0 * eps * np.abs(S_e).max())
    r = np.array([1.5, -1.0])  # px off the EKF's prediction
    z = z_e + r
    x_e, P_e = ekf_update(X, P, z, 1.0, CAM, I3)
    x_u, P_u = UKF.update(X, P, z, 1.0, CAM, I3)
    np.testing.assert_allclose(P_u, P_e, rtol=0, atol=2.0 * eps * np.abs(P).max())
    # the state moves by the gain times the predictions' gap, plus the gains' gap times r
    K = P @ H.T @ np.linalg.inv(S_e + np.eye(2))
    bound = np.linalg.norm(K, 2) * (CAM.fx * eps + eps * np.linalg.norm(r))
    assert np.abs(x_u - x_e).max() <= bound, (np.abs(x_u - x_e).max(), bound)


def test_agreement_degrades_with_the_linearisation_scale():
    """The gap is the linearisation error, not noise: S scales as σ², its second-order
    part as σ⁴, so 4x the σ gives 256x the gap."""
    gaps = []
    for sigma_m in (0.5, 2.0):
        X, P, _ = _near_linear_case(sigma_m)
        gaps.append(np.abs(UKF.innovation(X, P, CAM, I3)[2] - innovation(X, P, CAM, I3)[2]).max())
    assert 200.0 < gaps[1] / gaps[0] < 300.0, gaps


def test_predictions_are_the_ekfs_for_the_linear_process():
    rng = np.random.default_rng(3)
    x = np.array([100.0, 5.0, -3.0])
    P = np.diag([25.0, 1.0, 1.0])
    V, a = np.array([15.0, 1.0, -0.5]), np.array([0.0, 2.0, 1.0])
    got, want = UKF.predict(x, P, 0.1, V, a, 0.3), EKF.predict(x, P, 0.1, V, a, 0.3)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
    v, C = cv_init(x, P, 3.0)
    C[:3, 3:] = C[3:, :3] = 0.5 * np.diag(rng.uniform(0.1, 1.0, 3))
    got = UKF.cv_predict(x, v + 1.0, C, 0.1, V, a, 0.3, 0.2)
    want = EKF.cv_predict(x, v + 1.0, C, 0.1, V, a, 0.3, 0.2)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)


def test_cv_z_test_of_the_position_block_is_the_6_state_updates():
    """κ = 3 - n: the 6-state sigma points project onto the 3-state ones (ukf_track doc),
    so the z-test asked of (x, C[:3, :3]) sees the innovation covariance the update uses."""
    X, P, _ = _near_linear_case(8.0)
    v, C = cv_init(X, P, 4.0)
    C[:3, 3:] = C[3:, :3] = np.diag([2.0, -1.0, 0.5])
    S3 = UKF.innovation(X, P, CAM, I3)[2]
    f = UKF._ukf[6]
    UKF.cv_update(X, v, C, CAM.h(X, I3), 1.0, CAM, I3)
    np.testing.assert_allclose(f.S - np.eye(2), S3, rtol=1e-10, atol=1e-10)


def _nees(est, n_pass: int, seed: int) -> np.ndarray:
    """Mean NEES at three checkpoints over seeded passes: a static obstacle 7° right, 2°
    down, at a depth drawn from the initialisation prior N(r0, σ_r²), seen from a camera
    flying at 15 m/s that weaves across the line of sight (±1.5 m/s²); 1 px noise, matched."""
    rng = np.random.default_rng(seed)
    r0, sr, sp = 120.0, 15.0, 1.0
    az, el = math.radians(7.0), math.radians(2.0)
    checkpoints = (30, 90, 150)
    nees = np.zeros((n_pass, len(checkpoints)))
    for p in range(n_pass):
        X = (r0 + sr * rng.normal()) * np.array([1.0, math.tan(az), math.tan(el)])
        V = np.array([SPEED, 0.0, 0.0])
        x, P = ekf_init(CAM.h(X, I3) + rng.normal(0.0, sp, 2), sp, r0, sr, CAM, I3)
        c = 0
        for k in range(1, checkpoints[-1] + 1):
            a = np.array([0.0, 1.5 * math.sin(0.7 * k * DT), 0.0])
            X = X - V * DT - 0.5 * a * DT * DT
            x, P = est.predict(x, P, DT, V, a, 0.0)
            V = V + a * DT
            res = est.update(x, P, CAM.h(X, I3) + rng.normal(0.0, sp, 2), sp, CAM, I3)
            assert res is not None
            x, P = res
            if k == checkpoints[c]:
                e = x - X
                nees[p, c] = e @ np.linalg.solve(P, e)
                c += 1
    return nees.mean(axis=0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_both_estimators_are_consistent_over_150_seeded_passes(name):
    n = 150
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    mean = _nees(EKF if name == "ekf" else UKF, n, seed=2028)
    assert ((mean > lo) & (mean < hi)).all(), f"{name}: NEES {mean}, 95 % ({lo:.2f}, {hi:.2f})"


def test_default_tracker_runs_the_unchanged_ekf_functions():
    tr = Tracker(CAM, ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0)
    assert isinstance(tr.estimator, EkfEstimator)
    assert tr.estimator.update is ekf_update and tr.estimator.innovation is innovation
    assert AvoiderConfig().estimator == "ekf"


def test_ukf_tracker_associates_two_obstacles_without_swap():
    rng = np.random.default_rng(11)
    tr = Tracker(
        CAM, ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0, estimator="ukf"
    )
    X1 = np.array([100.0, 0.0, 0.0])
    X2 = np.array([100.0, 100.0 * math.tan(math.radians(5.0)), 0.0])
    V = np.array([SPEED, 0.0, 0.0])
    ids: dict[int, set] = {0: set(), 1: set()}
    for k in range(90):
        rel = [X1 - V * k * DT, X2 - V * k * DT]
        order = rng.permutation(2)
        z = np.array([CAM.h(rel[i], I3) + rng.normal(0.0, 1.0, 2) for i in order])
        res = tr.step(k * DT, DT if k else 0.0, V, np.zeros(3), z, np.full(2, 3.0), I3)
        for slot, i in enumerate(order):
            ids[int(i)].add(res.measurement_track_ids[slot])
    assert len(tr.tracks) == 2
    assert len(ids[0]) == len(ids[1]) == 1 and ids[0] != ids[1]


def test_bad_estimator_is_named():
    with pytest.raises(InputError, match=r"AvoiderConfig\.estimator"):
        AvoiderConfig(estimator="kalman")
    with pytest.raises(InputError, match="estimator"):
        Tracker(CAM, ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=1.0,
                estimator="pf")  # fmt: skip
    av = Avoider(AvoiderConfig(estimator="ukf"), CAM)
    assert isinstance(av.tracker.estimator, UkfEstimator)


def test_mission_estimator_round_trips_and_a_bad_value_names_the_key(tmp_path):
    from tests.unit.test_mission import BASE, _write
    from visavoid.companion import mission as mission_mod
    from visavoid.companion.mission import MissionError, load_mission

    assert mission_mod.ESTIMATORS == ESTIMATORS

    def load(extra: str):
        return load_mission(_write(tmp_path, BASE.replace("[avoidance]", "[avoidance]\n" + extra)))

    assert load("").avoidance.estimator == "ekf"
    m = load('estimator = "ukf"')
    assert m.avoidance.estimator == "ukf"
    # and the companion's avoider flies with it
    from visavoid.companion.entry import make_avoider

    assert isinstance(make_avoider(m, CAM).tracker.estimator, UkfEstimator)
    for bad in ('estimator = "UKF"', "estimator = 1"):
        with pytest.raises(MissionError, match=r"avoidance\.estimator"):
            load(bad)


def test_bench_reads_layouts_as_plain_toml_and_does_not_import_sim(tmp_path):
    import subprocess
    import sys

    from visavoid.bench.estimators import CLUTTER_FT, read_layout

    p = tmp_path / "l.toml"
    p.write_text(
        'name = "two"\n[[obstacles]]\nposition_ft = [900.0, 10.0, -400.0]\nradius_ft = 20.0\n'
        "[[obstacles]]\nposition_m = [304.8, 0.0, -121.92]\nradius_m = 5.0\n"
    )
    name, obs = read_layout(p)
    assert name == "two"
    np.testing.assert_allclose(obs, [(900.0, 10.0, -400.0), (1000.0, 0.0, -400.0)])
    assert len(CLUTTER_FT) >= 5
    code = (
        "import sys, visavoid.bench.estimators\n"
        "print(any(m.split('.')[0] == 'sim' for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
