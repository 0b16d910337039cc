"""Two sweeps of one split, model by model: what a recipe change did to each cell.

Each model key present in both sweeps (``omniglue-n10``, ...) is compared with itself on the
test pairs the two share (``adapt.studies.compare``): the mean of rot acc@5/10/20 in each sweep
and the difference with its paired and object-clustered standard errors, per subset and over all
pairs.
Models scored under another operating point (each sweep picks its fine-tune's threshold on the
validation objects) are compared as scored: that is part of what the recipe changed.

    .venv/bin/python bench/sweep_versions.py docs/results/ycb_sweep docs/results/ycb_sweep_v6 \\
        --names v5 v6 --out runs/versus_v5.md
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from adapt.studies.compare import CompareError, EvalRun, compare_runs, load_runs
from adapt.studies.report import label


def _cell(key: str) -> tuple[str, str]:
    matcher, _, n = key.rpartition("-n")
    return label(matcher), n


def versus(old: list[EvalRun], new: list[EvalRun], names: tuple[str, str]) -> list[str]:
    """Markdown rows ``| model | #train | subset | old | new | new - old (SEs) |``, one per
    model key in both sweeps and subset."""
    by_key = {r.name: r for r in old}
    lines = []
    for run in new:
        if run.name not in by_key:
            continue
        a, b = replace(by_key[run.name], name=names[0]), replace(run, name=names[1])
        result = compare_runs([a, b], common=True, allow=["operating_point"])
        rows = {(r["run"], r["subset"]): r for r in result["rows"]}
        model, n = _cell(run.name)
        for subset in ("hard", "easy", "all"):
            ra, rb = rows.get((names[0], subset)), rows.get((names[1], subset))
            if ra is None or rb is None:
                continue
            se = "n/a" if rb["mean_se"] is None else f"{rb['mean_se']:.1f}"
            ose = "n/a" if rb["object_se"] is None else f"{rb['object_se']:.1f}"
            lines.append(
                f"| {model} | {n} | {subset} | {np.mean(ra['acc']):.1f} | "
                f"{np.mean(rb['acc']):.1f} | {rb['mean_gain']:+.1f} ({se}, {ose}) |"
            )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", help="sweep folder (or its results.json): the earlier recipe")
    ap.add_argument("new", help="sweep folder (or its results.json): the later recipe")
    ap.add_argument("--names", nargs=2, default=("old", "new"), help="column names")
    ap.add_argument("--out", help="also write the table here (Markdown)")
    args = ap.parse_args()
    names = tuple(args.names)
    try:
        rows = versus(load_runs(args.old), load_runs(args.new), names)
    except CompareError as e:
        raise SystemExit(f"sweep_versions: {e}") from None
    if not rows:
        raise SystemExit("the two sweeps share no model key")
    text = "\n".join(
        [
            f"Mean of rot acc@5/10/20 (%) of each model in both sweeps, on the pairs they share; "
            f"{names[1]} - {names[0]} in points (paired SE, object-clustered SE).",
            "",
            f"| Model | #train | subset | {names[0]} | {names[1]} | "
            f"{names[1]} - {names[0]} (pair SE, object SE) |",
            "|---|---:|---|---:|---:|---|",
            *rows,
        ]
    )
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
