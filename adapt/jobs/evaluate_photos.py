"""``adapt eval --photos DIR``: pose accuracy on real, posed photos (COLMAP text models).

Each COLMAP model under ``DIR`` is one object (:func:`adapt.pairs.colmap.find_models`). Per
object and subset (``eval.baselines``: Easy 15-45 deg, Hard 60-90 deg, as for renders), up to
``eval.pairs_per_object`` image pairs whose relative rotation lies in the subset's range are
drawn (seeded by ``photos.seed``; ``photos.pairs_per_object``, the command's
``--pairs-per-object``); each is matched, its relative pose estimated with the same
:class:`adapt.evaluation.pose.PoseEstimator` and scored against COLMAP's poses with the same
metrics. Photos have no depth, so match precision/recall are not defined (reported as ``-``):
the table is pose accuracy/AUC, failures and near-identity poses.

COLMAP's poses are the ground truth: their own error (typically < 0.5 deg for a good object
reconstruction) is a floor under the smallest threshold.
"""

from __future__ import annotations

import datetime
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from adapt.core.protocol import make_protocol
from adapt.evaluation.evaluate import pose_outcome, subset_name
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.evaluate import (
    RESULTS_FORMAT,
    RESULTS_VERSION,
    EvalError,
    check_eval_out,
    dump_json,
    eval_schema,
    load_eval_model,
    parse_baselines,
    scan_loadable,
    summarise,
    val_objects,
    validate_threshold,
    write_json,
)
from adapt.pairs.photos import PhotoPairs, photo_set_spec
from adapt.training.lock import run_lock
from synth.config import merge
from synth.outputs import check_not_owned, check_output_dir


def photo_test_pairs(photos: str | Path, features: Any, conf: dict[str, Any]) -> PhotoPairs:
    """The test pairs of an evaluation on photos: ``photos.pairs_per_object`` per object and
    subset of ``eval.baselines``, drawn by ``photos.seed``."""
    subsets = parse_baselines(conf["eval"]["baselines"])
    ph = conf["photos"]
    return PhotoPairs(photos, features, subsets, int(ph["pairs_per_object"]), ph["max_size"],
                      ph["seed"])  # fmt: skip


def photo_protocol(model: Any, conf: dict[str, Any], pairs: PhotoPairs) -> Any:
    """The protocol (:mod:`adapt.core.protocol`) of ``model`` scored on photo test pairs made by
    :func:`photo_test_pairs`: which photos and how pairs were drawn instead of how pairs were
    rendered, so runs on the same photos compare and rendered ones do not."""
    test_set = photo_set_spec(
        pairs.model_hashes(), parse_baselines(conf["eval"]["baselines"]),
        int(conf["photos"]["pairs_per_object"]), conf["photos"],
    )  # fmt: skip
    return make_protocol(
        model.features.conf, model.matcher, model.matcher_conf, conf["eval"]["pose"],
        PoseEstimator(conf["eval"]["pose"]).backend_name, conf["labels"], test_set,
        model.validated,
    )  # fmt: skip


def _check_photo_keys(meshes: str | Path | None, conf: dict[str, Any]) -> None:
    """The keys that only rendered test pairs use are refused with --photos, not ignored;
    ``eval.val_ids`` and ``--meshes`` come together."""
    val_ids = conf["eval"]["val_ids"]
    if conf["eval"]["test_ids"] is not None:
        raise EvalError(
            "eval.test_ids names rendered test objects; with --photos every model under it is "
            "a test object: drop eval.test_ids"
        )
    if not val_ids:
        if meshes is not None:
            raise EvalError(
                "--meshes with --photos only serves eval.val_ids (the validation objects that "
                "choose a zero-shot threshold); pass eval.val_ids=[...] or drop --meshes"
            )
        return
    if meshes is None:
        raise EvalError(
            "eval.val_ids chooses the threshold on rendered validation objects: pass --meshes "
            "with them (e.g. the folder the fine-tune was trained on, its card's val objects)"
        )


def _validate_on_meshes(
    model: Any, meshes: str | Path | None, conf: dict[str, Any], progress: bool
) -> None:
    """The zero-shot operating point of a photo evaluation, chosen on rendered ``eval.val_ids``
    of ``meshes`` (keys checked by :func:`_check_photo_keys`)."""
    val_ids = conf["eval"]["val_ids"]
    if not val_ids:
        return
    assert meshes is not None
    val = val_objects(scan_loadable(meshes, conf), val_ids)
    validate_threshold(model, meshes, val, conf, progress)


