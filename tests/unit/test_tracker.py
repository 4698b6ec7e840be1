"""EKF tracks: init (28) with errata 2, prediction, Joseph update, NEES consistency,
z-test association (one-to-one vs the paper's greedy rule)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from mavlink_bridge.rotations import euler_to_R
from visavoid.core.camera import CameraModel
from visavoid.core.tracker import (
    Track,
    Tracker,
    bearing_ztest,
    ekf_init,
    ekf_predict,
    ekf_update,
    innovation,
    ztest_value,
)

CAM = CameraModel.from_hfov(640, 480, 60.0)
I3 = np.eye(3)
DT = 1.0 / 30.0
SPEED = 15.0


def noisy_px(rng, X_L, R_CL, sigma):
    return CAM.h(X_L, R_CL) + rng.normal(0.0, sigma, 2)


def make_tracker(**kw):
    args = dict(ztest_threshold=3.0, sigma_X=0.1, sigma_r_m=15.0, r0_guess_m=100.0)
    args.update(kw)
    return Tracker(CAM, **args)


def test_init_is_the_covariance_of_the_initialisation_map():
    rng = np.random.default_rng(0)
    R_CL = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera facing east
    z = np.array([500.0, 100.0])
    r0, sr, sp = 90.0, 15.0, 2.0
    x, P = ekf_init(z, sp, r0, sr, CAM, R_CL)
    n = (z - (CAM.cx, CAM.cy)) / (CAM.fx, CAM.fy)
    np.testing.assert_allclose(R_CL @ x, r0 * np.r_[1.0, n])  # (28)
    # Monte Carlo of X = r·[1, n] with r ~ N(r0, σ_r²), n ~ N(n, (σ/f)²): its covariance is P0
    N = 200_000
    r = r0 + sr * rng.normal(size=N)
    nn = n + rng.normal(size=(N, 2)) * (sp / CAM.fx)
    X = R_CL.T @ (r[:, None] * np.c_[np.ones(N), nn]).T
    np.testing.assert_allclose(np.cov(X), P, rtol=0.02, atol=0.02 * np.abs(P).max())
    # the paper's block-diagonal form misses the depth/lateral correlation off axis
    P_paper = R_CL.T @ np.diag([sr**2, (r0 * sp / CAM.fx) ** 2, (r0 * sp / CAM.fy) ** 2]) @ R_CL
    assert np.abs(P - P_paper).max() > 0.2 * np.abs(P).max()


def test_prediction_is_eq_10_11():
    x, P = np.array([100.0, 5.0, -3.0]), np.diag([4.0, 1.0, 1.0])
    V, a = np.array([15.0, 1.0, -0.5]), np.array([0.0, 2.0, 1.0])
    xp, Pp = ekf_predict(x, P, 0.1, V, a, 0.3)
    np.testing.assert_allclose(xp, x - V * 0.1 - 0.5 * a * 0.01)
    np.testing.assert_allclose(Pp, P + 0.09 * 0.1 * I3)


def test_unseen_tracks_are_only_predicted():
    tr = make_tracker()
    R_CL = I3
    tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), np.array([[330.0, 250.0]]), np.array([1.0]), R_CL)
    x0, P0 = tr.tracks[0].x.copy(), tr.tracks[0].P.copy()
    V, a = np.array([15.0, 0.5, 0.0]), np.array([0.0, 1.0, 0.0])
    res = tr.step(DT, DT, V, a, np.zeros((0, 2)), np.zeros(0), R_CL)
    assert res.updated_ids == () and res.born_ids == ()
    np.testing.assert_allclose(tr.tracks[0].x, x0 - V * DT - 0.5 * a * DT**2)
    np.testing.assert_allclose(tr.tracks[0].P, P0 + 0.01 * DT * I3)
    assert tr.tracks[0].n_updates == 1


def test_joseph_update_keeps_P_symmetric_positive_definite():
    rng = np.random.default_rng(5)
    X_true = np.array([150.0, 20.0, -8.0])
    x, P = ekf_init(CAM.h(X_true, I3), 0.01, 100.0, 50.0, CAM, I3)
    pos = np.zeros(3)
    for _ in range(3000):  # very precise pixels: the classic P = (I-KH)P form loses SPD here
        pos = pos + np.array([SPEED * DT, 0.3 * DT, 0.0])
        x, P = ekf_predict(x, P, DT, np.array([SPEED, 0.3, 0.0]), np.zeros(3), 0.0)
        if not CAM.in_view((X_true - pos)[None])[0]:
            break
        z = noisy_px(rng, X_true - pos, I3, 0.01)
        res = ekf_update(x, P, z, 0.01, CAM, I3)
        assert res is not None
        x, P = res
        assert np.array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0.0
    assert np.linalg.norm(x - (X_true - pos)) < 0.5


def nees_passes(n_pass: int, *, paper_P0: bool) -> np.ndarray:
    """Mean NEES at three checkpoints over seeded bearing-only passes (1 px noise, matched).

    Each pass: the vehicle flies straight at 15 m/s; the obstacle is 7° right / 2° down of
    the axis at a true depth drawn from the initialisation prior N(r0, σ_r²)."""
    rng = np.random.default_rng(2026)
    r0, sr, sp = 120.0, 15.0, 1.0
    az, el = np.radians(7.0), np.radians(2.0)
    checkpoints = (30, 90, 150)
    nees = np.zeros((n_pass, len(checkpoints)))
    V = np.array([SPEED, 0.0, 0.0])
    for p in range(n_pass):
        depth = r0 + sr * rng.normal()
        X = depth * np.array([1.0, np.tan(az), np.tan(el)])
        z0 = noisy_px(rng, X, I3, sp)
        x, P = ekf_init(z0, sp, r0, sr, CAM, I3)
        if paper_P0:  # eq. (28) block-diagonal, with the units corrected to r0²R
            P = np.diag([sr**2, (r0 * sp / CAM.fx) ** 2, (r0 * sp / CAM.fy) ** 2])
        c = 0
        for k in range(1, checkpoints[-1] + 1):
            X = X - V * DT
            x, P = ekf_predict(x, P, DT, V, np.zeros(3), 0.0)
            res = ekf_update(x, P, noisy_px(rng, X, I3, sp), sp, CAM, I3)
            assert res is not None
            x, P = res
            if k == checkpoints[c]:
                e = x - X
                nees[p, c] = e @ np.linalg.solve(P, e)
                c += 1
    return nees.mean(axis=0)


def test_ekf_is_consistent_over_200_bearing_only_passes():
    n = 200
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    mean = nees_passes(n, paper_P0=False)
    assert ((mean > lo) & (mean < hi)).all(), (mean, lo, hi)


def test_paper_block_diagonal_P0_is_inconsistent():
    """DESIGN errata 2: without the depth/lateral correlation the filter is overconfident."""
    n = 100
    hi = chi2.ppf(0.975, 3 * n) / n
    mean = nees_passes(n, paper_P0=True)
    assert mean[0] > 3 * hi, mean


def pass_two_obstacles(tracker, rng, X1, X2, n_frames, noise_px):
    """Straight pass at 15 m/s; both obstacles measured every frame (order shuffled)."""
    V = np.array([SPEED, 0.0, 0.0])
    ids = {0: [], 1: []}
    for k in range(n_frames):
        t = k * DT
        rel = [X1 - V * t, X2 - V * t]
        assert CAM.in_view(np.array(rel)).all()
        order = rng.permutation(2)
        z = np.array([noisy_px(rng, rel[i], I3, noise_px) for i in order])
        res = tracker.step(t, DT if k else 0.0, V, np.zeros(3), z, np.full(2, 3.0), I3)
        for slot, i in enumerate(order):
            ids[int(i)].append(res.measurement_track_ids[slot])
    return ids


@pytest.mark.parametrize("axis", [1, 2])
def test_two_obstacles_5deg_apart_make_exactly_two_tracks_without_swap(axis):
    rng = np.random.default_rng(42 + axis)
    half = np.tan(np.radians(2.5))
    X1, X2 = np.array([220.0, 0.0, 0.0]), np.array([200.0, 0.0, 0.0])
    X1[axis], X2[axis] = -half * 220.0, half * 200.0
    tracker = make_tracker(r0_guess_m=150.0, sigma_r_m=40.0)
    ids = pass_two_obstacles(tracker, rng, X1, X2, n_frames=300, noise_px=1.0)
    assert tracker.n_created == 2 and len(tracker.tracks) == 2
    assert set(ids[0]) == {ids[0][0]} and set(ids[1]) == {ids[1][0]}  # never swapped
    assert ids[0][0] != ids[1][0]
    for tid, X in ((ids[0][0], X1), (ids[1][0], X2)):  # and each converged on its obstacle
        tr = next(t for t in tracker.tracks if t.track_id == tid)
        assert np.linalg.norm(tr.x - (X - np.array([SPEED, 0, 0]) * 299 * DT)) < 3.0


def two_track_trap(assignment):
    """Track A young and uncertain, track B converged 10 px to its right but biased 1.5 px.

    Measurement 0 is A's obstacle, measurement 1 is B's. Measurement 1 has the smaller
    z-test with A (A's wide innovation covariance) than with B."""
    tr = make_tracker(assignment=assignment, ztest_threshold=3.0)
    xa = 100.0 * np.array([1.0, 0.0, 0.0])
    xb = 100.0 * np.array([1.0, 10.0 / CAM.fx, 0.0])
    tr.tracks = [
        Track(0, xa, np.diag([225.0, 4.0, 4.0]), 0.0, 0.0, 1, 100.0),
        Track(1, xb, np.diag([1e-4, 1e-4, 1e-4]), 0.0, 0.0, 50, 100.0),
    ]
    tr.n_created = 2
    z = np.array([[CAM.cx, CAM.cy], [CAM.cx + 11.5, CAM.cy]])
    return tr, tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z, np.ones(2), I3)


