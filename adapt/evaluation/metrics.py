"""Pose and match metrics (numpy / OpenCV only).

Angles are in degrees. A failed pose estimate is passed to the aggregate metrics as an error of
``inf`` (``nan`` is treated the same way), so it counts as a miss at every threshold.

Conventions (docs/architecture.md): ``T_gt`` is the 4 x 4 ``T_1_0`` of a pair,
``X1 = R @ X0 + t``; estimated ``(R, t)`` follow the same direction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "rotation_error_deg",
    "translation_direction_error_deg",
    "pose_error_deg",
    "pose_accuracy",
    "pose_auc",
    "match_precision_recall",
    "paired_difference",
    "near_identity_count",
    "resolvable_difference",
    "pairs_needed",
    "mnn_match",
]


# ----------------------------------------------------------------------------------------------
# Per-pair pose errors
# ----------------------------------------------------------------------------------------------
def rotation_error_deg(R_est: np.ndarray | None, R_gt: np.ndarray) -> float:
    """Angle of the rotation ``R_est @ R_gt.T``, in degrees, in [0, 180].

    The product is first projected onto SO(3) (SVD, as ``cv2.Rodrigues`` does), then the angle
    is ``atan2(sin, cos)`` with ``sin = ||vee(R - R^T)|| / 2`` and ``cos = (trace(R) - 1) / 2``:
    the norm of the axis-angle (Rodrigues) vector, computed accurately everywhere. We do not call
    ``cv2.Rodrigues`` itself: it returns exactly 0 for angles below ~1e-5 rad (5.7e-4 deg), which
    would hide small errors; above that the two agree to < 1e-9 deg (measured, OpenCV 5.1).

    Args:
        R_est: 3 x 3 estimate, or ``None`` for a failed estimate.
        R_gt: 3 x 3 ground truth.

    Returns:
        The angle in degrees; ``inf`` when ``R_est`` is ``None``; ``nan`` for non-finite input.
    """
    if R_est is None:
        return math.inf
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(R_est)) and np.all(np.isfinite(R_gt))):
        return math.nan
    U, _, Vt = np.linalg.svd(R_est @ R_gt.T)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.linalg.norm(w) / 2.0
    cos = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(math.atan2(sin, cos)))


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Unsigned angle between two 3-vectors, degrees, via atan2(|a x b|, a . b) (stable at 0)."""
    return float(np.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b)))))


def translation_direction_error_deg(t_est: np.ndarray | None, t_gt: np.ndarray) -> float:
    """Angle between the estimated and true translation directions, degrees, in [0, 90].

    An essential matrix determines ``t`` only up to sign before the cheirality check, and
    glue-factory / SuperGlue evaluate ``min(err, 180 - err)``; we do the same, so a reversed
    direction (150 deg off) scores 30 deg. The fold makes this metric blind to sign flips.

    Args:
        t_est: (3,) estimated translation (any scale), or ``None`` for a failed estimate.
        t_gt: (3,) true translation (any scale).

    Returns:
        Degrees in [0, 90]; ``nan`` when ``||t_gt|| == 0`` (pure rotation: direction undefined)
        or inputs are non-finite; ``inf`` when ``t_est`` is ``None`` or zero (no direction).
    """
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(t_gt)) or np.linalg.norm(t_gt) == 0:
        return math.nan
    if t_est is None:
        return math.inf
    t_est = np.asarray(t_est, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(t_est)):
        return math.nan
    if np.linalg.norm(t_est) == 0:
        return math.inf
    err = _angle_between_deg(t_est, t_gt)
    return float(min(err, 180.0 - err))


