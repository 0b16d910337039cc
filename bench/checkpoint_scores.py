"""Score every saved checkpoint of a run on a sweep's *tuning* objects (not a test).

Each checkpoint (and the base it started from) gets its own match threshold, chosen by the
fine-tunes' rule (adapt.evaluation.operating_point) on the sweep's validation objects, and is
then scored on test-style pairs of the tuning objects, which no fine-tune trains on and which
are not test objects. It answers whether the validation set picked the right checkpoint, and so
whether recipe changes (validation size, steps, lr) are worth trying, without looking at the
test objects. A pretraining folder works the same way (its base is the shipped base of its
matcher), which is how a longer pretraining stage is judged before it replaces a base;
``--also lightglue`` scores reference models on the same pairs (the zero-shot targets are
ratios to LightGlue's accuracies).

    .venv/bin/python bench/checkpoint_scores.py --meshes ../shared/meshes/ycb \\
        --split runs/sweep_ycb_v2/results.json --run runs/sweep_ycb_v2/runs/omniglue-n30-XXXX \\
        --pairs-per-object 8 --out runs/checkpoint_scores/omniglue-n30.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from adapt.data import MatchingPairs
from adapt.device import resolve_device
from adapt.evaluation.evaluate import EvalResult
from adapt.evaluation.operating_point import THRESHOLD_GRID, grid_results
from adapt.evaluation.pose import PoseEstimator
from adapt.evaluation.run import (
    FeatureBank,
    build_eval_config,
    evaluate_model,
    features_cache_dir,
    load_eval_model,
    render_test_sets,
    scan_loadable,
    validate_threshold,
)
from synth.gt import KeypointLabeler


class GridScorer:
    """Scores models on rendered pairs of a mesh folder at every threshold of a grid, from one
    matching pass each (:func:`adapt.evaluation.operating_point.grid_results`), with the
    recipe's evaluation settings at ``pairs_per_object`` test pairs per object and subset."""

    def __init__(self, recipe: str, meshes: str | Path, pairs_per_object: int) -> None:
        conf = build_eval_config(recipe, [f"eval.pairs_per_object={pairs_per_object}"])
        # every model on the recipe's keypoints, as the sweep scores them (same_keypoints)
        conf["eval"]["max_keypoints"] = conf["features"]["extractor"]["max_keypoints"]
        self.conf, self.meshes = conf, meshes
        self.records = {r.mesh_id: r for r in scan_loadable(meshes, conf)}
        self.bank = FeatureBank(features_cache_dir(conf), conf["eval"]["device"])
        self.device = resolve_device(conf["eval"]["device"])
        self.estimator = PoseEstimator(conf["eval"]["pose"])
        self.labeler = KeypointLabeler(conf["labels"])

    def test_sets(self, ids: Sequence[str]) -> list:
        """The test-style pair sets (rendered once, then cached) of the objects ``ids``."""
        return render_test_sets(self.meshes, [self.records[i] for i in ids], self.conf, True)

    def grid(
        self, spec: str, sets: Sequence, grid: Sequence[float] = THRESHOLD_GRID, name: str = ""
    ) -> dict[float, EvalResult]:
        """``{threshold: result}`` of the model ``spec`` (a matcher name or checkpoint folder,
        as ``adapt eval --ckpt`` reads it) on the pairs of ``sets``."""
        model = load_eval_model(spec, self.conf, self.bank)
        pairs = MatchingPairs(list(sets), model.features, self.labeler)
        pairs.precompute(True, desc=f"features ({name or spec})")
        return grid_results(model.module, pairs, self.device, self.estimator, tuple(grid))


def checkpoint_folder(run: Path, weights: Path | dict, into: Path) -> Path:
    """A folder that ``load_eval_model`` reads as this one checkpoint (a weights file, or a
    state dict to save), without a chosen operating point (so the threshold is chosen for
    these weights)."""
    into.mkdir(parents=True)
    card = json.loads((run / "card.json").read_text())
    card.pop("operating_point", None)
    (into / "card.json").write_text(json.dumps(card))
    if isinstance(weights, dict):
        from safetensors.torch import save_file

        save_file(weights, str(into / "best.safetensors"))
    else:
        shutil.copy(weights, into / "best.safetensors")
    return into


def mixed_checkpoint_folder(run: Path, weight: float, into: Path) -> Path:
    """As :func:`checkpoint_folder`, for the run's ``best`` weights mixed with its base's
    (:func:`adapt.training.optim.interpolate_weights`, ``weight`` on the fine-tune)."""
    from safetensors.torch import load_file

    from adapt.training.optim import interpolate_weights

    card = json.loads((run / "card.json").read_text())
    tuned = load_file(str(run / "best.safetensors"))
    start = load_file(card["base"]["path"])
    return checkpoint_folder(run, interpolate_weights(start, tuned, weight), into)


def candidates(run: Path) -> dict[str, Path | None]:
    """``{"base": None, "step N": weights}`` for every checkpoint a fine-tune kept on disk:
    the last ones, and with ``train.keep_validated`` every validated step (step 0 is the
    base)."""
    steps: dict[int, Path] = {}
    for pattern in ("last-*.safetensors", "validated-*.safetensors"):
        for w in sorted((run / "checkpoints").glob(pattern)):
            steps[int(w.name.split("-")[1])] = w
    out: dict[str, Path | None] = {"base": None}
    out.update({f"step {k}": steps[k] for k in sorted(steps) if k > 0})
    return out