def test_greedy_rule_14_gives_two_measurements_to_one_track():
    """The paper's per-measurement rule (14) failure mode, documented: each measurement
    picks its own least-z-test track, so both go to the uncertain track A (sequentially
    updating it with two different obstacles) and B, whose obstacle was seen, is only
    predicted. Gated one-to-one assignment gives each track its own measurement."""
    tr, res = two_track_trap("greedy")
    zt = res.ztest
    assert zt[1, 0] < zt[1, 1] <= 3.0  # measurement 1 passes B's gate but prefers A
    assert res.measurement_track_ids == (0, 0)
    assert res.updated_ids == (0,) and tr.tracks[0].n_updates == 3 and tr.tracks[1].n_updates == 50
    tr, res = two_track_trap("one_to_one")
    assert res.measurement_track_ids == (0, 1)
    assert set(res.updated_ids) == {0, 1}


def test_gate_at_3_with_matched_noise_rejects_a_fifth_of_true_pairs():
    """Documents why the default σ_px (3 px) is above the kinematic flight's 1 px: eq. (13)
    is χ²(2) for a correct pair, and P(χ²₂ > 3) = e^-1.5 ≈ 22%. With σ matched to the noise
    every rejected correct measurement starts a spurious track."""
    rng = np.random.default_rng(3)
    X = np.array([200.0, 10.0, -5.0])
    V = np.array([SPEED, 0.0, 0.0])
    x, P = ekf_init(noisy_px(rng, X, I3, 1.0), 1.0, 200.0, 15.0, CAM, I3)
    zt = []
    for _ in range(300):  # the correct pair every frame, updates forced
        X = X - V * DT
        x, P = ekf_predict(x, P, DT, V, np.zeros(3), 0.0)
        z = noisy_px(rng, X, I3, 1.0)
        z_hat, _, HPHt = innovation(x, P, CAM, I3)
        zt.append(ztest_value(z - z_hat, HPHt, 1.0))
        x, P = ekf_update(x, P, z, 1.0, CAM, I3)
    assert 0.15 < np.mean(np.array(zt) > 3.0) < 0.30  # 22% ± 2.4% (1σ binomial)
    # through the tracker: the paper's birth rule (every gated-out measurement starts a
    # track) makes spurious tracks with σ_px = 1; the birth gate (25) drops those
    # outliers instead; σ_px = 3 avoids them in the first place
    births = {}
    for sigma, zb in ((1.0, 0.0), (1.0, 25.0), (3.0, 0.0)):
        rng = np.random.default_rng(4)
        tracker = make_tracker(r0_guess_m=210.0, sigma_r_m=15.0, ztest_birth=zb)
        X = np.array([200.0, 10.0, -5.0])
        for k in range(300):
            z = noisy_px(rng, X - V * k * DT, I3, 1.0)[None]
            tracker.step(k * DT, DT if k else 0.0, V, np.zeros(3), z, np.full(1, sigma), I3)
        births[sigma, zb] = tracker.n_created
    assert births[1.0, 0.0] > 3
    assert births[1.0, 25.0] == 1 and births[3.0, 0.0] == 1


