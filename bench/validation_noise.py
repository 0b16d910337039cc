"""How much does the validation set's size decide which checkpoint a fine-tune keeps?

Measured on a sweep's validation and *tuning* objects (never its test objects). For each
fine-tune folder given, every candidate (the base and each saved checkpoint) is matched once on
``--pairs`` test-style pairs per object and subset of those objects (the validation objects'
own validation renders, the tuning objects' test-seed renders), and every threshold of the grid
is scored from that one pass (:func:`adapt.evaluation.operating_point.grid_results`). The
fine-tunes' selection rule (the (checkpoint, threshold) with the highest mean rot acc@5/10/20;
an earlier checkpoint wins a tie, as in the trainer, and a higher threshold wins a tie, as in the
operating-point rule of sweeps v3 and v4, before the one-SE rule of bench/threshold_rule.py) is
then replayed on random validation sets of V objects with k pairs per
object and subset (``--configs VxK,...``), and what it keeps is scored on the objects *not*
drawn. Per configuration the output gives the kept model's held-out score, its gain over the
base (validated by the same rule on the same draw), its regret against the best candidate on the
held-out objects, and how often each candidate is kept: whether a larger validation set (more
objects or more pairs) would keep better checkpoints, before a recipe change pays for it in
every fine-tune. The trainer also chose among checkpoints it did not keep on disk (it keeps the
last two and the best), so the replay's choice is among fewer candidates.

    .venv/bin/python bench/validation_noise.py --meshes ../shared/meshes/ycb \\
        --split runs/sweep_ycb_v3/results.json \\
        --run runs/sweep_ycb_v3/runs/superglue-n30-XXXX \\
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
from checkpoint_scores import GridScorer, candidates, checkpoint_folder

from adapt.data import render_sets
from adapt.evaluation.operating_point import THRESHOLD_GRID, pair_hits
from adapt.recipe import VAL_SEED_OFFSET


def best_threshold(row: np.ndarray) -> int:  # the sweep v3/v4 rule, before the one-SE rule
    """The index of the best score in ``row`` (thresholds in grid order; ties to the higher)."""
    return len(row) - 1 - int(np.argmax(row[::-1]))


def pick(scores: np.ndarray) -> tuple[int, int]:
    """The rule's choice in ``scores[candidate, threshold]``: per candidate its best threshold,
    then the first candidate at the maximum (the trainer keeps a new best only when it is
    strictly better)."""
    best_th = [best_threshold(row) for row in scores]
    vals = np.array([scores[c, t] for c, t in enumerate(best_th)])
    c = int(np.argmax(vals))
    return c, best_th[c]


def replay(
    pair_hits: np.ndarray,
    groups: np.ndarray,
    objects: np.ndarray,
    configs: list[tuple[int, int]],
    draws: int,
    seed: int,
) -> dict[str, Any]:
    """Replay the selection on random validation sets and score it on the other objects.

    Args:
        pair_hits: ``C x G x P`` per-pair hits (candidates, grid thresholds, pairs), 0..1.
        groups: ``P`` the (object, subset) group of each pair.
        objects: ``P`` the object of each pair.
        configs: ``(V, k)``: V validation objects, k pairs per object and subset (at most all).
        draws: random validation sets per configuration.

    Returns:
        ``{"VxK": {"val_pairs", "draws", "kept_score", "kept_sd", "gain_over_base",
        "gain_sd", "regret", "kept": {candidate: share}}}``; scores in % on held-out objects.
    """
    rng = np.random.default_rng(seed)
    ids = np.unique(objects)
    by_group = {g: np.flatnonzero(groups == g) for g in np.unique(groups)}
    groups_of = {o: sorted({int(g) for g in groups[objects == o]}) for o in ids}
    out: dict[str, Any] = {}
    for n_obj, k in configs:
        if not 0 < n_obj < len(ids):
            raise ValueError(f"{n_obj} validation objects: need 1..{len(ids) - 1}")
        got, gain, regret, n_val = [], [], [], []
        kept: dict[int, int] = defaultdict(int)
        for _ in range(draws):
            chosen = rng.choice(ids, size=n_obj, replace=False)
            sel = [
                rng.choice(by_group[g], size=min(k, len(by_group[g])), replace=False)
                for o in chosen
                for g in groups_of[o]
            ]
            idx = np.concatenate(sel)
            val = pair_hits[:, :, idx].mean(axis=2)
            c, t = pick(val)
            held = pair_hits[:, :, ~np.isin(objects, chosen)].mean(axis=2) * 100
            got.append(held[c, t])
            gain.append(held[c, t] - held[0, best_threshold(val[0])])
            regret.append(held.max() - held[c, t])
            n_val.append(len(idx))
            kept[c] += 1
        out[f"{n_obj}x{k}"] = {
            "val_objects": n_obj,
            "pairs_per_subset": k,
            "val_pairs": int(np.mean(n_val)),
            "draws": draws,
            "kept_score": float(np.mean(got)),
            "kept_sd": float(np.std(got)),
            "gain_over_base": float(np.mean(gain)),
            "gain_sd": float(np.std(gain)),
            "regret": float(np.mean(regret)),
            "kept": {int(c): n / draws for c, n in sorted(kept.items())},
        }
    return out


def score_run(args: argparse.Namespace, run: Path, split: dict[str, Any]) -> dict[str, Any]:
    scorer = GridScorer(args.recipe, args.meshes, args.pairs)
    conf = scorer.conf
    val_sets = render_sets(
        Path(args.meshes), [scorer.records[i] for i in split["val"]], conf["render"],
        {"easy": args.pairs, "hard": args.pairs}, Path(conf["data"]["cache_dir"]), True,
        seed_offset=VAL_SEED_OFFSET,
    )  # fmt: skip
    sets = [*val_sets, *scorer.test_sets(split["tune"])]
    card = json.loads((run / "card.json").read_text())
    cands = candidates(run)
    per_candidate, rows0 = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name, weights in cands.items():
            spec = (
                card["matcher"]["name"]
                if weights is None
                else str(checkpoint_folder(run, weights, Path(tmp) / name.replace(" ", "_")))
            )
            results = scorer.grid(spec, sets, THRESHOLD_GRID, name)
            per_candidate.append([pair_hits(results[th].pairs) for th in THRESHOLD_GRID])
            rows0 = rows0 or results[THRESHOLD_GRID[0]].pairs
            means = [round(100 * float(h.mean()), 1) for h in per_candidate[-1]]
            print(f"{name}: mean rot acc by threshold {means}", flush=True)
    objs = [r["pair_id"].split("/")[0] for r in rows0]
    groups = np.unique([f"{r['subset']}:{o}" for r, o in zip(rows0, objs)], return_inverse=True)[1]
    objects = np.unique(objs, return_inverse=True)[1]
    pair_hits = np.array(per_candidate)
    result = {
        "run": str(run),
        "candidates": list(cands),
        "grid": list(THRESHOLD_GRID),
        "objects": sorted(set(objs)),
        "pairs_per_subset": args.pairs,
        "n_pairs": len(rows0),
        "scores_all_objects": (100 * pair_hits.mean(axis=2)).round(2).tolist(),
        "configs": replay(pair_hits, groups, objects, args.configs, args.draws, args.seed),
    }
    return result


def format_result(res: dict[str, Any]) -> str:
    names = res["candidates"]
    lines = [
        f"{res['run']} ({len(res['objects'])} objects, {res['n_pairs']} pairs; "
        f"candidates {', '.join(names)})",
        "| validation set | pairs | kept model, held-out mean rot acc (mean +- sd) "
        "| gain over base (mean +- sd) | regret | kept |",
        "|---|---:|---|---|---:|---|",
    ]
    for r in res["configs"].values():
        kept = ", ".join(f"{names[int(c)]} {100 * p:.0f} %" for c, p in r["kept"].items())
        lines.append(
            f"| {r['val_objects']} objects x {r['pairs_per_subset']} + {r['pairs_per_subset']} "
            f"| {r['val_pairs']} | {r['kept_score']:.1f} +- {r['kept_sd']:.1f} "
            f"| {r['gain_over_base']:+.1f} +- {r['gain_sd']:.1f} | {r['regret']:.1f} | {kept} |"
        )
    return "\n".join(lines)


def parse_configs(text: str) -> list[tuple[int, int]]:
    """``"4x8,8x4"`` -> ``[(4, 8), (8, 4)]`` (validation objects x pairs per object and subset)."""
    out = []
    for item in text.split(","):
        v, _, k = item.partition("x")
        out.append((int(v), int(k)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", required=True, help="a sweep's results.json (its 'split')")
    ap.add_argument("--run", required=True, action="append", help="fine-tune folder(s)")
    ap.add_argument("--pairs", type=int, default=8, help="rendered per object and subset")
    ap.add_argument(
        "--configs", type=parse_configs, default=parse_configs("2x8,4x4,4x8,8x4,8x8,12x8")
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
