"""Tests for adapt.evaluation: pose estimation and metrics (hand-computed cases)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from adapt.evaluation import (
    PoseEstimator,
    match_precision_recall,
    mnn_match,
    near_identity_count,
    paired_difference,
    pairs_needed,
    pose_accuracy,
    pose_auc,
    pose_error_deg,
    poselib_available,
    resolvable_difference,
    rotation_error_deg,
    translation_direction_error_deg,
)
from synth.config import ConfigError

INF = math.inf
K0 = np.array([[600.0, 0, 319.5], [0, 610.0, 239.5], [0, 0, 1]])
K1 = np.array([[550.0, 0, 300.0], [0, 550.0, 250.0], [0, 0, 1]])


def axis_angle(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return cv2.Rodrigues(a / np.linalg.norm(a) * np.radians(deg))[0]


def project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def scene(seed: int, n: int = 200, noise_px: float = 0.0, outlier_frac: float = 0.0):
    """Points around an object centre 3 units in front of camera 0; camera 1 orbits it.

    Returns kpts0, kpts1 (N x 2 pixels), T_1_0 (4 x 4) with X1 = R X0 + t.
    """
    rng = np.random.default_rng(seed)
    c = np.array([0.0, 0.0, 3.0])
    X0 = c + rng.uniform(-1, 1, (n, 3))
    R = axis_angle(rng.normal(size=3), rng.uniform(15, 60))
    t = c - R @ c  # the object centre stays at the same place in camera 1
    X1 = X0 @ R.T + t
    k0, k1 = project(X0, K0), project(X1, K1)
    if noise_px:
        k0 = k0 + rng.normal(0, noise_px, k0.shape)
        k1 = k1 + rng.normal(0, noise_px, k1.shape)
    n_out = int(outlier_frac * n)
    k1[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return k0, k1, T


# ------------------------------------------------------------------------------------------------
# PoseEstimator
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "conf, tol_deg",
    [
        # OpenCV's USAC has a ~3e-3 deg floor on exact matches (float32 inside, it appears).
        ({"backend": "opencv"}, 1e-2),
        # classic RANSAC on float64 normalised points: ~1e-7 deg.
        ({"backend": "opencv", "opencv_method": "RANSAC"}, 1e-5),
    ],
)
def test_exact_matches_give_zero_error(conf, tol_deg):
    est = PoseEstimator(conf)
    for seed in range(4):
        k0, k1, T = scene(seed)
        res = est.estimate(k0, k1, K0, K1)
        assert res is not None
        err = pose_error_deg(res.R, res.t, T)
        assert err["rot"] < tol_deg and err["trans"] < tol_deg, err
        assert res.n_inliers == len(k0) and res.inliers.all()
        assert np.isclose(np.linalg.norm(res.t), 1.0)
        # The convention is X1 = R X0 + t (R_1_0), not its inverse.
        assert rotation_error_deg(res.R.T, T[:3, :3]) > 20


@pytest.mark.skipif(not poselib_available(), reason="poselib not importable")
def test_poselib_backend_exact_and_deterministic():
    est = PoseEstimator({"backend": "poselib"})
    assert est.backend_name.startswith("poselib-")
    k0, k1, T = scene(0)
    res = est.estimate(k0, k1, K0, K1)
    err = pose_error_deg(res.R, res.t, T)
    assert err["max"] < 1e-5
    k0, k1, T = scene(1, noise_px=0.5, outlier_frac=0.3)
    a, b = est.estimate(k0, k1, K0, K1), est.estimate(k0, k1, K0, K1)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_estimate_is_deterministic():
    k0, k1, T = scene(7, n=200, noise_px=1.0, outlier_frac=0.3)
    other = scene(8, n=150, noise_px=1.0, outlier_frac=0.5)[:2]
    est = PoseEstimator({"backend": "opencv"})
    first = est.estimate(k0, k1, K0, K1)
    assert first is not None
    assert pose_error_deg(first.R, first.t, T)["max"] < 5
    # Disturb every RNG that could leak between calls, then repeat.
    results = []
    for i in range(3):
        cv2.setRNGSeed(1000 + i)
        cv2.randu(np.zeros((10, 10)), 0, 1)
        est.estimate(*other, K0, K1)
        PoseEstimator({"backend": "opencv", "seed": 5}).estimate(k0, k1, K0, K1)
        results.append(est.estimate(k0, k1, K0, K1))
    results.append(PoseEstimator({"backend": "opencv"}).estimate(k0, k1, K0, K1))
    for r in results:
        assert np.array_equal(r.R, first.R)
        assert np.array_equal(r.t, first.t)
        assert np.array_equal(r.inliers, first.inliers)


def test_too_few_matches_and_nonfinite_rows():
    est = PoseEstimator({"backend": "opencv"})
    k0, k1, _ = scene(0, n=3)
    assert est.estimate(k0, k1, K0, K1) is None
    assert est.estimate(np.zeros((0, 2)), np.zeros((0, 2)), K0, K1) is None
    # min_matches counts finite rows only; non-finite rows are never inliers.
    k0, k1, T = scene(1, n=60)
    k0[:5] = np.nan
    res = est.estimate(k0, k1, K0, K1)
    assert res is not None and not res.inliers[:5].any() and res.n_inliers == 55
    assert pose_error_deg(res.R, res.t, T)["max"] < 1e-2
    assert PoseEstimator({"min_matches": 100, "backend": "opencv"}).estimate(k0, k1, K0, K1) is None
    with pytest.raises(ValueError):
        est.estimate(k0, k1[:10], K0, K1)


def test_conf_and_backend_name(monkeypatch):
    est = PoseEstimator({"backend": "opencv"})
    assert est.backend_name == f"opencv-{cv2.__version__} USAC_MAGSAC"
    # the default does not depend on what is installed; "auto" does
    assert PoseEstimator().backend_name == est.backend_name
    auto = PoseEstimator({"backend": "auto"}).backend_name
    assert auto.startswith("poselib-" if poselib_available() else "opencv-")
    with pytest.raises(ConfigError):
        PoseEstimator({"ransac_threshold": 1.0})
    with pytest.raises(ValueError):
        PoseEstimator({"backend": "magic"})
    import adapt.evaluation.pose as pose

    monkeypatch.setattr(pose, "poselib_available", lambda: False)
    with pytest.raises(ImportError, match="poselib is not importable"):
        PoseEstimator({"backend": "poselib"})
    assert PoseEstimator({"backend": "auto"}).backend_name.startswith("opencv-")


def test_plain_background_degeneracy_is_counted():
    """Static background matches (identical pixels) dominate -> R estimated ~ identity."""
    rng = np.random.default_rng(0)
    k0, k1, T = scene(3, n=60)
    bg0 = rng.uniform([0, 0], [640, 480], (140, 2))
    bg1 = bg0 + rng.normal(0, 0.3, bg0.shape)
    est = PoseEstimator({"backend": "opencv"})
    degenerate = est.estimate(np.r_[k0, bg0], np.r_[k1, bg1], K0, K0)
    good = est.estimate(k0, k1, K0, K1)
    assert degenerate is not None and good is not None
    assert near_identity_count([degenerate.R, good.R, None], deg=1.0) == 1
    assert rotation_error_deg(degenerate.R, T[:3, :3]) > 10  # a real failure, not a good pose


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------
def test_rotation_error_known_angles():
    rng = np.random.default_rng(0)
    for _ in range(5):
        R_gt = axis_angle(rng.normal(size=3), rng.uniform(0, 180))
        for deg in (7.0, 0.1, 90.0, 179.0):
            R_est = axis_angle(rng.normal(size=3), deg) @ R_gt
            assert rotation_error_deg(R_est, R_gt) == pytest.approx(deg, abs=1e-9)
    # Small angles stay accurate (an arccos of the trace would give ~1e-6 deg noise here).
    assert rotation_error_deg(axis_angle([1, 2, 3], 1e-7), np.eye(3)) == pytest.approx(
        1e-7, rel=1e-6
    )
    # Same as the norm of cv2.Rodrigues wherever that one resolves the angle (> ~6e-4 deg).
    for deg in rng.uniform(0.01, 180, 50):
        R = axis_angle(rng.normal(size=3), deg)
        ref = np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0]))
        assert rotation_error_deg(R, np.eye(3)) == pytest.approx(ref, abs=1e-8)
    # Slightly non-orthonormal input (float32 round trip) is projected onto SO(3).
    R = axis_angle([0, 0, 1], 7.0)
    assert rotation_error_deg(R.astype(np.float32) * 1.0001, np.eye(3)) == pytest.approx(7.0)
    assert rotation_error_deg(np.eye(3), np.eye(3)) == 0.0
    assert rotation_error_deg(np.diag([1.0, -1.0, -1.0]), np.eye(3)) == pytest.approx(180.0)
    assert rotation_error_deg(None, np.eye(3)) == INF
    assert math.isnan(rotation_error_deg(np.full((3, 3), np.nan), np.eye(3)))


def test_translation_error_known_angles_and_sign_fold():
    t_gt = np.array([0.3, -1.0, 0.2])
    perp = np.cross(t_gt, [1.0, 0, 0])
    for deg, expected in [(30, 30), (150, 30), (0, 0), (90, 90), (180, 0), (100, 80)]:
        t_est = 4.2 * axis_angle(perp, deg) @ t_gt  # scale does not matter
        assert translation_direction_error_deg(t_est, t_gt) == pytest.approx(expected, abs=1e-9)
    assert math.isnan(translation_direction_error_deg(t_gt, np.zeros(3)))
    assert translation_direction_error_deg(None, t_gt) == INF
    assert translation_direction_error_deg(np.zeros(3), t_gt) == INF


def test_pose_error_dict():
    R_gt = axis_angle([0, 1, 0], 40)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_gt, [1.0, 0, 0]
    R_est = axis_angle([1, 0, 0], 7) @ R_gt
    t_est = axis_angle([0, 0, 1], 150) @ np.array([1.0, 0, 0])
    err = pose_error_deg(R_est, t_est, T)
    assert err["rot"] == pytest.approx(7.0) and err["trans"] == pytest.approx(30.0)
    assert err["max"] == pytest.approx(30.0)
    assert pose_error_deg(None, None, T) == {"rot": INF, "trans": INF, "max": INF}
    T[:3, 3] = 0  # pure rotation: translation undefined, max falls back to rotation
    err = pose_error_deg(R_est, t_est, T)
    assert math.isnan(err["trans"]) and err["max"] == pytest.approx(7.0)


# ------------------------------------------------------------------------------------------------
# Aggregates
# ------------------------------------------------------------------------------------------------
def test_pose_accuracy_percentages():
    """[1, 7, 12, 25, inf]: < 5 -> 1/5, < 10 -> 2/5, < 20 -> 3/5; the failure is a miss."""
    acc = pose_accuracy([1, 7, 12, 25, INF])
    assert acc == pytest.approx({5: 20.0, 10: 40.0, 20: 60.0})
    # strictly below; nan counts as a failure
    assert pose_accuracy([5.0, math.nan], thresholds=(5,)) == {5: 0.0}
    assert math.isnan(pose_accuracy([])[5])


def test_pose_auc_hand_computed():
    """errors [0, 5, 10, inf] -> recall curve (0,0) (0,.25) (5,.5) (10,.75), N = 4.

    T=5:  cut after errors < 5 -> (0,0) (0,.25), flat to (5,.25): area 1.25 -> 25 %.
    T=10: (0,0) (0,.25) (5,.5), flat to (10,.5): 5*(.25+.5)/2 + 5*.5 = 4.375 -> 43.75 %.
    T=20: ... (10,.75), flat to (20,.75): 1.875 + 3.125 + 7.5 = 12.5 -> 62.5 %.
    """
    auc = pose_auc([10, INF, 0, 5], thresholds=(5, 10, 20))  # order does not matter
    assert auc == pytest.approx({5: 25.0, 10: 43.75, 20: 62.5})
    assert pose_auc([0, 0], thresholds=(5,)) == {5: pytest.approx(100.0)}
    assert pose_auc([INF, math.nan], thresholds=(5,)) == {5: 0.0}
    # a single error at 2 with T=4: (0,0)->(2,1) triangle area 1, then flat 2*1 -> 3/4
    assert pose_auc([2.0], thresholds=(4,)) == {4: pytest.approx(75.0)}
    assert math.isnan(pose_auc([])[5])


def test_match_precision_recall_hand_built():
    #           0  1   2   3   4   5  6   7   8
    gt = [0, 1, 2, -1, -1, -2, 3, -2, 5]
    pred = [0, 2, -1, 1, -1, 4, 3, -1, -1]
    # predicted (not ignored): 0 (right), 1 (wrong j), 3 (on an unmatched kp: wrong), 6 (right)
    # -> precision 2/4; GT positives: 0, 1, 2, 6, 8 -> recall 2/5. Index 5 (ignored) is excluded.
    out = match_precision_recall(np.array(pred), np.array(gt))
    assert out["precision"] == pytest.approx(0.5) and out["recall"] == pytest.approx(0.4)
    assert (out["n_predicted"], out["n_correct"], out["n_gt"]) == (4, 2, 5)
    none = match_precision_recall(np.full(3, -1), np.array([-1, -2, -1]))
    assert math.isnan(none["precision"]) and math.isnan(none["recall"])


def test_paired_difference_hand_computed():
    """d = b - a = [0, 1, 0, -1, 1]: mean 0.2, var(ddof=1) = 2.8/4 = 0.7, se = sqrt(0.7/5)."""
    out = paired_difference([1, 0, 1, 1, 0], [1, 1, 1, 0, 1])
    assert out["n"] == 5
    assert out["mean"] == pytest.approx(0.2) and out["se"] == pytest.approx(math.sqrt(0.14))
    assert math.isnan(paired_difference([1], [0])["se"])
    with pytest.raises(ValueError):
        paired_difference([1, 0], [1])
    with pytest.raises(ValueError):
        paired_difference([INF], [1])


def test_resolvable_difference_and_pairs_needed():
    """var(Y - X) = 2 p (1-p) (1-rho); p=.5, rho=.5: 0.25. n=100: se=.05, z=2 -> 10 points."""
    assert resolvable_difference(100) == pytest.approx(10.0)
    assert pairs_needed(10.0) == 100
    assert pairs_needed(5.0) == 400
    assert pairs_needed(9.99) == 101
    # p=.8, rho=0: var .32; n=50 -> se .08 -> 16 points, and back.
    assert resolvable_difference(50, p=0.8, rho=0.0) == pytest.approx(16.0)
    assert pairs_needed(16.0, p=0.8, rho=0.0) == 50
    for n in (17, 250, 1000):
        assert pairs_needed(resolvable_difference(n, 0.6, 0.3), 0.6, 0.3) == n
    with pytest.raises(ValueError):
        pairs_needed(0.0)


def test_near_identity_count():
    Rs = [np.eye(3), axis_angle([1, 0, 0], 0.5), axis_angle([0, 1, 1], 2.0), None]
    Rs.append(axis_angle([0, 0, 1], 0.999))
    assert near_identity_count(Rs) == 3
    assert near_identity_count(Rs, deg=5.0) == 4


# ------------------------------------------------------------------------------------------------
# MNN matcher
# ------------------------------------------------------------------------------------------------
def test_mnn_match():
    d0 = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
    # view 1 holds d0[2], d0[0] (scaled: normalisation), a near-duplicate of e_y, and e_y.
    d1 = np.array([[0, 0, 2.0], [3.0, 0.1, 0], [0.05, 1, 0], [0, 1, 0.06]])
    m = mnn_match(d0, d1)
    # kp 3 ([1,1,0]) is nearest to d1[2], but d1[2] prefers kp 1 -> not mutual.
    assert m.tolist() == [1, 2, 0, -1]
    # kp 1's two candidates are close (distance ratio 0.83): rejected by a 0.8 ratio test.
    assert mnn_match(d0, d1, ratio=0.8).tolist() == [1, -1, 0, -1]
    # masking d1[2] leaves d1[3] for kp 1.
    m = mnn_match(d0, d1, mask1=np.array([True, True, False, True]))
    assert m.tolist() == [1, 3, 0, -1]
    assert mnn_match(d0, d1, mask0=np.array([False, True, True, True])).tolist() == [-1, 2, 0, -1]
    assert mnn_match(d0, np.zeros((0, 3))).tolist() == [-1] * 4
    assert mnn_match(np.zeros((0, 3)), d1).shape == (0,)
    # a single candidate passes the ratio test
    assert mnn_match(d0[:1], d1[1:2], ratio=0.8).tolist() == [0]
    # permutation recovery on random float32 descriptors
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + 0.01 * rng.normal(size=(50, 128)).astype(np.float32)
    m = mnn_match(a, b, ratio=0.9)
    assert np.array_equal(perm[m], np.arange(50))