def test_birth_gate_drops_outliers_of_an_idle_track_but_not_a_new_neighbour():
    tr = make_tracker()
    x = np.array([100.0, 0.0, 0.0])
    tr.tracks = [Track(0, x, np.eye(3) * 1e-4, 0.0, 0.0, 50, 100.0)]
    tr.n_created = 1
    c = np.array([CAM.cx, CAM.cy])
    # alone, 2.5 px off (z-test 6.25 with σ 1): an outlier of track 0, no new track
    res = tr.step(
        0.0, 0.0, np.zeros(3), np.zeros(3), (c + np.array([2.5, 0.0]))[None], np.ones(1), I3
    )
    assert res.outliers == (0,) and res.born_ids == () and res.measurement_track_ids == (None,)
    # with track 0's own measurement present, the same detection is a second obstacle
    z = np.array([c, c + np.array([2.5, 0.0])])
    res = tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z, np.ones(2), I3)
    assert res.measurement_track_ids == (0, 1) and res.born_ids == (1,) and res.outliers == ()
    # far off (z-test 900 > 25): a new obstacle even while track 0 is idle
    res = tr.step(
        0.0, 0.0, np.zeros(3), np.zeros(3), (c + np.array([0.0, 30.0]))[None], np.ones(1), I3
    )
    assert res.born_ids == (2,)


