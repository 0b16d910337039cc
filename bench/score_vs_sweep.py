"""A fine-tune outside a sweep, scored on the sweep's test pairs, beside the sweep's zero-shot row.

``bench/threshold_rule.py score --objects test --pairs 20 --model RUN`` scores a fine-tune (for
example one resumed past the recipe's steps) at every grid threshold on the sweep's test pairs.
This script takes the column of the threshold the run's card chose on its validation objects
and compares it with the sweep's own evaluation of the zero-shot base (``evals/<m>-n0.json``,
at its validated threshold) and of the sweep's fine-tune with as many instances, pair by pair
after checking that the pair ids agree: rot acc@5/10/20 per subset and the mean gain with its
paired SE.

    .venv/bin/python bench/score_vs_sweep.py --sweep runs/sweep_ycb_v5 \\
        --scores runs/steps1800_test/lightglue-n30.json --run runs/steps1800/lightglue-n30
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from threshold_rule import errs

from adapt.evaluation.evaluate import THRESHOLDS


def sweep_rows(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Pair ids, subsets and rotation errors (inf = no pose) of a sweep evaluation."""
    rows = json.loads(path.read_text())["pairs"]
    err = [np.inf if r["rot_err"] is None or r["failed"] else float(r["rot_err"]) for r in rows]
    return [r["pair_id"] for r in rows], np.array([r["subset"] for r in rows]), np.array(err)


def accuracies(err: np.ndarray) -> list[float]:
    return [float(100 * (err < t).mean()) for t in THRESHOLDS]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweep", required=True)
    ap.add_argument("--scores", required=True, help="threshold_rule.py score file (test pairs)")
    ap.add_argument("--run", required=True, help="the fine-tune folder (its card's threshold)")
    args = ap.parse_args()
    payload = json.loads(Path(args.scores).read_text())
    card = json.loads((Path(args.run) / "card.json").read_text())
    th = float(card["operating_point"]["match_threshold"])
    matcher, n = card["matcher"]["name"], len(card["instances"]["train"])
    model_err = errs(payload, th)
    ids, subsets, _ = sweep_rows(Path(args.sweep) / "evals" / f"{matcher}-n0.json")
    if payload.get("pair_ids") != ids:
        raise SystemExit(f"{args.scores} holds other test pairs than {args.sweep}'s evaluations")
    kept = card["best"]["step"]
    print(
        f"{matcher}, {n} instances, {card['steps']} steps (kept step {kept}), threshold {th:g}; "
        "points of rot acc @5/10/20, gain = mean over @5/10/20 (paired SE)"
    )
    for ref in (f"{matcher}-n0", f"{matcher}-n{n}"):
        ref_ids, _, ref_err = sweep_rows(Path(args.sweep) / "evals" / f"{ref}.json")
        assert ref_ids == ids
        for s in ("easy", "hard", "all"):
            m = np.ones(len(ids), bool) if s == "all" else subsets == s
            a = np.mean([model_err[m] < t for t in THRESHOLDS], axis=0)
            b = np.mean([ref_err[m] < t for t in THRESHOLDS], axis=0)
            d = 100 * (a - b)
            se = d.std(ddof=1) / np.sqrt(len(d))
            acc = "/".join(f"{v:.1f}" for v in accuracies(model_err[m]))
            ref_acc = "/".join(f"{v:.1f}" for v in accuracies(ref_err[m]))
            print(f"  {s:4s} {acc} vs {ref} {ref_acc}: {d.mean():+.1f} ± {se:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