def pose_error_deg(
    R_est: np.ndarray | None, t_est: np.ndarray | None, T_gt: np.ndarray
) -> dict[str, float]:
    """Rotation, translation-direction and max error of an estimate against ``T_gt``.

    Args:
        R_est: 3 x 3 or ``None`` (failure: every error is ``inf``).
        t_est: (3,) or ``None``.
        T_gt: 4 x 4 (or 3 x 4) ``T_1_0``.

    Returns:
        ``{"rot": deg, "trans": deg, "max": deg}``. ``max = max(rot, trans)``; when ``trans`` is
        ``nan`` (zero true baseline) ``max`` is ``rot``.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    if R_est is None or t_est is None:
        return {"rot": math.inf, "trans": math.inf, "max": math.inf}
    rot = rotation_error_deg(R_est, R_gt)
    trans = translation_direction_error_deg(t_est, t_gt)
    mx = rot if math.isnan(trans) else max(rot, trans)
    return {"rot": rot, "trans": trans, "max": mx}


# ----------------------------------------------------------------------------------------------
# Aggregates over pairs
# ----------------------------------------------------------------------------------------------
def _errors_array(errors: Sequence[float]) -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64).ravel()
    return np.where(np.isnan(e), np.inf, e)


def pose_accuracy(
    rot_errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)
) -> dict[float, float]:
    """Percentage (0-100) of pairs whose error is strictly below each threshold.

    This is the OmniGlue GSO metric when given rotation errors. Failures must be included as
    ``inf`` (``nan`` is treated as ``inf``): they count in the denominator and never as hits.

    Returns:
        ``{threshold: percent}`` with the thresholds as given; ``nan`` values for an empty list.
    """
    e = _errors_array(rot_errors)
    if e.size == 0:
        return {th: math.nan for th in thresholds}
    return {th: float(100.0 * np.mean(e < th)) for th in thresholds}


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)) -> dict:
    """Area under the cumulative error curve up to each threshold, in percent (0-100).

    The SuperGlue / glue-factory definition: sort the N errors ``e_1 <= ... <= e_N``; the recall
    curve passes through ``(0, 0)`` and ``(e_i, i / N)`` and is linear in between; for threshold
    ``T`` the curve is cut after the last error ``< T`` and extended flat to ``T``; the AUC is its
    trapezoid integral over ``[0, T]`` divided by ``T``. Failures (``inf``, or ``nan``) stay in N
    and never reach the curve.

    Example: errors ``[0, 5, 10, inf]``, T = 10: points (0, 0), (0, .25), (5, .5), then flat to
    (10, .5); area = 0 + 5 (.25 + .5) / 2 + 5 * .5 = 4.375; AUC = 43.75 %.

    Returns:
        ``{threshold: percent}``; ``nan`` values for an empty list.
    """
    e = np.sort(_errors_array(errors))
    n = e.size
    if n == 0:
        return {th: math.nan for th in thresholds}
    recall = np.arange(1, n + 1, dtype=np.float64) / n
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    out = {}
    for th in thresholds:
        if not th > 0:
            raise ValueError(f"AUC thresholds must be > 0, got {th}")
        last = int(np.searchsorted(e, th, side="left"))  # points with error < th (and the origin)
        x = np.concatenate([e[:last], [th]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        area = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))
        out[th] = 100.0 * area / th
    return out


def match_precision_recall(matches0: np.ndarray, gt_matches0: np.ndarray) -> dict[str, float]:
    """Precision and recall of predicted matches against keypoint GT labels.

    Args:
        matches0: (N,) int, the predicted match in view 1 of each view-0 keypoint, -1 if none.
        gt_matches0: (N,) int GT labels: index ``j >= 0`` of the true match, -1 for a keypoint
            with no true match (occluded / off-surface), -2 for ignored (uncertain GT).

    Definitions (ignored keypoints are excluded from everything):
        predicted = ``matches0 >= 0`` and ``gt != -2``;
        correct = predicted and ``matches0 == gt`` (a prediction on a -1 keypoint is wrong);
        precision = correct / predicted; recall = correct / #(``gt >= 0``).

    Returns:
        ``{"precision", "recall"}`` in [0, 1] (``nan`` on a zero denominator) and the counts
        ``"n_predicted"``, ``"n_correct"``, ``"n_gt"``.
    """
    m = np.asarray(matches0).ravel().astype(np.int64)
    gt = np.asarray(gt_matches0).ravel().astype(np.int64)
    if m.shape != gt.shape:
        raise ValueError(f"matches0 {m.shape} and gt_matches0 {gt.shape} differ in shape")
    if np.any(gt < -2):
        raise ValueError("gt_matches0 labels must be >= 0, -1 (unmatched) or -2 (ignored)")
    valid = gt != -2
    predicted = valid & (m >= 0)
    correct = predicted & (m == gt)
    n_pred, n_corr, n_gt = int(predicted.sum()), int(correct.sum()), int((gt >= 0).sum())
    return {
        "precision": n_corr / n_pred if n_pred else math.nan,
        "recall": n_corr / n_gt if n_gt else math.nan,
        "n_predicted": n_pred,
        "n_correct": n_corr,
        "n_gt": n_gt,
    }


def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict[str, float]:
    """Mean paired difference ``b - a`` and its standard error.

    For per-pair outcomes of two methods (or before / after fine-tuning) on the same pairs, e.g.
    0/1 success at a threshold: ``d_i = b_i - a_i``, ``mean = mean(d)``,
    ``se = std(d, ddof=1) / sqrt(n)`` (``nan`` for n < 2). Multiply by 100 for points of accuracy.

    Raises:
        ValueError: different lengths, or non-finite values (convert errors to outcomes first:
            ``inf - inf`` has no meaning).
    """
    a_ = np.asarray(a, dtype=np.float64).ravel()
    b_ = np.asarray(b, dtype=np.float64).ravel()
    if a_.shape != b_.shape:
        raise ValueError(f"a ({a_.size}) and b ({b_.size}) must be paired (same length)")
    if not (np.all(np.isfinite(a_)) and np.all(np.isfinite(b_))):
        raise ValueError("paired_difference needs finite outcomes (e.g. 0/1 success per pair)")
    n = a_.size
    if n == 0:
        return {"mean": math.nan, "se": math.nan, "n": 0}
    d = b_ - a_
    se = float(np.std(d, ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return {"mean": float(d.mean()), "se": se, "n": n}


def clustered_difference(
    a: Sequence[float], b: Sequence[float], clusters: Sequence[str]
) -> dict[str, float]:
    """Mean paired difference ``b - a`` with a cluster-robust standard error.

    Pairs of the same object are not independent (an object the model cannot match fails all
    its pairs), so the pair SE of :func:`paired_difference` can be optimistic. This SE treats
    each cluster (object) as one draw: with cluster sums ``D_j`` of ``d_i = b_i - a_i`` over
    ``n_j`` pairs, ``N`` pairs and ``J`` clusters,
    ``se^2 = J / (J - 1) * sum_j (D_j - n_j * mean)^2 / N^2`` (``nan`` for J < 2).

    Returns:
        ``mean``, ``se``, ``n`` (pairs), ``clusters`` (J), ``better`` and ``worse`` (clusters
        whose mean difference is above / below 0).
    """
    a_ = np.asarray(a, dtype=np.float64).ravel()
    b_ = np.asarray(b, dtype=np.float64).ravel()
    if not (a_.size == b_.size == len(clusters)):
        raise ValueError("a, b and clusters must have one entry per pair")
    n = a_.size
    if n == 0:
        return {"mean": math.nan, "se": math.nan, "n": 0, "clusters": 0, "better": 0, "worse": 0}
    d = b_ - a_
    mean = float(d.mean())
    names = sorted(set(clusters))
    index = {c: i for i, c in enumerate(names)}
    ids = np.array([index[c] for c in clusters])
    sums = np.bincount(ids, weights=d, minlength=len(names))
    counts = np.bincount(ids, minlength=len(names))
    j = len(names)
    se = (
        float(math.sqrt(j / (j - 1) * float(np.sum((sums - counts * mean) ** 2))) / n)
        if j > 1
        else math.nan
    )
    return {
        "mean": mean,
        "se": se,
        "n": n,
        "clusters": j,
        "better": int(np.sum(sums > 0)),
        "worse": int(np.sum(sums < 0)),
    }


def near_identity_count(R_est_list: Sequence[np.ndarray | None], deg: float = 1.0) -> int:
    """How many estimated rotations are within ``deg`` degrees (inclusive) of the identity.

    A degeneracy check: matches on a static plain background (or image borders) give
    ``R ~ I``. ``None`` entries (failures) are not counted.
    """
    eye = np.eye(3)
    count = 0
    for R in R_est_list:
        if R is None:
            continue
        err = rotation_error_deg(R, eye)
        if err <= deg:
            count += 1
    return count


# ----------------------------------------------------------------------------------------------
# How many pairs a comparison needs
# ----------------------------------------------------------------------------------------------
def _paired_var(p: float, rho: float) -> float:
    if not 0.0 <= p <= 1.0:
        raise ValueError("p must be in [0, 1]")
    if not -1.0 <= rho <= 1.0:
        raise ValueError("rho must be in [-1, 1]")
    return 2.0 * p * (1.0 - p) * (1.0 - rho)


def resolvable_difference(n_pairs: int, p: float = 0.5, rho: float = 0.5, z: float = 2.0) -> float:
    """Smallest paired accuracy difference, in points (0-100), resolvable at ``z`` standard errors.

    Model: each pair gives Bernoulli outcomes ``X`` (before) and ``Y`` (after), both with success
    rate ``p`` and correlation ``rho``. ``Var(Y - X) = 2 p (1 - p) (1 - rho)``, so the standard
    error of the mean paired difference over n pairs is ``sqrt(2 p (1 - p) (1 - rho) / n)`` and

        delta = 100 * z * sqrt(2 p (1 - p) (1 - rho) / n).

    Example: n = 100, p = 0.5, rho = 0.5, z = 2: var = 0.25, se = 0.05, delta = 10 points.
    """
    if n_pairs < 1:
        raise ValueError("n_pairs must be >= 1")
    return float(100.0 * z * math.sqrt(_paired_var(p, rho) / n_pairs))


def pairs_needed(delta_points: float, p: float = 0.5, rho: float = 0.5, z: float = 2.0) -> int:
    """Inverse of :func:`resolvable_difference`: pairs needed to resolve ``delta_points``.

    ``n = ceil(2 p (1 - p) (1 - rho) * (100 z / delta)^2)``, at least 1 (a tiny relative
    tolerance absorbs float round-off so that exact cases are not rounded up).
    Example: delta = 10, p = 0.5, rho = 0.5, z = 2 -> 0.25 * 20^2 = 100 pairs.
    """
    if delta_points <= 0:
        raise ValueError("delta_points must be > 0")
    n = _paired_var(p, rho) * (100.0 * z / delta_points) ** 2
    return max(1, math.ceil(n * (1.0 - 1e-12)))


# ----------------------------------------------------------------------------------------------
# Baseline matcher
# ----------------------------------------------------------------------------------------------
def _nn(dist: np.ndarray, ratio: float | None) -> np.ndarray:
    """Row-wise nearest neighbour on a distance matrix (inf = unavailable), -1 if none / ratio."""
    n, m = dist.shape
    out = np.full(n, -1, dtype=np.int64)
    if n == 0 or m == 0:
        return out
    best = np.argmin(dist, axis=1)
    d1 = dist[np.arange(n), best]
    ok = np.isfinite(d1)
    if ratio is not None:
        if m > 1:
            d2 = np.partition(dist, 1, axis=1)[:, 1]
        else:
            d2 = np.full(n, np.inf)
        # d1 < ratio * d2, written to accept d2 = inf (a single candidate passes).
        ok &= d1 < ratio * d2
    out[ok] = best[ok]
    return out


def mnn_match(
    desc0: np.ndarray,
    desc1: np.ndarray,
    ratio: float | None = None,
    mask0: np.ndarray | None = None,
    mask1: np.ndarray | None = None,
) -> np.ndarray:
    """Mutual nearest neighbours on L2-normalised descriptors, with an optional Lowe ratio test.

    Args:
        desc0: (N, D) descriptors of view 0; desc1: (M, D) of view 1 (any float dtype).
        ratio: Lowe's ratio on L2 distances (e.g. 0.8 for SIFT): a nearest neighbour is kept only
            if ``d1 < ratio * d2``; applied in both directions before the mutual check. ``None``
            disables it. With a single candidate the test passes.
        mask0: (N,) bool, False for keypoints to leave unmatched (padding); mask1: (M,) likewise.
            Rows with non-finite descriptors are masked out too.

    Returns:
        (N,) int64 ``matches0``: index into view 1, -1 for unmatched. Ties go to the lowest index.
    """
    d0 = np.asarray(desc0)
    d1 = np.asarray(desc1)
    if d0.ndim != 2 or d1.ndim != 2 or (d0.shape[1] != d1.shape[1] and d0.size and d1.size):
        raise ValueError(f"descriptors must be (N, D) and (M, D), got {d0.shape}, {d1.shape}")
    dtype = np.result_type(d0.dtype, d1.dtype, np.float32)
    d0, d1 = d0.astype(dtype, copy=False), d1.astype(dtype, copy=False)
    n, m = len(d0), len(d1)
    v0 = np.ones(n, bool) if mask0 is None else np.asarray(mask0, bool).reshape(n).copy()
    v1 = np.ones(m, bool) if mask1 is None else np.asarray(mask1, bool).reshape(m).copy()
    v0 &= np.all(np.isfinite(d0), axis=1)
    v1 &= np.all(np.isfinite(d1), axis=1)
    out = np.full(n, -1, dtype=np.int64)
    if not v0.any() or not v1.any():
        return out
    eps = np.finfo(dtype).tiny
    d0 = np.where(v0[:, None], d0, 0)
    d1 = np.where(v1[:, None], d1, 0)
    d0 = d0 / np.maximum(np.linalg.norm(d0, axis=1, keepdims=True), eps)
    d1 = d1 / np.maximum(np.linalg.norm(d1, axis=1, keepdims=True), eps)
    sim = d0 @ d1.T
    dist = np.sqrt(np.maximum(2.0 - 2.0 * sim, 0.0))
    dist[~v0, :] = np.inf
    dist[:, ~v1] = np.inf
    nn01 = _nn(dist, ratio)
    nn10 = _nn(dist.T, ratio)
    has = nn01 >= 0
    mutual = np.zeros(n, dtype=bool)
    mutual[has] = nn10[nn01[has]] == np.flatnonzero(has)
    out[mutual] = nn01[mutual]
    return out
