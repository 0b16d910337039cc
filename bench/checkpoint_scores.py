"""Score every saved checkpoint of a run on a sweep's *tuning* objects (not a test).

Each checkpoint (and the base it started from) gets its own match threshold, chosen by the
fine-tunes' rule (adapt.evaluation.operating_point) on the sweep's validation objects, and is
then scored on test-style pairs of the tuning objects, which no fine-tune trains on and which
are not test objects. It answers whether the validation set picked the right checkpoint, and so
whether recipe changes (validation size, steps, lr) are worth trying, without looking at the
test objects. A pretraining folder works the same way (its base is the shipped base of its
matcher), which is how a longer pretraining stage is judged before it replaces a base;
``--also lightglue`` scores reference models on the same pairs (the zero-shot targets are
ratios to LightGlue's accuracies); ``--average 200,400,600`` also scores the mean of those
steps' weights (checkpoint averaging), and ``--against 'step 600'`` prints each checkpoint's
change per subset over that one's.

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

from adapt.core.device import resolve_device
from adapt.evaluation.evaluate import EvalResult
from adapt.evaluation.metrics import paired_difference
from adapt.evaluation.operating_point import THRESHOLD_GRID, grid_results, rotation_hits
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.evaluate import (
    FeatureBank,
    build_eval_config,
    evaluate_model,
    features_cache_dir,
    load_eval_model,
    render_test_sets,
    scan_loadable,
    validate_threshold,
)
from adapt.pairs.rendered import MatchingPairs
from synth.dataset import read_json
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


def averaged_checkpoint_folder(files: Sequence[Path], run: Path, into: Path) -> Path:
    """As :func:`checkpoint_folder`, for the uniform mean of the weights ``files`` (checkpoints
    of one run, :func:`adapt.training.optim.average_weights`)."""
    from safetensors.torch import load_file

    from adapt.training.optim import average_weights

    return checkpoint_folder(run, average_weights([load_file(str(f)) for f in files]), into)


def averages(steps: dict[str, Path | None], spec: str) -> dict[str, list[Path]]:
    """``{"average 200+400+600": [files]}`` for ``--average 200,400,600`` (steps of
    :func:`candidates`; ``all``: every saved step after 0)."""
    saved = {int(n.split()[1]): w for n, w in steps.items() if n.startswith("step ")}
    try:
        chosen = sorted(saved) if spec == "all" else [int(x) for x in spec.split(",")]
    except ValueError:
        raise SystemExit(f"--average {spec}: give steps as 200,400,600 or all") from None
    missing = [k for k in chosen if k not in saved]
    if missing or len(chosen) < 2:
        raise SystemExit(f"--average {spec}: needs two or more saved steps of {sorted(saved)}"
                         + (f"; not saved: {missing}" if missing else ""))  # fmt: skip
    return {"average " + "+".join(map(str, chosen)): [saved[k] for k in chosen]}


def weights_label(weights: Path | list[Path] | None) -> str | None:
    """What a score records as its weights: a file name, or the files averaged."""
    if weights is None:
        return None
    if isinstance(weights, list):
        return "mean(" + ", ".join(w.name for w in weights) + ")"
    return weights.name


def validation_value(validated: dict | None) -> float | None:
    """The validation mean rot acc@5/10/20 (%) at the threshold the operating-point rule chose
    (``validated``: :func:`adapt.evaluation.operating_point` output; None: not validated)."""
    if not validated or validated.get("match_threshold") is None:
        return None
    return validated["acc_mean"][str(float(validated["match_threshold"]))]


def subset_changes(scores: dict[str, dict], against: str) -> dict[str, dict[str, dict]]:
    """``{name: {subset: paired_difference}}``: each scored checkpoint's change in the mean rot
    acc@5/10/20 (points) over ``against``'s on the same pairs, per subset and over ``all``
    (the subsets come from a score that recorded them; all scores share one pair order)."""
    labelled = [sc["subsets"] for sc in scores.values() if "subsets" in sc]
    if against not in scores:
        raise SystemExit(f"--against {against}: not scored ({', '.join(scores)})")
    if not labelled:
        raise SystemExit("--against: no score records its pairs' subsets (rescore one model)")
    subsets = np.asarray(labelled[0])

    def hits_of(score: dict) -> np.ndarray:
        return rotation_hits(np.array([np.inf if e is None else e for e in score["rot_err"]]))

    ref = hits_of(scores[against])
    out: dict[str, dict[str, dict]] = {}
    for name, sc in scores.items():
        hits = hits_of(sc)
        out[name] = {}
        for subset in [*sorted(set(subsets)), "all"]:
            m = np.ones(len(subsets), bool) if subset == "all" else subsets == subset
            d = paired_difference(100 * ref[m], 100 * hits[m])
            out[name][subset] = d
    return out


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
    weights: dict[str, Path | list[Path] | None] | None = None,
    out: str | None = None,
) -> dict[str, dict]:
    """The scores of ``names`` from an earlier output ``path``, which must have scored the same
    base weights on the same tuning and validation objects at the same pairs per object (the
    three fine-tunes of a matcher share a base, so its scores need computing once).

    ``weights`` (``{"step N": file}``, as :func:`candidates` gives, and averages of files) adds
    the checkpoints the earlier output scored from files of the same names, so a run still
    training is scored step by step: each call scores only the steps saved since the last.
    ``path`` may be missing where it is ``out``, the file the call writes (the first call of
    such a series)."""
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
        if w is not None and scored.get(n, {}).get("weights") == weights_label(w)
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
    ap.add_argument(
        "--average",
        action="append",
        default=[],
        help="also score the uniform mean of these saved steps' weights, e.g. 200,400,600 "
        "or all (every saved step after 0); repeatable",
    )
    ap.add_argument(
        "--only",
        help="score only these candidates, comma-separated names as printed ('step 600', "
        "'average 200+400+600'; the base is always scored or reused), so that two processes "
        "can share a run's steps",
    )
    ap.add_argument(
        "--against",
        help="also print each checkpoint's change per subset over this one's (e.g. 'step 600', "
        "the step a run kept), paired over the same pairs",
    )
    ap.add_argument("--out", required=True, help="JSON file for the scores")
    args = ap.parse_args()

    split = read_json(args.split)["split"]
    run = Path(args.run)
    card = json.loads((run / "card.json").read_text())
    # the options are checked against the run's checkpoints before any rendering or scoring
    saved = candidates(run)
    steps: dict[str, Path | list[Path] | None] = dict(saved)
    for spec in args.average:
        steps.update(averages(saved, spec))
    models = {**steps, **{name: None for name in args.also}}
    if args.against and args.against not in models:
        raise SystemExit(f"--against {args.against}: no candidate of that name ({sorted(models)})")
    if args.only:
        wanted = {n.strip() for n in args.only.split(",")}
        unknown = sorted(wanted - set(models))
        if unknown:
            raise SystemExit(f"--only: no candidate {unknown}; the run has {sorted(models)}")
        models = {n: w for n, w in models.items() if n in wanted | {"base"}}
    scores = reused_scores(
        args.reuse, card, split, args.pairs_per_object, ["base", *args.also], steps, args.out
    )
    models = {name: w for name, w in models.items() if name not in scores}
    scorer = GridScorer(args.recipe, args.meshes, args.pairs_per_object)
    conf, bank = scorer.conf, scorer.bank
    val = [scorer.records[i] for i in split["val"]]
    datasets = scorer.test_sets(split["tune"])
    with tempfile.TemporaryDirectory() as tmp:
        for name, weights in models.items():
            folder = Path(tmp) / name.replace(" ", "_").replace("+", "_")
            if isinstance(weights, list):
                spec = str(averaged_checkpoint_folder(weights, run, folder))
            elif weights is not None:
                spec = str(checkpoint_folder(run, weights, folder))
            else:
                spec = card["matcher"]["name"] if name == "base" else name
            model = load_eval_model(spec, conf, bank)
            validate_threshold(model, args.meshes, val, conf, True)
            result, _ = evaluate_model(model, datasets, conf, progress=True)
            s = result.summary()
            scores[name] = {
                "weights": weights_label(weights),
                "threshold": model.validated["match_threshold"] if model.validated else None,
                # the validation acc_mean at that threshold: what the trainer's rule compares
                "validation": validation_value(model.validated),
                "summary": s,
                "by_subset": result.by("subset"),
                "rot_err": [float(p["rot_err"]) for p in result.pairs],
                "pair_ids": [p["pair_id"] for p in result.pairs],
                "subsets": [p["subset"] for p in result.pairs],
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
    if args.against:
        for name, by in subset_changes(scores, args.against).items():
            if name != args.against:
                changes = [f"{k} {d['mean']:+.1f} +- {d['se']:.1f}" for k, d in by.items()]
                print(f"{name} - {args.against}: " + ", ".join(changes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
