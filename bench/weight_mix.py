"""Does mixing a fine-tune's weights with its base's (WiSE-FT) gain more, at less risk? Measured
on a sweep's *tuning* objects, from the per-pair scores of ``bench/threshold_rule.py score``.

``threshold_rule.py score --model FOLDER@W`` scores a fine-tune's ``best`` weights mixed with its
base's (:func:`adapt.training.optim.interpolate_weights`, ``W`` on the fine-tune) at every
threshold of the grid on the tuning objects' pairs. This script compares each scored model with
its zero-shot base (``<matcher>-n0``) on the same pairs, as the pipeline would score it: the
threshold is picked by the operating-point rule (:func:`adapt.evaluation.operating_point.
lowest_within_se`, at ``--threshold-se``) on a stand-in validation set of ``V`` tuning
objects x ``K`` + ``K`` pairs, separately for the model and the base, and both are scored on
the other tuning objects; the gains are averaged over ``--draws`` draws. The SEs are those of the
paired gain at the picks made on all the tuning pairs: over pairs (as the sweep's table) and
over objects (a gain that holds for some objects only has a large one).

    .venv/bin/python bench/weight_mix.py --scores docs/results/operating_point/scores \\
        --scores docs/results/weight_mix/scores --out docs/results/weight_mix/tuning.md
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from threshold_rule import draw_standin, errs

from adapt.evaluation.operating_point import (
    DEFAULT_SE,
    THRESHOLD_GRID,
    lowest_within_se,
    rotation_hits,
)


def load_hits(path: Path) -> dict[str, Any]:
    """Per-pair hits (``G x P``, the operating-point grid) and the pairs' objects and subsets."""
    payload = json.loads(path.read_text())
    e = np.stack([errs(payload, th) for th in THRESHOLD_GRID])
    return {
        "hits": rotation_hits(e),
        "objects": np.array(payload["objects"]),
        "subsets": np.array(payload["subsets"]),
    }


def paired_se(diff: np.ndarray, objects: np.ndarray) -> tuple[float, float]:
    """SE of the mean of ``diff`` (points): over pairs, and over objects (cluster means)."""
    by_pair = float(diff.std(ddof=1) / np.sqrt(len(diff)))
    means = np.array([diff[objects == o].mean() for o in np.unique(objects)])
    by_object = float(means.std(ddof=1) / np.sqrt(len(means)))
    return by_pair, by_object


def compare(
    model: dict[str, Any],
    base: dict[str, Any],
    n_obj: int,
    k: int,
    draws: int,
    seed: int,
    n_se: float = DEFAULT_SE,
) -> dict[str, dict[str, float]]:
    """Gain of ``model`` over ``base`` per subset and over all pairs (points of mean rot
    acc@5/10/20): ``replay`` = mean over stand-in validation draws, ``all`` = at the picks on
    all pairs, with its SEs over pairs and over objects; thresholds picked by the rule at
    ``n_se`` standard errors."""
    objects, subsets = model["objects"], model["subsets"]
    if not (np.array_equal(objects, base["objects"]) and np.array_equal(subsets, base["subsets"])):
        raise SystemExit("the two score files hold different pairs; score them with one --split")
    masks = {"all": np.ones(len(objects), bool)}
    masks.update({s: subsets == s for s in np.unique(subsets)})
    rng = np.random.default_rng(seed)
    replay: dict[str, list[float]] = {s: [] for s in masks}
    for _ in range(draws):
        drawn, idx = draw_standin(rng, objects, subsets, n_obj, k)
        held = ~np.isin(objects, drawn)
        tm = lowest_within_se(model["hits"][:, idx], n_se)
        tb = lowest_within_se(base["hits"][:, idx], n_se)
        for s, m in masks.items():
            sel = held & m
            replay[s].append(100 * (model["hits"][tm, sel].mean() - base["hits"][tb, sel].mean()))
    tm, tb = lowest_within_se(model["hits"], n_se), lowest_within_se(base["hits"], n_se)
    out = {}
    for s, m in masks.items():
        diff = 100 * (model["hits"][tm, m] - base["hits"][tb, m])
        se_pair, se_obj = paired_se(diff, objects[m])
        out[s] = {
            "replay": float(np.mean(replay[s])),
            "all": float(diff.mean()),
            "se_pairs": se_pair,
            "se_objects": se_obj,
            "threshold": THRESHOLD_GRID[tm],
            "base_threshold": THRESHOLD_GRID[tb],
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--scores",
        action="append",
        required=True,
        help="a folder threshold_rule.py score wrote (repeat: one file set across folders)",
    )
    ap.add_argument("--val", default="4x8", help="stand-in validation: objects x pairs")
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threshold-se",
        type=float,
        default=DEFAULT_SE,
        help="the operating-point rule's standard errors (1: the rule of sweeps v5 / v6 and of "
        "docs/results/weight_mix.md)",
    )
    ap.add_argument("--out", help="write the table (markdown) and a JSON beside it")
    args = ap.parse_args()
    n_obj, k = (int(v) for v in args.val.split("x"))
    files = {p.stem: p for folder in args.scores for p in sorted(Path(folder).glob("*-n*.json"))}
    models = [files[m] for m in sorted(files) if re.fullmatch(r".+-n[1-9]\d*(-mix.+)?", m)]
    rows, payload = [], {}
    for p in models:
        matcher = p.stem.split("-")[0]
        base_path = files.get(f"{matcher}-n0")
        if base_path is None:
            continue
        res = compare(
            load_hits(p), load_hits(base_path), n_obj, k, args.draws, args.seed, args.threshold_se
        )
        payload[p.stem] = res
        cells = " | ".join(
            f"{r['replay']:+.1f} ({r['all']:+.1f} ± {r['se_pairs']:.1f} / {r['se_objects']:.1f})"
            for r in (res[s] for s in ("easy", "hard", "all"))
        )
        rows.append(f"| {p.stem} | {res['all']['threshold']:g} | {cells} |")
    lines = [
        f"Gain over the zero-shot base on the tuning objects (points of mean rot acc@5/10/20): "
        f"threshold picked on {n_obj} stand-in validation objects x {k}+{k} pairs, scored on "
        f"the others, mean over {args.draws} draws; in brackets the gain at the thresholds "
        f"picked on all tuning pairs ± its paired SE over pairs / over objects.",
        "",
        "| model | thr (all pairs) | Easy | Hard | all |",
        "|---|---:|---|---|---|",
        *rows,
    ]
    mixes = [p for p in models if "-mix" in p.stem]
    lines += [
        "",
        "The mix against the fine-tune it was made from (the same notation; points):",
        "",
        "| model | Easy | Hard | all |",
        "|---|---|---|---|",
    ]
    for p in mixes:
        full = files.get(p.stem.split("-mix")[0])
        if full is None:
            continue
        res = compare(
            load_hits(p), load_hits(full), n_obj, k, args.draws, args.seed, args.threshold_se
        )
        payload[f"{p.stem} vs {full.stem}"] = res
        cells = " | ".join(
            f"{r['replay']:+.1f} ({r['all']:+.1f} ± {r['se_pairs']:.1f} / {r['se_objects']:.1f})"
            for r in (res[s] for s in ("easy", "hard", "all"))
        )
        lines.append(f"| {p.stem} − {full.stem} | {cells} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(table + "\n")
        out.with_suffix(".json").write_text(json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