def test_track_behind_the_camera_is_not_measured_and_no_nan():
    tr = make_tracker()
    tr.tracks = [Track(0, np.array([-20.0, 1.0, 0.0]), np.eye(3), 0.0, 0.0, 5, 100.0)]
    tr.n_created = 1
    assert innovation(tr.tracks[0].x, tr.tracks[0].P, CAM, I3) is None
    res = tr.step(
        0.1, 0.1, np.array([SPEED, 0, 0]), np.zeros(3), np.array([[320.0, 240.0]]), np.ones(1), I3
    )
    assert np.isinf(res.ztest[0, 0]) and res.born_ids == (1,)
    for t in tr.tracks:
        assert np.isfinite(t.x).all() and np.isfinite(t.P).all()


def test_update_that_would_put_the_obstacle_behind_the_camera_is_refused():
    """Off axis with a huge depth variance, a large residual linearises to a depth step
    past zero; the update is refused and the track keeps its prediction (no NaN)."""
    x, P = np.array([10.0, 2.0, 0.0]), np.diag([1e4, 1e-4, 1e-4])
    z = CAM.h(x, I3) + np.array([200.0, 0.0])
    assert CAM.pixel_in_image(*z)
    assert ekf_update(x, P, z, 1.0, CAM, I3) is None
    tr = make_tracker()
    tr.tracks = [Track(0, x, P, 0.0, 0.0, 3, 100.0)]
    tr.n_created = 1
    res = tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z[None], np.ones(1), I3)
    assert res.ztest[0, 0] < 3.0  # it was associated ...
    assert res.measurement_track_ids == (None,) and res.updated_ids == ()  # ... not applied
    np.testing.assert_array_equal(tr.tracks[0].x, x)
    assert tr.tracks[0].n_updates == 3 and tr.n_created == 1


def _confirm_two(tr: Tracker) -> None:
    """Three frames of two blobs 2 px apart on the axis, the vehicle still: two tracks,
    born in that order (r0 in creation order), confirmed."""
    two = np.array([[CAM.cx, CAM.cy], [CAM.cx + 2.0, CAM.cy]])
    for k in range(3):  # birth + 2 updates
        tr.step(k * DT, DT if k else 0.0, np.zeros(3), np.zeros(3), two, np.ones(2), I3)


def _one_blob(tr: Tracker, du_px: float, radius_px: float | None = None):
    """The fourth frame: one blob du_px right of the axis (its radius: radius_px)."""
    z = np.array([[CAM.cx + du_px, CAM.cy]])
    rad = None if radius_px is None else np.array([radius_px])
    return tr.step(3 * DT, DT, np.zeros(3), np.zeros(3), z, np.ones(1), I3, radius_px=rad)


@pytest.mark.parametrize("depth_order", [True, False])
def test_a_blob_two_tracks_gate_goes_to_the_nearer_one(depth_order):
    # two confirmed tracks nearly on one line of sight, 100 m and 250 m away (σ_r 15 m);
    # then one blob, nearer the far track's prediction but within the near one's gate:
    # the far sphere is behind the near one, the blob is the near one's
    tr = make_tracker(r0_guess_m=(100.0, 250.0), sigma_r_m=15.0, depth_order=depth_order)
    _confirm_two(tr)
    near, far = tr.tracks
    assert near.r0_m == 100.0 and far.r0_m == 250.0 and near.n_updates == far.n_updates == 3
    res = _one_blob(tr, 1.2)
    assert res.ztest[0, 0] <= 3.0 and res.ztest[0, 1] < res.ztest[0, 0], res.ztest
    expected = near.track_id if depth_order else far.track_id
    assert res.measurement_track_ids == (expected,), (
        f"depth_order={depth_order}: the blob went to track {res.measurement_track_ids}, "
        f"expected {expected} (near {near.track_id}, far {far.track_id})"
    )


