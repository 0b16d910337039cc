"""How much does the validation set's size decide which checkpoint a fine-tune keeps?

Measured on a sweep's *tuning* objects (never its test objects). For each fine-tune folder
given, every candidate (the base and each saved checkpoint) is matched once on
``--val-pairs`` validation pairs per validation object and subset and on the tuning objects'
test-style pairs; every threshold of the grid is scored from that one pass
(:func:`adapt.evaluation.operating_point.grid_results`). The fine-tunes' selection rule (the
(checkpoint, threshold) with the highest mean rot acc@5/10/20; an earlier checkpoint wins a tie,
as in the trainer, and a higher threshold wins a tie, as in the operating-point rule) is then
replayed on random subsets of k validation pairs per object and subset, for each k of
``--sizes``; what each replay keeps is scored on the tuning objects. The output gives, per k,
the mean and spread of the kept model's tuning score, its regret against the best candidate on
the tuning objects, and how often each candidate is kept: so whether more validation pairs would
pick better checkpoints, before a recipe change pays for them in every fine-tune.

    .venv/bin/python bench/validation_noise.py --meshes ../shared/meshes/ycb \\
        --split runs/sweep_ycb_v3/results.json \\
        --run runs/sweep_ycb_v3/runs/superglue-n30-XXXX --val-pairs 24 \\
        --out runs/validation_noise/superglue-n30.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from checkpoint_scores import candidates, checkpoint_folder

from adapt.data import MatchingPairs, render_sets
from adapt.device import resolve_device
from adapt.evaluation.evaluate import THRESHOLDS
from adapt.evaluation.operating_point import THRESHOLD_GRID, grid_results
from adapt.evaluation.pose import PoseEstimator
from adapt.evaluation.run import (
    FeatureBank,
    build_eval_config,
    features_cache_dir,
    load_eval_model,
    render_test_sets,
    scan_loadable,
)
from adapt.recipe import VAL_SEED_OFFSET
from synth.gt import KeypointLabeler


def hits(rows: list[dict[str, Any]]) -> np.ndarray:
    """Per pair: the mean over @5/10/20 deg of (rotation error below the threshold), in 0..1."""
    rot = np.array([np.inf if r["rot_err"] is None else r["rot_err"] for r in rows], float)
    return np.mean([rot < t for t in THRESHOLDS], axis=0)


def pick(scores: np.ndarray) -> tuple[int, int]:
    """The rule's choice in ``scores[candidate, threshold]`` (thresholds in grid order):
    per candidate its best threshold (ties to the higher), then the first candidate at the
    maximum (the trainer keeps a new best only when it is strictly better)."""
    best_th = [len(row) - 1 - int(np.argmax(row[::-1])) for row in scores]
    vals = np.array([scores[c, t] for c, t in enumerate(best_th)])
    c = int(np.argmax(vals))
    return c, best_th[c]


def replay(
    val: np.ndarray, groups: np.ndarray, tune: np.ndarray, sizes: list[int], draws: int, seed: int
) -> dict[str, Any]:
    """Replay the selection on random validation subsets.

    Args:
        val: ``C x G x P`` per-pair hits on the validation pairs (candidates, grid, pairs).
        groups: ``P`` the (object, subset) group of each validation pair.
        tune: ``C x G`` tuning-object scores (%).
        sizes: validation pairs per group to draw (without replacement).
    """
    rng = np.random.default_rng(seed)
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    oracle = float(tune.max())
    out: dict[str, Any] = {"oracle": oracle, "by_size": {}}
    for k in sizes:
        picks = []
        for _ in range(draws if k < min(len(m) for m in members) else 1):
            idx = np.concatenate(
                [rng.choice(m, size=min(k, len(m)), replace=False) for m in members]
            )
            picks.append(pick(val[:, :, idx].mean(axis=2)))
        got = np.array([tune[c, t] for c, t in picks])
        kept = defaultdict(int)
        for c, _ in picks:
            kept[c] += 1
        out["by_size"][str(k)] = {
            "val_pairs": int(sum(min(k, len(m)) for m in members)),
            "draws": len(picks),
            "tune_mean": float(got.mean()),
            "tune_sd": float(got.std()),
            "regret_mean": float(oracle - got.mean()),
            "kept": {int(c): n / len(picks) for c, n in sorted(kept.items())},
        }
    return out


def score_run(args: argparse.Namespace, run: Path, split: dict[str, Any]) -> dict[str, Any]:
    conf = build_eval_config(args.recipe, [f"eval.pairs_per_object={args.tune_pairs}"])
    conf["eval"]["max_keypoints"] = conf["features"]["extractor"]["max_keypoints"]
    by_id = {r.mesh_id: r for r in scan_loadable(args.meshes, conf)}
    tune_objs = [by_id[i] for i in split["tune"]]
    val_objs = [by_id[i] for i in split["val"]]
    bank = FeatureBank(features_cache_dir(conf), conf["eval"]["device"])
    device = resolve_device(conf["eval"]["device"])
    estimator = PoseEstimator(conf["eval"]["pose"])
    labeler = KeypointLabeler(conf["labels"])
    per_subset = {"easy": args.val_pairs, "hard": args.val_pairs}
    val_sets = render_sets(
        Path(args.meshes), val_objs, conf["render"], per_subset,
        Path(conf["data"]["cache_dir"]), True, seed_offset=VAL_SEED_OFFSET,
    )  # fmt: skip
    tune_sets = render_test_sets(args.meshes, tune_objs, conf, True)
    card = json.loads((run / "card.json").read_text())
    cands = candidates(run)
    val_hits, tune_scores, groups = [], [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name, weights in cands.items():
            spec = (
                card["matcher"]["name"]
                if weights is None
                else str(checkpoint_folder(run, weights, Path(tmp) / name.replace(" ", "_")))
            )
            model = load_eval_model(spec, conf, bank)
            rows = {}
            for role, sets in (("val", val_sets), ("tune", tune_sets)):
                pairs = MatchingPairs(list(sets), model.features, labeler)
                pairs.precompute(True, desc=f"features ({role}, {name})")
                rows[role] = grid_results(model.module, pairs, device, estimator)
            val_hits.append([hits(rows["val"][th].pairs) for th in THRESHOLD_GRID])
            tune_scores.append([100 * hits(rows["tune"][th].pairs).mean() for th in THRESHOLD_GRID])
            if groups is None:
                keys = [
                    f"{r['subset']}:{r['pair_id'].split('/')[0]}"
                    for r in rows["val"][THRESHOLD_GRID[0]].pairs
                ]
                groups = np.unique(keys, return_inverse=True)[1]
            print(name, "tune", np.round(tune_scores[-1], 1), flush=True)
    val, tune = np.array(val_hits), np.array(tune_scores)
    sizes = sorted({min(k, args.val_pairs) for k in args.sizes})
    result = replay(val, groups, tune, sizes, args.draws, args.seed)
    result.update(
        run=str(run),
        candidates=list(cands),
        grid=list(THRESHOLD_GRID),
        val_objects=split["val"],
        tune_objects=split["tune"],
        val_pairs_per_subset=args.val_pairs,
        tune_pairs_per_subset=args.tune_pairs,
        val_scores=(100 * val.mean(axis=2)).round(2).tolist(),
        tune_scores=tune.round(2).tolist(),
    )
    return result


def format_result(res: dict[str, Any]) -> str:
    names = res["candidates"]
    lines = [
        f"{res['run']}: oracle on tuning objects {res['oracle']:.1f} "
        f"(candidates {', '.join(names)})",
        "| val pairs per object & subset | val pairs | kept model's tuning score (mean +- sd) "
        "| regret | kept |",
        "|---:|---:|---|---:|---|",
    ]
    for k, r in res["by_size"].items():
        kept = ", ".join(f"{names[int(c)]} {100 * p:.0f} %" for c, p in r["kept"].items())
        lines.append(
            f"| {k} | {r['val_pairs']} | {r['tune_mean']:.1f} +- {r['tune_sd']:.1f} "
            f"| {r['regret_mean']:.1f} | {kept} |"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", required=True, help="a sweep's results.json (its 'split')")
    ap.add_argument("--run", required=True, action="append", help="fine-tune folder(s)")
    ap.add_argument("--val-pairs", type=int, default=24, help="per validation object and subset")
    ap.add_argument("--tune-pairs", type=int, default=8, help="per tuning object and subset")
    ap.add_argument(
        "--sizes", type=lambda s: [int(x) for x in s.split(",")], default=[4, 8, 16, 24]
    )
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--out", required=True, help="JSON file")
    args = ap.parse_args()
    split = json.loads(Path(args.split).read_text())["split"]
    results = []
    for run in args.run:
        results.append(score_run(args, Path(run), split))
        print(format_result(results[-1]), flush=True)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
