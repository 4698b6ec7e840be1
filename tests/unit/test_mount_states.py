"""Camera-mount error carried as states of inverse-depth tracks (visavoid.core.tracker,
mount_sigma_rad): the measurement Jacobian and the initial covariance against finite
differences and Monte Carlo, the filter's NEES over seeded weaving passes with a mount
error drawn from its prior (within the chi-square bounds), and the same passes with the
error carried as white pixel noise, or not at all (inconsistent: why the states exist)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from visavoid.core.avoider import Avoider, AvoiderConfig
from visavoid.core.camera import CameraModel
from visavoid.core.tracker import (
    Tracker,
    idp_cartesian,
    idp_init,
    idp_innovation,
    idp_position,
    mount_rotation,
)
from visavoid.core.types import InputError

CAM = CameraModel.from_hfov(640, 480, 60.0)
I3 = np.eye(3)
DT = 1.0 / 30.0
SPEED = 15.0
SIGMA_MOUNT = math.radians(1.0)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def test_mount_rotation_is_a_rotation_and_first_order_i_minus_skew():
    d = np.array([0.01, -0.02, 0.015])
    E = mount_rotation(d)
    np.testing.assert_allclose(E @ E.T, I3, atol=1e-12, err_msg="orthonormal")
    assert np.linalg.det(E) == pytest.approx(1.0)
    p = np.array([50.0, 3.0, -2.0])  # E(δ) p ≈ p - δ × p
    np.testing.assert_allclose(E @ p, p - np.cross(d, p), atol=1e-3 * np.linalg.norm(p))
    np.testing.assert_array_equal(mount_rotation(np.zeros(3)), I3)


def test_idp_jacobian_matches_finite_differences():
    R_CL = _rot_z(0.3)
    R_LA = _rot_z(0.1).T
    A = np.array([-4.0, 2.0, 1.0])
    # δ small: its columns are the left-perturbation Jacobian, exact to first order in |δ|
    y = np.array([0.12, -0.05, 1.0 / 70.0, 4e-5, -1.2e-4, 1.7e-4])
    C = np.diag([1e-4, 1e-4, 1e-5, 1e-4, 1e-4, 1e-4])
    res = idp_innovation(y, C, A, R_LA, CAM, R_CL)
    assert res is not None
    z, H, HCHt = res

    def h(yv):
        X, _ = idp_cartesian(yv, A, R_LA)
        return CAM.h(X, mount_rotation(yv[3:]) @ R_CL)

    np.testing.assert_allclose(z, h(y), atol=1e-9, err_msg="z_hat")
    H_fd = np.zeros_like(H)
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-8 if k == 2 else 1e-7
        H_fd[:, k] = (h(y + e) - h(y - e)) / (2 * e[k])
    np.testing.assert_allclose(H[:, :3], H_fd[:, :3], rtol=1e-5, err_msg="H (θ, φ, ρ)")
    np.testing.assert_allclose(H[:, 3:], H_fd[:, 3:], atol=1e-3 * np.abs(H_fd).max(), err_msg="H δ")
    np.testing.assert_allclose(HCHt, H @ C @ H.T, err_msg="H C H^T")
    _, J = idp_cartesian(y, A, R_LA)
    J_fd = np.zeros((3, 3))
    for k in range(3):
        e = np.zeros(6)
        e[k] = 1e-8 if k == 2 else 1e-7
        J_fd[:, k] = (idp_cartesian(y + e, A, R_LA)[0] - idp_cartesian(y - e, A, R_LA)[0]) / (
            2 * e[k]
        )
    np.testing.assert_allclose(J, J_fd, rtol=1e-5, err_msg="dX/d(θ, φ, ρ)")


def test_idp_init_is_the_covariance_of_the_initialisation_map():
    """(θ, φ, ρ) of the ray E(δ)ᵀ·n(z) in F_A with z ~ N(z, σ²), δ ~ N(0, σ_m²·I) and the
    depth r ~ N(r0, σ_r²) along the axis (ρ = 1/(r·|n|), linearised): Monte Carlo."""
    rng = np.random.default_rng(3)
    z = np.array([420.0, 300.0])
    r0, sr, sp = 90.0, 9.0, 1.0
    y, C = idp_init(z, sp, r0, sr, CAM, I3, SIGMA_MOUNT)
    N = 100_000
    zz = z + sp * rng.normal(size=(N, 2))
    n = np.c_[np.ones(N), (zz[:, 0] - CAM.cx) / CAM.fx, (zz[:, 1] - CAM.cy) / CAM.fy]
    d = SIGMA_MOUNT * rng.normal(size=(N, 3))
    ray = n + np.cross(d, n)  # E(δ)ᵀ n to first order
    th = np.arctan2(ray[:, 1], ray[:, 0])
    ph = np.arcsin(ray[:, 2] / np.linalg.norm(ray, axis=1))
    nn = np.linalg.norm(n[0:1])
    r = r0 + sr * rng.normal(size=N)
    rho = y[2] - (r - r0) / (r0 * r0 * nn)
    S = np.cov(np.c_[th, ph, rho, d].T)
    scale = np.sqrt(np.outer(np.diag(S), np.diag(S)))
    np.testing.assert_allclose(C / scale, S / scale, atol=0.02, err_msg="[θ, φ, ρ, δ] covariance")
    np.testing.assert_allclose(y[:2], [th.mean(), ph.mean()], atol=3e-4, err_msg="θ, φ")
    X, _ = idp_position(y, C, np.zeros(3), I3)
    np.testing.assert_allclose(X, r0 * np.array([1.0, *(z - (CAM.cx, CAM.cy)) / CAM.fx]),
                               rtol=1e-9, err_msg="x as (28)")  # fmt: skip


def _passes(n_pass: int, mount: str) -> tuple[np.ndarray, np.ndarray]:
    """Seeded weaving passes of a static obstacle through a Tracker; the camera's true
    attitude is E(δ)·R_CL with δ ~ N(0, (1 deg)²·I) drawn per pass, 1 px noise. Returns the
    position NEES (n_pass, 3) at three checkpoints and the final position errors (m).
    mount: "states" (mount_sigma_rad), "white" (the mount's σ carried as fx·σ px of white
    noise instead) or "none" (not carried)."""
    rng = np.random.default_rng(2026)
    checkpoints = (60, 120, 170)
    nees = np.zeros((n_pass, len(checkpoints)))
    err = np.zeros(n_pass)
    sp = 1.0
    sig = np.array([math.hypot(sp, CAM.fx * SIGMA_MOUNT) if mount == "white" else sp])
    for p in range(n_pass):
        tr = Tracker(
            CAM, ztest_threshold=1e9, sigma_X=0.0, sigma_r_m=25.0, r0_guess_m=200.0,
            mount_sigma_rad=SIGMA_MOUNT if mount == "states" else 0.0,
        )  # fmt: skip
        E = mount_rotation(SIGMA_MOUNT * rng.normal(size=3))
        depth = 200.0 + 25.0 * rng.normal()
        X = depth * np.array([1.0, math.tan(math.radians(6.0)), math.tan(math.radians(2.0))])
        V = np.array([SPEED, 0.0, 0.0])
        a = np.zeros(3)
        c = 0
        for k in range(checkpoints[-1] + 1):
            if k:  # the own-ship V, a over the last frame, as the tracker predicts with them
                a = np.array([0.0, 4.0 * math.sin(0.6 * k * DT), 1.3 * math.cos(0.6 * k * DT)])
                X = X - V * DT - 0.5 * a * DT * DT
            z = CAM.h(X, E) + rng.normal(0.0, sp, 2)
            tr.step(k * DT, DT if k else 0.0, V, a, z[None, :], sig, I3)
            V = V + a * DT
            (t,) = tr.tracks
            if k == checkpoints[c]:
                e = t.x - X
                nees[p, c] = e @ np.linalg.solve(t.P, e)
                c += 1
        err[p] = float(np.linalg.norm(tr.tracks[0].x - X))
    return nees, err


def test_mount_states_are_consistent_over_weaving_passes_and_white_noise_is_not():
    n = 200
    # 95 % bounds for the three checkpoints together (Bonferroni: 1.67 % each side)
    lo, hi = chi2.ppf([0.025 / 3, 1.0 - 0.025 / 3], 3 * n) / n
    nees, err = _passes(n, "states")
    mean = nees.mean(axis=0)
    assert ((mean > lo) & (mean < hi)).all(), (
        f"mount states: mean position NEES {mean}, 95 % bounds ({lo:.2f}, {hi:.2f})"
    )
    for other in ("white", "none"):
        nees_o, err_o = _passes(100, other)
        # a fixed error averaged as noise (or ignored): the covariance shrinks, the error not
        assert nees_o.mean(axis=0)[-1] > 10 * hi, f"{other}: mean NEES {nees_o.mean(axis=0)}"
        assert np.median(err) < 0.5 * np.median(err_o), (
            f"final position error median: states {np.median(err):.2f} m, "
            f"{other} {np.median(err_o):.2f} m"
        )
    assert err.max() < 5.0, f"mount states: worst final position error {err.max():.1f} m"


def _tracker(**kw) -> Tracker:
    """A tracker with mount states (the other parameters of test_tracker's)."""
    args = dict(ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0)
    return Tracker(CAM, **{**args, "mount_sigma_rad": SIGMA_MOUNT, **kw})


def _born(tr: Tracker):
    """The track born from one measurement at (400, 250) px, flying north at SPEED."""
    tr.step(0.0, 0.0, np.array([SPEED, 0, 0]), np.zeros(3), np.array([[400.0, 250.0]]),
            np.array([1.0]), I3)  # fmt: skip
    return tr.tracks[0]


def test_mount_states_track_carries_x_p_and_delta():
    trm = _tracker()
    t = _born(trm)
    assert t.C.shape == (6, 6) and not t.moving and t.velocity_cov is None
    np.testing.assert_array_equal(t.mount_rad, np.zeros(3))
    np.testing.assert_allclose(t.C[3:, 3:], SIGMA_MOUNT**2 * I3)
    n = np.array([1.0, (400.0 - CAM.cx) / CAM.fx, (250.0 - CAM.cy) / CAM.fy])
    np.testing.assert_allclose(t.x, 100.0 * n, rtol=1e-9, err_msg="x at birth, (28)")
    # 0.1 s later, straight on at 15 m/s: x moved by the own-ship motion, y did not
    y0 = t.y.copy()
    trm.step(0.1, 0.1, np.array([SPEED, 0, 0]), np.zeros(3), np.zeros((0, 2)), np.zeros(0), I3)
    np.testing.assert_allclose(t.x, 100.0 * n - [1.5, 0, 0], rtol=1e-9, err_msg="x predicted")
    np.testing.assert_array_equal(t.y, y0)
    assert np.all(np.linalg.eigvalsh(t.P) > 0)


def test_leg_frame_rotation_moves_the_anchor_not_the_state():
    t = _born(_tracker())
    x, P, y, C = t.x.copy(), t.P.copy(), t.y.copy(), t.C.copy()
    R = _rot_z(0.7).T
    t.rotate(R)
    np.testing.assert_allclose(t.x, R @ x, err_msg="x")
    np.testing.assert_allclose(t.P, R @ P @ R.T, err_msg="P")
    np.testing.assert_array_equal(t.y, y)
    np.testing.assert_array_equal(t.C, C)
    X, Pn = idp_position(t.y, t.C, t.anchor_m, t.R_LA)
    np.testing.assert_allclose(X, t.x, atol=1e-9, err_msg="x from the rotated anchor")
    np.testing.assert_allclose(Pn, t.P, atol=1e-9, err_msg="P from the rotated anchor")


def test_mount_states_need_the_static_ekf():
    for kw in ({"estimator": "ukf"}, {"motion_model": "constant_velocity"}):
        with pytest.raises(InputError, match="mount states are the static model's"):
            _tracker(**kw)
    with pytest.raises(InputError, match="mount_states"):
        AvoiderConfig(mount_sigma_rad=SIGMA_MOUNT, estimator="ukf")
    cfg = AvoiderConfig(mount_sigma_rad=SIGMA_MOUNT, estimator="ukf", mount_states=False)
    assert Avoider(cfg, CAM).tracker.mount_sigma_rad == 0.0


def test_idp_process_noise_is_the_position_noise_mapped_through_j():
    """σ_X²·dt·I on X, mapped into (θ, φ, ρ): J⁻¹·Q·J⁻ᵀ, here in closed form."""
    from visavoid.core.tracker import idp_predict

    y = np.array([0.3, -0.2, 1.0 / 80.0, 0.0, 0.0, 0.0])
    R_LA = _rot_z(0.4).T
    C = np.zeros((6, 6))
    _, Cn, (_, J) = idp_predict(y, C, np.zeros(3), R_LA, 0.1, np.zeros(3), np.zeros(3), 0.5)
    Ji = np.linalg.inv(J)
    np.testing.assert_allclose(Cn[:3, :3], 0.25 * 0.1 * Ji @ Ji.T, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(Cn[3:], np.zeros((3, 6)))