def test_the_front_rule_leaves_a_blob_the_far_track_explains_much_better():
    # layout_0218 of seed 16: a far sphere larger in the image than the near one nearly
    # in front of it; the blob is the far one's disc (z 0.17 against 2.88 for the near)
    tr = make_tracker(r0_guess_m=(100.0, 250.0), sigma_r_m=15.0, depth_order=True)
    _confirm_two(tr)
    res = _one_blob(tr, 1.8)
    assert res.ztest[0, 0] > res.ztest[0, 1] + 2.0, res.ztest
    assert res.measurement_track_ids == (tr.tracks[1].track_id,)


def test_the_front_rule_leaves_a_blob_whose_tracks_ranges_overlap():
    # the same, but both tracks at 100 m +- 15 m: which is in front is not known
    tr = make_tracker(r0_guess_m=(100.0, 110.0), sigma_r_m=15.0, depth_order=True)
    _confirm_two(tr)
    res = _one_blob(tr, 1.2)
    assert res.measurement_track_ids == (tr.tracks[1].track_id,)


@pytest.mark.parametrize("du_px", [1.2, 1.8, 3.0])
def test_a_blob_both_tracks_are_predicted_inside_goes_to_neither(du_px):
    # the same two tracks, 2 px apart; one blob 10 px in radius holding both predictions:
    # the two spheres' discs together, its centre where the larger one is, the measurement
    # of neither: no update, no birth (at du 3 px the near track's own gate misses it and
    # only the far one gates it; it is still both spheres' blob). Without its radius the
    # front rule decides, as above.
    tr = make_tracker(r0_guess_m=(100.0, 250.0), sigma_r_m=15.0, depth_order=True)
    _confirm_two(tr)
    before = [t.n_updates for t in tr.tracks]
    res = _one_blob(tr, du_px, radius_px=10.0)
    if du_px == 3.0:
        assert res.ztest[0, 0] > 3.0 and res.ztest[0, 1] <= 3.0, res.ztest
    assert res.measurement_track_ids == (None,), res
    assert res.shared == (0,) and res.born_ids == () and not res.updated_ids, res
    assert [t.n_updates for t in tr.tracks] == before
    # a blob too small to hold the far track's prediction (2 px off): the front rule
    tr = make_tracker(r0_guess_m=(100.0, 250.0), sigma_r_m=15.0, depth_order=True)
    _confirm_two(tr)
    res = _one_blob(tr, 1.2, radius_px=1.0)
    assert res.measurement_track_ids == (tr.tracks[0].track_id,) and res.shared == ()


def test_a_blob_two_tracks_at_one_range_are_inside_goes_to_one_of_them():
    # both tracks at 100 m +- 15 m (perhaps two tracks of one sphere): a blob holding both
    # predictions is not withheld -- that would starve both for as long as they coincide
    tr = make_tracker(r0_guess_m=(100.0, 110.0), sigma_r_m=15.0, depth_order=True)
    _confirm_two(tr)
    res = _one_blob(tr, 1.2, radius_px=10.0)
    assert res.shared == () and res.measurement_track_ids == (tr.tracks[1].track_id,), res


