"""Pose success against match precision at a fixed count of correct matches (not a test).

For one sweep model's Easy (or Hard) test pairs: rot acc@5 by quartile of per-pair match
precision and of per-pair correct matches, and, among the pairs with at least the median count
of correct matches, acc@5 below and above the median precision. This is how ycb_sweep.md's
"matches behind the poses" reading was measured (sweep v9):

    .venv/bin/python bench/pose_by_precision.py runs/sweep_ycb_v9 omniglue-n0 lightglue-n30
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from adapt.studies.report import load_results


def pose_by_precision(pairs: list[dict], th: float = 5.0) -> dict[str, list[float]]:
    """acc@``th`` (%) by quartile of precision and of correct matches, and by precision half
    among the pairs with at least the median number of correct matches."""
    prec = np.array([p["n_correct"] / max(p["n_predicted"], 1) for p in pairs])
    correct = np.array([p["n_correct"] for p in pairs])
    ok = np.array([p["rot_err"] is not None and p["rot_err"] < th for p in pairs])

    def by_quartile(v: np.ndarray) -> list[float]:
        q = np.digitize(v, np.quantile(v, [0.25, 0.5, 0.75]))
        return [100 * float(ok[q == i].mean()) for i in range(4)]

    many = correct >= np.median(correct)
    low = prec < np.median(prec)
    return {
        "by_precision_quartile": by_quartile(prec),
        "by_correct_quartile": by_quartile(correct),
        "many_correct_low_high_precision": [
            100 * float(ok[many & low].mean()),
            100 * float(ok[many & ~low].mean()),
        ],
    }


def sweep_models(sweep: str, keys: list[str], prog: str) -> dict[str, dict] | None:
    """A sweep's models by key; None (after a message on stderr) when the sweep cannot be read
    or lacks one of ``keys``."""
    try:
        results = load_results(sweep)
    except (FileNotFoundError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    models = {m["key"]: m for m in results["models"]}
    unknown = [k for k in keys if k not in models]
    if unknown:
        print(f"{prog}: no model {unknown}; known: {', '.join(models)}", file=sys.stderr)
        return None
    return models


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", help="sweep folder (or its results.json)")
    ap.add_argument("models", nargs="+", help="model keys, e.g. omniglue-n0")
    ap.add_argument("--subset", default="easy")
    args = ap.parse_args()
    models = sweep_models(args.sweep, args.models, "pose_by_precision")
    if models is None:
        return 2
    for key in args.models:
        rows = [p for p in models[key]["pairs"] if p["subset"] == args.subset]
        out = pose_by_precision(rows)
        print(key, {k: [round(v) for v in vals] for k, vals in out.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
