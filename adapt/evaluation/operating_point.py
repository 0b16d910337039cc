"""The operating point of a learned matcher, chosen on validation pairs.

A matcher's match-score threshold trades precision for recall, and the best value moves when a
model is fine-tuned (its scores sharpen or soften): LightGlue's own 0.1 is 12-14 points of pose
accuracy below 0.02 on YCB tuning objects. So every checkpoint carries the threshold chosen on
its own validation objects, by one written rule (:func:`choose_match_threshold`): the lowest
value of :data:`THRESHOLD_GRID` whose mean rotation accuracy over @5/10/20 deg is within two
paired standard errors (``eval.threshold_se``) of the best value's. A zero-shot model is given
its threshold by the same rule on the same validation objects, so the two rows of a gain differ
only in the weights.

Why not simply the best value: on 64 validation pairs the grid's scores differ by less than
their noise, and the costs are not symmetric. Below its best threshold a matcher keeps more
matches, most of which RANSAC rejects at little cost; above it, pairs lose their pose. Replayed
on the 21 tuning objects of the YCB sweep (six models, stand-in
validation sets of 4 objects x 8 + 8 pairs, scored on the held-out tuning objects), the plain
best value lost on average 1.17 points of mean rot acc against the held-out best threshold and
the one-SE rule 0.64; doubling the validation pairs took the plain best value only to 0.97, and
extending the grid down to 0.005 did not help the one-SE rule (0.66). The rule mostly lands on
the grid's lowest value there (a fixed 0.01 lost 0.52), but it still looks at the validation
pairs, so a model whose scores sit elsewhere is not held at 0.01.

Why two standard errors, not one: replayed the same way on all twelve models of
that sweep, one SE lost 0.79 points on average and two 0.70, and the bad draws are what differ:
a loss of more than 2 points in 6.8 % of the draws at one SE and 2.5 % at two, more than 3 points
in 1.3 % and 0.1 %, the worst 8.9 and 4.1 points. One SE lets a single grid value that happens
to stand a few points above its neighbours on 64 pairs win (SuperGlue 10 of sweep v6 ran at 0.1
and lost 81 test pairs' poses).
docs/results/operating_point.md has the tables.

The matcher runs once per pair, at threshold 0; a higher threshold keeps the mutual matches
whose score exceeds it, which is exactly what the model's own filter does (mutual nearest
neighbours, then ``score > threshold``; LightGlue's early exit and pruning do not depend on the
threshold), so the grid costs one forward pass and one pose estimate per value.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from adapt.evaluation.evaluate import THRESHOLDS, EvalResult, evaluate_pairs
from adapt.evaluation.pose import PoseEstimator

#: Match-score thresholds tried (probabilities of the mutual match).
THRESHOLD_GRID: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3)

#: Paired standard errors below the best grid value that the rule accepts (``eval.threshold_se``).
#: 2; sweeps v5 and v6 ran at 1 (docs/results/operating_point.md).
DEFAULT_SE = 2.0

_SE_WORDS = {1.0: "one", 2.0: "two", 3.0: "three"}


def rule_text(n_se: float = DEFAULT_SE) -> str:
    """The rule at ``n_se`` standard errors, as written into cards and protocols (a card whose
    text differs was chosen by another rule). ``rule_text(1)`` is the text of sweeps v5 / v6."""
    n = _SE_WORDS.get(float(n_se), f"{float(n_se):g}")
    return (
        f"lowest grid threshold whose mean rot acc@5/10/20 on the validation pairs is within {n} "
        "paired SE of the best threshold's"
    )


#: The rule at :data:`DEFAULT_SE`.
RULE = rule_text(DEFAULT_SE)


def rotation_hits(rot_err: np.ndarray) -> np.ndarray:
    """``P`` rotation errors (deg; inf or nan: no pose) -> per pair the mean over @5/10/20 deg
    of (error below it), in 0..1: each pair's share of the mean rot acc@5/10/20."""
    rot = np.where(np.isnan(rot_err), np.inf, rot_err)
    return np.mean([rot < t for t in THRESHOLDS], axis=0)


def pair_hits(rows: list[dict[str, Any]]) -> np.ndarray:
    """:func:`rotation_hits` of per-pair result rows (``rot_err`` None: no pose)."""
    return rotation_hits(
        np.array([np.inf if r["rot_err"] is None else r["rot_err"] for r in rows], float)
    )