@pytest.mark.parametrize("reopen", [5, 0])
def test_a_confidently_wrong_track_is_reopened_by_its_outliers(reopen):
    # a track born at 100 m with σ_r 1 m for a sphere 150 m ahead, the vehicle sliding
    # sideways at 1 m/s: its measurements drift out of its gate, frame after frame just
    # outside it. Re-opened, it takes them again and converges on the sphere; without,
    # each is dropped as an outlier and the wrong estimate stays
    tr = make_tracker(r0_guess_m=100.0, sigma_r_m=1.0, sigma_X=0.0, reopen_frames=reopen)
    X0, V = np.array([150.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    zero = np.zeros(3)
    rng = np.random.default_rng(4)
    reopened = 0
    for k in range(360):  # 12 s at 30 Hz
        X = X0 - V * k * DT  # the sphere relative to the vehicle
        z = noisy_px(rng, X, I3, 0.5)[None]
        res = tr.step(k * DT, DT if k else 0.0, V, zero, z, np.ones(1), I3)
        reopened += len(res.reopened_ids)
    first = tr.tracks[0]
    err = float(np.linalg.norm(first.x - X))
    if reopen:
        assert reopened >= 1 and err < 5.0, f"re-opened {reopened} times, error {err:.1f} m"
        assert len(tr.tracks) == 1, [t.x for t in tr.tracks]
    else:  # the wrong track stays wrong; the drifting measurements start duplicates at r0
        assert reopened == 0 and err > 20.0, f"error {err:.1f} m without re-opening"
        assert len(tr.tracks) > 1


def _confirmed_then_unseen(tr, n_seen: int, R_unseen=I3, frames: int = 40) -> list[int]:
    """A sphere seen n_seen times at the image centre by a hovering vehicle, then frames
    with no measurement at all (camera attitude R_unseen) -> the frame (1-based) at which
    its track was deleted, for each deletion."""
    z0, zero = np.array([[320.0, 240.0]]), np.zeros(3)
    for k in range(n_seen):
        tr.step(k * DT, DT if k else 0.0, zero, zero, z0, np.ones(1), I3)
    assert len(tr.tracks) == 1 and tr.tracks[0].n_updates == n_seen
    gone = []
    for j in range(1, frames + 1):
        t = (n_seen + j) * DT
        res = tr.step(t, DT, zero, zero, np.zeros((0, 2)), np.zeros(0), R_unseen)
        gone += [j] * len(res.dropped_ids)
    return gone


def test_a_few_updates_track_the_view_no_longer_shows_is_deleted():
    """A box the detector took for a sphere in three frames is confirmed (3 updates), then
    never measured again while predicted at the image centre: deleted after
    miss_delete_frames frames; before, it coasted on as an obstacle (session 10: three
    waypoint misses under the distractors preset)."""
    assert _confirmed_then_unseen(make_tracker(confirm_updates=3, miss_delete_frames=15), 3) == [15]
    assert _confirmed_then_unseen(make_tracker(confirm_updates=3, miss_delete_frames=0), 3) == []


def test_an_established_track_is_kept_and_a_glimpse_that_left_the_view_is_not():
    # seen MISS_MAX_UPDATES times: an obstacle, kept as the paper keeps obstacles
    from visavoid.core.tracker import MISS_MARGIN_PX, MISS_MAX_UPDATES

    tr = make_tracker(confirm_updates=3, miss_delete_frames=15)
    assert _confirmed_then_unseen(tr, MISS_MAX_UPDATES) == []
    # a glimpse (3 updates) then predicted out of the view (the camera turned 90 deg away,
    # or a ground box's track coasting below the image): deleted after 15 frames; with the
    # deletion off it coasts on (session 11: the distractors' waypoint misses of 6-67 ft)
    R_away = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tr = make_tracker(confirm_updates=3, miss_delete_frames=15)
    assert _confirmed_then_unseen(tr, 3, R_unseen=R_away) == [15]
    tr = make_tracker(confirm_updates=3, miss_delete_frames=0)
    assert _confirmed_then_unseen(tr, 3, R_unseen=R_away) == []
    # predicted within MISS_MARGIN_PX of the border (a sphere half out of the image is not
    # measured at its centre): kept
    tr = make_tracker(confirm_updates=3, miss_delete_frames=15)
    cam = tr.camera
    a = math.atan((MISS_MARGIN_PX / 2 - cam.cx) / cam.fx)
    R_edge = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                       [0.0, 0.0, 1.0]])  # fmt: skip
    u = cam.h(np.array([100.0, 0.0, 0.0]), R_edge)[0]
    assert 0.0 < u < MISS_MARGIN_PX, u
    assert _confirmed_then_unseen(tr, 3, R_unseen=R_edge) == []