def run_photo_eval(
    photos: str | Path,
    ckpt: str,
    conf: dict[str, Any],
    out: str | Path,
    progress: bool = True,
    draw: int = 0,
    meshes: str | Path | None = None,
) -> dict[str, Any]:
    """The whole ``adapt eval --photos`` job; writes ``out/results.json`` (same layout as
    :func:`adapt.jobs.evaluate.run_eval`) and, with ``draw > 0``, the first ``draw`` pairs of
    each subset to ``out/matches/`` (RANSAC inliers green, outliers red); returns the results.

    A model without a chosen threshold (a base, zero-shot) gets the one the fine-tunes' rule
    chooses on ``eval.val_ids``, rendered from ``meshes`` (photos have no depth, so no ground
    truth matches to choose on), so that it compares with a fine-tune validated alike."""
    from tqdm.auto import tqdm

    from adapt.evaluation.viz import draw_pose_matches
    from adapt.pairs.colmap import find_models
    from adapt.pairs.rendered import collate

    start = time.time()
    conf = merge(eval_schema(), conf)
    subsets = parse_baselines(conf["eval"]["baselines"])
    _check_photo_keys(meshes, conf)  # usage errors before any folder, model or render
    find_models(photos)
    check_not_owned(out, "--out")
    out = check_output_dir(out, "--out", create=True)
    check_output_dir(conf["data"]["cache_dir"], "data.cache_dir")  # the feature cache
    model = load_eval_model(ckpt, conf)
    _validate_on_meshes(model, meshes, conf, progress)
    estimator = PoseEstimator(conf["eval"]["pose"])
    pairs = photo_test_pairs(photos, model.features, conf)
    protocol = photo_protocol(model, conf, pairs)
    check_eval_out(out, model, protocol.hash())
    with run_lock(out):  # one owner per --out
        found = pairs.found
        rows: list[dict[str, Any]] = []
        drawn: dict[str, int] = {}
        for k in tqdm(range(len(pairs)), desc="photo pairs", unit="pair", disable=not progress):
            rec = pairs.records[k]
            subset = subset_name(rec.baseline)
            v0, v1 = pairs.view(k, 0), pairs.view(k, 1)
            m0 = np.asarray(model.match(collate([pairs[k]]))).astype(np.int64)
            k0 = v0["feats"]["keypoints"].numpy().astype(np.float64)
            k1 = v1["feats"]["keypoints"].numpy().astype(np.float64)
            valid = m0 >= 0
            p0, p1 = k0[valid], k1[m0[valid]]
            pose = estimator.estimate(p0, p1, v0["K"], v1["K"])
            row = {
                "pair_id": rec.pair_id,
                "mesh_id": rec.mesh_id,
                "category": rec.category,
                "subset": subset,
                "angle_deg": rec.angle_deg,
                **pose_outcome(pose, rec.T_1_0_matrix, int(valid.sum())),
                # no depth, no GT matches: precision/recall undefined (summaries show "-")
                "n_predicted": 0,
                "n_correct": 0,
                "n_gt": 0,
            }
            rows.append(row)
            if drawn.get(subset, 0) < draw:
                drawn[subset] = drawn.get(subset, 0) + 1
                inliers = None if pose is None else pose.inliers
                path = out / "matches" / f"{subset}_{drawn[subset]:02d}.png"
                label = f"{rec.mesh_id} {rec.names[0]}-{rec.names[1]}"
                draw_pose_matches(v0["image"], v1["image"], p0, p1, inliers, row["rot_err"],
                                  path, label)  # fmt: skip
        if not rows:
            raise EvalError(
                f"no image pair under --photos {photos} has a relative rotation in "
                f"{', '.join(subsets)}; photograph the object from more directions or pass "
                "--baseline with other ranges"
            )
        # The protocol (adapt.core.protocol) of photo pairs: which photos and how pairs were drawn
        # instead of how pairs were rendered; runs on the same photos compare, rendered ones do not.
        results = {
            "format": RESULTS_FORMAT,
            "version": RESULTS_VERSION,
            "protocol": protocol.to_json(),
            "protocol_hash": protocol.hash(),
            "model": model.describe(),
            "photos": str(photos),
            "test_objects": list(found),
            "held_out": {"how": "COLMAP models under --photos", "excluded": []},
            "estimator": estimator.backend_name,
            "background": {"kind": "photos"},
            "config": conf,
            "summary": summarise(rows),
            "pairs": rows,
            "run": {
                "seconds": round(time.time() - start, 3),
                "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            },
        }
        write_json(out / "results.json", results)
    return json.loads(dump_json(results))
