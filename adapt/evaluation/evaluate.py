"""Evaluate a matcher on rendered pairs: matches -> relative pose -> the GSO-table metrics.

``evaluate_pairs`` scores any matching function (a learned matcher, or mutual nearest
neighbours for the baseline rows) on a :class:`adapt.pairs.rendered.MatchingPairs` set. Given cached
features and the fixed RANSAC seed, the numbers are deterministic.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from adapt.evaluation.metrics import (
    match_precision_recall,
    mnn_match,
    near_identity_count,
    pose_accuracy,
    pose_auc,
    pose_error_deg,
)
from adapt.evaluation.pose import PoseEstimator, PoseResult
from synth.cameras import BASELINES

THRESHOLDS = (5, 10, 20)

#: Which error each thresholded summary key is computed on, as table headings name it.
METRIC_ERRORS = {"acc": "rot", "acc_max": "max(R,t)", "auc": "max(R,t)"}


def metric_heading(key: str) -> str:
    """Table heading of a summary key that names its error: ``acc@5`` -> ``rot acc@5``,
    ``acc_max@5`` -> ``max(R,t) acc@5``, ``auc@5`` -> ``max(R,t) auc@5``; others unchanged."""
    name, sep, th = key.partition("@")
    if not sep or name not in METRIC_ERRORS:
        return key
    return f"{METRIC_ERRORS[name]} {name.split('_')[0]}@{th}"


#: A matching function: a batch of one pair (B=1 tensors) -> matches0 (N,) int numpy array.
MatchFn = Callable[[dict[str, Tensor]], np.ndarray]


def subset_name(baseline: Iterable[float]) -> str:
    """``easy`` / ``hard`` for the GSO presets, else ``LO-HI``."""
    lo, hi = (float(x) for x in baseline)
    for name, rng in BASELINES.items():
        if (lo, hi) == tuple(rng):
            return name
    return f"{lo:g}-{hi:g}"


def matcher_fn(model: torch.nn.Module, device: torch.device) -> MatchFn:
    """Wrap a learned matcher (eval mode, no grad) as a :data:`MatchFn`."""

    def fn(batch: dict[str, Tensor]) -> np.ndarray:
        model.eval()
        with torch.no_grad():
            pred = model({k: v.to(device) for k, v in batch.items()})
        return pred["matches0"][0].cpu().numpy()

    return fn


def mnn_fn(ratio: float | None = None) -> MatchFn:
    """Mutual nearest neighbours on the local descriptors (the SIFT/ALIKED+MNN rows)."""

    def fn(batch: dict[str, Tensor]) -> np.ndarray:
        return mnn_match(
            batch["descriptors0"][0].numpy(),
            batch["descriptors1"][0].numpy(),
            ratio=ratio,
            mask0=batch["mask0"][0].numpy(),
            mask1=batch["mask1"][0].numpy(),
        )

    return fn


@dataclass
class EvalResult:
    """Per-pair outcomes and their aggregates."""

    pairs: list[dict[str, Any]] = field(default_factory=list)
    estimator: str = ""

    def summary(self, pairs: list[dict[str, Any]] | None = None) -> dict[str, float]:
        """Aggregates of per-pair rows (default: all of ``self.pairs``).

        Two accuracies, in % of pairs, errors in deg, failures (``inf``) count as misses:
        ``acc@T`` on the rotation error alone (the OmniGlue paper's GSO metric) and
        ``acc_max@T`` on ``max_err`` = max(rotation, translation-direction error), the error
        ``auc@T`` integrates (the SuperGlue / LightGlue convention), T in :data:`THRESHOLDS`.
        """
        pairs = self.pairs if pairs is None else pairs
        if not pairs:
            return {"n_pairs": 0}
        rot = [p["rot_err"] for p in pairs]
        mx = [p["max_err"] for p in pairs]
        out: dict[str, float] = {"n_pairs": len(pairs)}
        for th, v in pose_accuracy(rot, THRESHOLDS).items():
            out[f"acc@{th}"] = v
        for th, v in pose_accuracy(mx, THRESHOLDS).items():
            out[f"acc_max@{th}"] = v
        for th, v in pose_auc(mx, THRESHOLDS).items():
            out[f"auc@{th}"] = v
        n_pred = sum(p["n_predicted"] for p in pairs)
        n_corr = sum(p["n_correct"] for p in pairs)
        n_gt = sum(p["n_gt"] for p in pairs)
        out["precision"] = 100.0 * n_corr / n_pred if n_pred else math.nan
        out["recall"] = 100.0 * n_corr / n_gt if n_gt else math.nan
        out["failures"] = sum(p["failed"] for p in pairs)
        out["near_identity"] = sum(p["near_identity"] for p in pairs)
        out["mean_matches"] = float(np.mean([p["n_matches"] for p in pairs]))
        return out

    def by(self, key: str) -> dict[str, dict[str, float]]:
        groups: dict[str, list] = defaultdict(list)
        for p in self.pairs:
            groups[p[key]].append(p)
        return {k: self.summary(v) for k, v in sorted(groups.items())}


def pose_outcome(pose: PoseResult | None, T_1_0: np.ndarray, n_matches: int) -> dict[str, Any]:
    """The pose fields of a per-pair row: ``rot_err``, ``trans_err``, ``max_err`` (deg, inf
    when ``pose`` is None), ``failed``, ``near_identity``, ``n_matches``, ``n_inliers``.

    Args:
        pose: the estimate (None: failed); T_1_0: 4 x 4 true relative pose; n_matches: the
            matches the estimate was given.
    """
    R = None if pose is None else pose.R
    err = pose_error_deg(R, None if pose is None else pose.t, T_1_0)
    return {
        "rot_err": err["rot"],
        "trans_err": err["trans"],
        "max_err": err["max"],
        "failed": pose is None,
        "near_identity": near_identity_count([R]) == 1,  # within 1 deg, as the count says
        "n_matches": n_matches,
        "n_inliers": 0 if pose is None else int(pose.n_inliers),
    }


def evaluate_pairs(
    pairs,
    match: MatchFn,
    estimator: PoseEstimator | None = None,
    progress: bool = True,
    desc: str = "eval",
) -> EvalResult:
    """Match every pair of ``pairs`` (a :class:`adapt.pairs.rendered.MatchingPairs`) and score it.

    Per pair: rotation error (deg, the paper's metric), translation-direction and max error,
    match precision/recall against the depth GT labels, number of matches and RANSAC inliers,
    ``failed`` when no pose could be estimated (errors are inf), and ``near_identity`` when the
    estimated rotation is within 1 deg of the identity (a plain-background degeneracy check).
    """
    from tqdm.auto import tqdm

    from adapt.pairs.rendered import collate

    estimator = estimator or PoseEstimator()
    result = EvalResult(estimator=estimator.backend_name)
    for i in tqdm(range(len(pairs)), desc=desc, unit="pair", disable=not progress):
        item = pairs[i]
        rec = pairs.records[i]
        batch = collate([item])
        m0 = np.asarray(match(batch)).astype(np.int64)
        k0 = item["keypoints0"].numpy().astype(np.float64)
        k1 = item["keypoints1"].numpy().astype(np.float64)
        valid = m0 >= 0
        pose = estimator.estimate(k0[valid], k1[m0[valid]], rec.K(0), rec.K(1))
        pr = match_precision_recall(m0, item["gt_matches0"].numpy())
        result.pairs.append(
            {
                "pair_id": rec.pair_id,
                "mesh_id": rec.mesh_id,
                "category": rec.category,
                "subset": subset_name(rec.baseline),
                "angle_deg": rec.angle_deg,
                **pose_outcome(pose, rec.T_1_0_matrix, int(valid.sum())),
                "n_predicted": int(pr["n_predicted"]),
                "n_correct": int(pr["n_correct"]),
                "n_gt": int(pr["n_gt"]),
            }
        )
    return result