def test_a_glimpse_that_placed_its_obstacle_is_kept_out_of_view():
    # the glimpse of the test above, but its position known to within miss_keep_sigma_m
    # (layout 0189 under companion_restart: a restored track of 8 updates, σ 6.4 m, left
    # the view during the Hold and was deleted; its sphere was passed at 94 ft)
    R_away = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    probe = make_tracker(confirm_updates=3)
    _confirmed_then_unseen(probe, 3, frames=0)
    sigma_m = math.sqrt(float(np.linalg.eigvalsh(probe.tracks[0].P)[-1]))
    assert 10.0 < sigma_m < 20.0, sigma_m  # the range σ at birth (15 m), hardly shrunk
    for keep_m, gone in ((1.1 * sigma_m, []), (0.9 * sigma_m, [15])):
        tr = make_tracker(confirm_updates=3, miss_delete_frames=15, miss_keep_sigma_m=keep_m)
        got = _confirmed_then_unseen(tr, 3, R_unseen=R_away)
        assert got == gone, f"σ {sigma_m:.1f} m, keep within {keep_m:.1f} m: deleted at {got}"


def test_a_measurement_near_the_prediction_is_not_a_miss():
    # a measurement 25 px from the track's pixel, outside its gate, every frame (a blob
    # two spheres share, a neighbour): the track is not deleted
    tr = make_tracker(confirm_updates=3, miss_delete_frames=15, sigma_r_m=1.0)
    z0, zero = np.array([[320.0, 240.0]]), np.zeros(3)
    for k in range(3):
        tr.step(k * DT, DT if k else 0.0, zero, zero, z0, np.ones(1), I3)
    first = tr.tracks[0].track_id
    for j in range(1, 41):
        tr.step((3 + j) * DT, DT, zero, zero, np.array([[345.0, 240.0]]), np.ones(1), I3)
    assert first in [t.track_id for t in tr.tracks]


def _seated(tr, x, P, n_updates=20):
    """Put one track of state (x, P) (F_L, m) with n_updates into tracker tr -> the track."""
    track = Track(0, np.asarray(x, float), np.asarray(P, float), 0.0, 0.0, n_updates, 100.0)
    tr.tracks.append(track)
    tr.n_created = 1
    return track


def _ray(z_px, R_CL):
    ray_C = np.array([1.0, (z_px[0] - CAM.cx) / CAM.fx, (z_px[1] - CAM.cy) / CAM.fy])
    return R_CL.T @ (ray_C / np.linalg.norm(ray_C))


def test_the_bearing_ztest_is_the_pixel_ztest_on_the_axis():
    # to first order the two linearisations are one: on the optical axis, where a pixel is
    # an angle of 1/f, their z-values agree to the square of the residual's angle
    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.normal(size=(3, 3))
        P = A @ A.T + np.eye(3)
        x = np.array([rng.uniform(30.0, 300.0), 0.0, 0.0])
        z_hat, _, HPHt = innovation(x, P, CAM, I3)
        z_px = z_hat + rng.normal(0.0, 3.0, 2)
        pixel = ztest_value(z_px - z_hat, HPHt, 2.0)
        bearing = bearing_ztest(x, P, _ray(z_px, I3), 2.0 / CAM.fx)
        assert bearing == pytest.approx(pixel, rel=1e-3, abs=1e-6), (x, pixel, bearing)


# layout 0189 under companion_restart, t = 19.13 s (the vehicle rolled 21°): a track of
# sphere3 73° off the camera's axis, σ (6.4, 3.2, 1.5) m, and sphere1's blob in the
# lower-left corner of the image
R_0189 = euler_to_R(0.3630, 0.2231, -0.0320).T
X_0189 = np.array([10.59, -36.59, 1.02])
P_0189 = np.diag([6.45, 3.19, 1.49]) ** 2
Z_0189 = np.array([47.46, 455.29])


def test_a_track_far_outside_the_image_does_not_gate_a_blob_far_from_its_bearing():
    z_hat, _, HPHt = innovation(X_0189, P_0189, CAM, R_0189)
    assert not CAM.pixel_in_image(*z_hat), z_hat  # predicted ~1,600 px outside
    assert ztest_value(Z_0189 - z_hat, HPHt, 2.0) < 3.0  # the pixel gate took the blob
    bearing = bearing_ztest(X_0189, P_0189, _ray(Z_0189, R_0189), 2.0 / CAM.fx)
    assert bearing > 25.0, bearing  # 42° from its line of sight: not even an outlier
    tr = make_tracker()
    track = _seated(tr, X_0189, P_0189)
    res = tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), Z_0189[None], np.array([2.0]), R_0189)
    assert res.ztest[0, 0] == pytest.approx(bearing)
    assert track.n_updates == 20 and res.measurement_track_ids[0] != 0, res
    np.testing.assert_array_equal(track.x, X_0189)