def reused_scores(
    path: str | None,
    card: dict,
    split: dict,
    pairs_per_object: int,
    names: Sequence[str],
    weights: dict[str, Path | None] | None = None,
    out: str | None = None,
) -> dict[str, dict]:
    """The scores of ``names`` from an earlier output ``path``, which must have scored the same
    base weights on the same tuning and validation objects at the same pairs per object (the
    three fine-tunes of a matcher share a base, so its scores need computing once).

    ``weights`` (``{"step N": file}``, as :func:`candidates` gives) adds the checkpoints the
    earlier output scored from a file of the same name, so a run still training is scored step
    by step: each call scores only the steps saved since the last. ``path`` may be missing
    where it is ``out``, the file the call writes (the first call of such a series)."""
    if path is None or (path == out and not Path(path).is_file()):
        return {}  # the first of the step-by-step calls (--reuse OUT --out OUT)
    if not Path(path).is_file():
        raise SystemExit(f"--reuse {path}: no such file (an earlier --out of this script)")
    earlier = json.loads(Path(path).read_text())
    earlier_base = json.loads((Path(earlier["run"]) / "card.json").read_text())["base"]["path"]
    same = {
        "base weights": (earlier_base, card["base"]["path"]),
        "tuning objects": (earlier["tune_objects"], split["tune"]),
        "validation objects": (earlier["val_objects"], split["val"]),
        "pairs per object": (earlier["pairs_per_object"], pairs_per_object),
    }
    for what, (theirs, ours) in same.items():
        if theirs != ours:
            raise SystemExit(f"--reuse {path}: its {what} differ ({theirs} vs {ours})")
    scored = earlier["scores"]
    same_file = [
        n
        for n, w in (weights or {}).items()
        if w is not None and scored.get(n, {}).get("weights") == w.name
    ]
    return {n: {k: v for k, v in scored[n].items() if k != "mean_gain"}
            for n in [*names, *same_file] if n in scored}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", required=True, help="a sweep's results.json (its 'split')")
    ap.add_argument("--run", required=True, help="a fine-tune folder (with checkpoints/)")
    ap.add_argument("--pairs-per-object", type=int, default=8)
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--also", action="append", default=[],
                    help="a reference model scored on the same pairs (e.g. lightglue)")  # fmt: skip
    ap.add_argument(
        "--reuse",
        help="scores of a run with the same base, split and pairs "
        "(an earlier --out): its base and --also scores are taken, not recomputed, and so are "
        "its scores of this run's steps from the same weights file (--reuse OUT --out OUT "
        "scores the steps saved since; OUT may not exist yet)",
    )
    ap.add_argument("--out", required=True, help="JSON file for the scores")
    args = ap.parse_args()

    split = json.loads(Path(args.split).read_text())["split"]
    run = Path(args.run)
    scorer = GridScorer(args.recipe, args.meshes, args.pairs_per_object)
    conf, bank = scorer.conf, scorer.bank
    val = [scorer.records[i] for i in split["val"]]
    datasets = scorer.test_sets(split["tune"])
    card = json.loads((run / "card.json").read_text())
    steps = candidates(run)
    scores = reused_scores(
        args.reuse, card, split, args.pairs_per_object, ["base", *args.also], steps, args.out
    )
    models = {**steps, **{name: None for name in args.also}}
    models = {name: w for name, w in models.items() if name not in scores}
    with tempfile.TemporaryDirectory() as tmp:
        for name, weights in models.items():
            if weights is not None:
                spec = str(checkpoint_folder(run, weights, Path(tmp) / name.replace(" ", "_")))
            else:
                spec = card["matcher"]["name"] if name == "base" else name
            model = load_eval_model(spec, conf, bank)
            validate_threshold(model, args.meshes, val, conf, True)
            result, _ = evaluate_model(model, datasets, conf, progress=True)
            s = result.summary()
            scores[name] = {
                "weights": weights.name if weights is not None else None,
                "threshold": model.validated["match_threshold"] if model.validated else None,
                "summary": s,
                "by_subset": result.by("subset"),
                "rot_err": [float(p["rot_err"]) for p in result.pairs],
            }
            print(name, scores[name]["threshold"], flush=True)
            for subset, sub in scores[name]["by_subset"].items():
                acc = {k: round(v, 1) for k, v in sub.items() if k.startswith("acc@")}
                print(f"  {subset}: {acc} near-identity {sub['near_identity']}"
                      f" failures {sub['failures']}", flush=True)  # fmt: skip
    base = np.asarray(scores["base"]["rot_err"])
    for name, sc in scores.items():
        e = np.asarray(sc["rot_err"])
        d = np.mean([(e < t).astype(float) - (base < t) for t in (5, 10, 20)], axis=0)
        sc["mean_gain"] = {"points": 100 * float(d.mean()),
                           "se": 100 * float(d.std(ddof=1) / np.sqrt(len(d)))}  # fmt: skip
        print(f"{name}: mean gain {sc['mean_gain']['points']:+.1f} +- {sc['mean_gain']['se']:.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"run": str(run), "tune_objects": split["tune"], "val_objects": split["val"],
               "pairs_per_object": args.pairs_per_object, "scores": scores}  # fmt: skip
    out.write_text(json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
