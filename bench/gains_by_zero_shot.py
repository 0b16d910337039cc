"""Where a fine-tune changes the matches and the poses, by each pair's zero-shot pose (not a
test; reads a sweep's results.json, seconds).

A fine-tune's mean gain mixes pairs it cannot improve (the zero-shot pose is already within
5 deg) with the pairs it could. This splits one subset's test pairs by the zero-shot rotation
error (below 5 deg, 5-20 deg, 20 deg or more / no pose) and gives, per group and fine-tune:
zero-shot correct matches per pair, their paired change ± SE, the pooled match precision
(correct over labelled matches, as the report pools it) and acc@5, zero-shot -> fine-tuned.
How ycb_sweep.md's reading of the Easy matches was measured:

    .venv/bin/python bench/gains_by_zero_shot.py docs/results/ycb_sweep_v9 \\
        omniglue-n30 superglue-n30 lightglue-n30 --subset easy
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from pose_by_precision import sweep_models

from adapt.evaluation.metrics import paired_difference

#: zero-shot rotation error groups, deg: [low, high)
GROUPS = ((0.0, 5.0), (5.0, 20.0), (20.0, math.inf))


def _err(p: dict) -> float:
    return math.inf if p["rot_err"] is None else float(p["rot_err"])


def pooled_precision(rows: list[dict]) -> float:
    """Correct over depth-labelled matches (%) pooled over ``rows``, as the report pools it."""
    labelled = sum(p["n_predicted"] for p in rows)
    return 100.0 * sum(p["n_correct"] for p in rows) / labelled if labelled else math.nan


def gains_by_zero_shot(zero: list[dict], tuned: list[dict], th: float = 5.0) -> list[dict]:
    """One dict per group of :data:`GROUPS` that has pairs: ``group`` (its bounds), ``n``,
    ``correct0`` (zero-shot correct matches per pair), ``change`` and ``se`` (paired change in
    correct matches per pair), ``precision0`` / ``precision1`` (%), ``acc0`` / ``acc1`` (acc@``th``,
    %). Pairs are matched on ``(subset, pair_id)``; a pair either model lacks is left out."""
    by_key = {(p["subset"], p["pair_id"]): p for p in tuned}
    both = [(p, by_key[k]) for p in zero if (k := (p["subset"], p["pair_id"])) in by_key]
    out = []
    for low, high in GROUPS:
        g = [(a, b) for a, b in both if low <= _err(a) and (_err(a) < high or high == math.inf)]
        if not g:
            continue
        a, b = [x for x, _ in g], [y for _, y in g]
        d = paired_difference([p["n_correct"] for p in a], [p["n_correct"] for p in b])
        out.append({
            "group": (low, high),
            "n": len(g),
            "correct0": float(np.mean([p["n_correct"] for p in a])),
            "change": d["mean"],
            "se": d["se"],
            "precision0": pooled_precision(a),
            "precision1": pooled_precision(b),
            "acc0": 100.0 * float(np.mean([_err(p) < th for p in a])),
            "acc1": 100.0 * float(np.mean([_err(p) < th for p in b])),
        })  # fmt: skip
    return out


def group_label(group: tuple[float, float]) -> str:
    low, high = group
    return f"< {high:g} deg" if low == 0 else (f">= {low:g} deg or none" if math.isinf(high)
                                              else f"{low:g}-{high:g} deg")  # fmt: skip


def table_lines(rows_by_model: dict[str, list[dict]], reference: str = "zero-shot") -> list[str]:
    """A markdown table of :func:`gains_by_zero_shot` rows per model; ``reference`` names the
    model whose rotation error groups the pairs."""
    lines = [
        f"| fine-tune | {reference} rot err | pairs | {reference} correct / pair | change ± SE | "
        "precision | acc@5 |",
        "|---|---|---:|---:|---|---|---|",
    ]
    for key, rows in rows_by_model.items():
        for r in rows:
            se = "n/a" if not math.isfinite(r["se"]) else f"{r['se']:.1f}"
            lines.append(
                f"| {key} | {group_label(r['group'])} | {r['n']} | {r['correct0']:.1f} | "
                f"{r['change']:+.1f} ± {se} | {r['precision0']:.1f} → {r['precision1']:.1f} % | "
                f"{r['acc0']:.1f} → {r['acc1']:.1f} |"
            )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", help="sweep folder (or its results.json)")
    ap.add_argument("models", nargs="+", help="fine-tuned model keys, e.g. omniglue-n30")
    ap.add_argument("--subset", default="easy")
    args = ap.parse_args()
    zero_keys = [f"{key.rsplit('-n', 1)[0]}-n0" for key in args.models]
    models = sweep_models(args.sweep, [*args.models, *zero_keys], "gains_by_zero_shot")
    if models is None:
        return 2
    table = {}
    for key, zero_key in zip(args.models, zero_keys):
        zero, tuned = ([p for p in models[k]["pairs"] if p["subset"] == args.subset]
                       for k in (zero_key, key))  # fmt: skip
        table[key] = gains_by_zero_shot(zero, tuned)
    print("\n".join(table_lines(table)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
