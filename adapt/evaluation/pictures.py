"""Pictures of evaluated rendered pairs as a person checks them: the matches that went into the
pose, RANSAC inliers green and outliers red, with the rotation error in the title.

The pairs are matched and their pose estimated again (cached features, fixed RANSAC seed), so
each picture shows exactly the outcome that ``results.json`` scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adapt.evaluation.evaluate import pose_outcome, subset_name
from adapt.evaluation.pose import PoseEstimator


def draw_rendered_pairs(
    model: Any, datasets: Sequence[Any], conf: dict[str, Any], out: str | Path, per_subset: int
) -> list[Path]:
    """Draw the first ``per_subset`` pairs of each subset of ``datasets`` (rendered test sets)
    matched by ``model`` (:class:`adapt.jobs.evaluate.EvalModel`) to
    ``out/<subset>_<k>.png``; returns the files."""
    from adapt.evaluation.viz import draw_pose_matches
    from adapt.pairs.rendered import MatchingPairs, collate
    from synth.gt import KeypointLabeler

    pairs = MatchingPairs(list(datasets), model.features, KeypointLabeler(conf["labels"]))
    estimator = PoseEstimator(conf["eval"]["pose"])
    counts: dict[str, int] = {}
    files = []
    for i, rec in enumerate(pairs.records):
        subset = subset_name(rec.baseline)
        if counts.get(subset, 0) >= per_subset:
            continue
        counts[subset] = counts.get(subset, 0) + 1
        item = pairs[i]
        m0 = np.asarray(model.match(collate([item]))).astype(np.int64)
        valid = m0 >= 0
        p0 = item["keypoints0"].numpy().astype(np.float64)[valid]
        p1 = item["keypoints1"].numpy().astype(np.float64)[m0[valid]]
        pose = estimator.estimate(p0, p1, rec.K(0), rec.K(1))
        rot_err = pose_outcome(pose, rec.T_1_0_matrix, len(p0))["rot_err"]
        path = Path(out) / f"{subset}_{counts[subset]:02d}.png"
        files.append(
            draw_pose_matches(
                pairs.image(i, 0),
                pairs.image(i, 1),
                p0,
                p1,
                None if pose is None else pose.inliers,
                rot_err,
                path,
                f"{rec.pair_id} ({rec.angle_deg:.0f} deg)",
            )  # fmt: skip
        )
    return files