def test_a_track_just_outside_the_image_still_takes_its_sphere_at_the_border():
    # a sphere re-entering the view: the track predicted 12 px left of the image, its
    # sphere's blob 3 px inside the left border, consistent with the track's σ
    x = np.array([100.0, -59.8, 0.0])
    z_hat, _, _ = innovation(x, np.eye(3), CAM, I3)
    assert -20.0 < z_hat[0] < -5.0, z_hat
    z_px = np.array([[3.0, z_hat[1]]])
    tr = make_tracker()
    track = _seated(tr, x, np.diag([4.0, 4.0, 1.0]))
    res = tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z_px, np.array([2.0]), I3)
    assert res.measurement_track_ids == (0,), res
    assert track.n_updates == 21


def test_the_front_rule_wants_the_nearer_range_known_not_its_prior():
    # layout 0221 under lossy_camera, t = 3.07 s: sphere2's track, seen 1.3 s without
    # parallax, still at about its prior range (163 +- 101 m; the sphere is at 400), and
    # sphere1's at 310 +- 16 m both gate sphere1's blob (z 1.96 and 0.002). The prior was
    # "surely nearer" and took the blob; a range known to a quarter of itself is needed
    def two_tracks(near_range_m, near_sigma_m, near_east_m):
        tr = make_tracker(depth_order=True)
        far = np.diag([16.0, 1.4, 1.2]) ** 2
        near = np.diag([near_sigma_m, 0.5, 0.5]) ** 2
        tr.tracks = [
            Track(0, np.array([310.0, 0.0, 0.0]), far, 0.0, 0.0, 100, 183.0),
            Track(1, np.array([near_range_m, near_east_m, 0.0]), near, 0.0, 0.0, 18, 183.0),
        ]
        tr.n_created = 2
        z = np.array([[CAM.cx, CAM.cy]])
        return tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z, np.array([2.0]), I3)

    res = two_tracks(163.0, 101.0, 1.3)
    assert res.ztest[0, 0] < 0.01 and 1.0 < res.ztest[0, 1] < 3.0, res.ztest
    assert res.measurement_track_ids == (0,), "a prior range took the blob as the nearer"
    res = two_tracks(163.0, 20.0, 1.1)  # the same track with its range measured: in front
    assert 1.0 < res.ztest[0, 1] < 2.0 and res.measurement_track_ids == (1,), res


def _known_and_young(known_sigma_m, young_sigma_m, du_px):
    """A tracked sphere on the axis at 228 m (100 updates, range σ known_sigma_m) and a young
    track at 370 m (18 updates, range σ young_sigma_m) predicted du_px right of it; one blob
    there -> the frame's AssociationResult (the tracked one is column 0)."""
    tr = make_tracker(depth_order=True)
    known = np.diag([known_sigma_m, 1.0, 1.0]) ** 2
    young = np.diag([young_sigma_m, 1.0, 1.0]) ** 2
    east_m = 370.0 * du_px / CAM.fx
    tr.tracks = [
        Track(0, np.array([228.0, 0.0, 0.0]), known, 0.0, 0.0, 100, 183.0),
        Track(1, np.array([370.0, east_m, 0.0]), young, 0.0, 0.0, 18, 183.0),
    ]
    tr.n_created = 2
    z = np.array([[CAM.cx + du_px, CAM.cy]])
    return tr.step(0.0, 0.0, np.zeros(3), np.zeros(3), z, np.array([2.0]), I3)


def test_a_track_of_known_range_takes_the_blob_a_young_one_gates_a_hair_better():
    # layout 0166 under noisy_nav: the blob of a tracked sphere (228 +- 22 m, z 0.36) went
    # to a young track still at its prior (370 +- 303 m, z 0.18): an association error
    res = _known_and_young(21.6, 303.0, 1.9)
    assert res.ztest[0, 1] < 0.05 and 0.2 < res.ztest[0, 0] < 0.5, res.ztest
    assert res.measurement_track_ids == (0,), res
    # neither range known (the tracked one's σ 150 m): the assignment's choice stands
    res = _known_and_young(150.0, 303.0, 1.9)
    assert res.ztest[0, 1] < res.ztest[0, 0] <= 3.0, res.ztest
    assert res.measurement_track_ids == (1,), res
    # the young track explains the blob much better (by more than DEPTH_ORDER_MAX_DZ)
    res = _known_and_young(21.6, 303.0, 5.0)
    assert res.ztest[0, 0] > res.ztest[0, 1] + 2.0, res.ztest
    assert res.measurement_track_ids == (1,), res