def lowest_within_se(hits: np.ndarray, n_se: float = DEFAULT_SE) -> int:
    """The rule of :func:`rule_text` on ``G x P`` per-pair scores (grid thresholds in increasing
    order x validation pairs): the index of the lowest threshold whose mean score is at most
    ``n_se`` paired standard errors below the best one's (the best one itself if none is)."""
    means = hits.mean(axis=1)
    best = int(np.argmax(means))
    n = hits.shape[1]
    for t in range(best):
        d = hits[best] - hits[t]
        se = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0
        if means[best] - means[t] <= n_se * se:
            return t
    return best


def _scored_matches(model: torch.nn.Module, pairs: Any, device: torch.device) -> list[tuple]:
    """Per pair: (matches0, matching_scores0) at threshold 0, as numpy arrays."""
    from adapt.pairs.rendered import collate

    old = float(model.conf["filter_threshold"])
    model.set_filter_threshold(0.0)
    was = model.training
    model.eval()
    out = []
    try:
        with torch.no_grad():
            for i in range(len(pairs)):
                batch = {k: v.to(device) for k, v in collate([pairs[i]]).items()}
                pred = model(batch)
                out.append(
                    (
                        pred["matches0"][0].cpu().numpy().astype(np.int64),
                        pred["matching_scores0"][0].float().cpu().numpy(),
                    )
                )
    finally:
        model.set_filter_threshold(old)
        model.train(was)
    return out


def grid_results(
    model: torch.nn.Module,
    pairs: Any,
    device: torch.device,
    estimator: PoseEstimator,
    grid: tuple[float, ...] = THRESHOLD_GRID,
) -> dict[float, EvalResult]:
    """The evaluation of ``pairs`` at every threshold of ``grid``, from one forward pass per pair.

    Args:
        model: a learned matcher with ``set_filter_threshold`` and ``matching_scores0`` output.
        pairs: :class:`adapt.pairs.rendered.MatchingPairs`, in their render order.
        device: where the model runs.
        estimator: the pose estimator of the evaluation.
        grid: thresholds to try.

    Returns:
        ``{threshold: EvalResult}`` with one per-pair row per pair, in the order of ``pairs``.
    """
    scored = _scored_matches(model, pairs, device)
    results: dict[float, EvalResult] = {}
    for th in grid:

        def match(batch, th=th):
            m0, s0 = scored[int(batch["index"][0])]
            return np.where(s0 > th, m0, -1)

        results[th] = evaluate_pairs(pairs, match, estimator, progress=False)
    return results


def choose_match_threshold(
    model: torch.nn.Module,
    pairs: Any,
    device: torch.device,
    estimator: PoseEstimator,
    grid: tuple[float, ...] = THRESHOLD_GRID,
    n_se: float = DEFAULT_SE,
) -> dict[str, Any]:
    """The threshold of ``grid`` that :func:`rule_text` at ``n_se`` picks on ``pairs`` (see the
    module docstring).

    Args:
        model: a learned matcher with ``set_filter_threshold`` and ``matching_scores0`` output.
        pairs: validation pairs (:class:`adapt.pairs.rendered.MatchingPairs`), in their render
            order.
        device: where the model runs.
        estimator: the pose estimator of the evaluation.
        grid: thresholds to try.
        n_se: paired standard errors below the best value that the rule accepts.

    Returns:
        ``{"match_threshold", "rule", "grid", "acc_mean": {threshold: value}, "pairs",
        "summary"}`` (accuracies in %; ``summary``: the evaluation summary at the chosen
        threshold); ``match_threshold`` is None when there are no pairs.
    """
    if len(pairs) == 0:
        return {"match_threshold": None, "rule": rule_text(n_se), "grid": list(grid),
                "acc_mean": {}, "pairs": 0, "summary": {}}  # fmt: skip
    results = grid_results(model, pairs, device, estimator, grid)
    summaries = {th: r.summary() for th, r in results.items()}
    means = {th: float(np.mean([s[f"acc@{t}"] for t in THRESHOLDS])) for th, s in summaries.items()}
    order = sorted(grid)
    hits = np.stack([pair_hits(results[t].pairs) for t in order])
    best = order[lowest_within_se(hits, n_se)]
    return {
        "match_threshold": float(best),
        "rule": rule_text(n_se),
        "grid": [float(t) for t in grid],
        "acc_mean": {str(t): v for t, v in means.items()},
        "pairs": len(pairs),
        "summary": summaries[best],
    }
