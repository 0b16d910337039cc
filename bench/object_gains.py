"""Per-object gains of a sweep's fine-tunes over their zero-shot rows: on the test objects (the
sweep's evaluations) beside the tuning objects (``bench/threshold_rule.py score`` files).

A recipe is chosen on the tuning objects and reported on the test objects; when the two object
sets disagree, this shows whether all models move together (an object-set effect: some objects
gain little whatever the model) or one model stands out. Each model is scored at its own
operating point: the test evaluations at the card's threshold, the tuning scores at the rule's
pick on all tuning pairs. Objects named ``NNN-x_...`` are members of a YCB family (cups, lego
duplo, toy airplane, wood blocks, marbles) that the training pool also holds.

    .venv/bin/python bench/object_gains.py --sweep runs/sweep_ycb_v5 \\
        --scores docs/results/operating_point/scores --out docs/results/weight_mix/objects.md
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
from score_vs_sweep import sweep_rows
from weight_mix import load_hits

from adapt.evaluation.operating_point import DEFAULT_SE, lowest_within_se, rotation_hits

FAMILY = re.compile(r"^\d{3}-[a-z]_")


def test_hits(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per test pair: mean rot acc@5/10/20 hit share (0..1) and its object."""
    ids, _, err = sweep_rows(path)
    return rotation_hits(err[None])[0], np.array([i.rsplit("/", 1)[0] for i in ids])


def tuning_hits(path: Path, n_se: float = DEFAULT_SE) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`test_hits`, at the operating-point rule's pick (``n_se`` standard errors) on
    all the tuning pairs."""
    h = load_hits(path)
    return h["hits"][lowest_within_se(h["hits"], n_se)], h["objects"]


def object_gains(model: tuple, base: tuple) -> dict[str, float]:
    """Mean gain (points) per object of ``model`` over ``base`` (same pairs, same order)."""
    (a, objects), (b, objects_b) = model, base
    if not np.array_equal(objects, objects_b):
        raise SystemExit("model and base were scored on different pairs")
    d = 100 * (a - b)
    return {o: float(d[objects == o].mean()) for o in np.unique(objects)}


def summary(per: dict[str, float]) -> str:
    v = np.array(list(per.values()))
    fam = [g for o, g in per.items() if FAMILY.match(o)]
    other = [g for o, g in per.items() if not FAMILY.match(o)]
    se = v.std(ddof=1) / np.sqrt(len(v))
    return (
        f"{v.mean():+.1f} ± {se:.1f} | {np.mean(fam):+.1f} ({len(fam)}) | "
        f"{np.mean(other):+.1f} ({len(other)}) | {int((v > 0).sum())}/{len(v)}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweep", required=True, help="a sweep folder (its evals/*.json)")
    ap.add_argument("--scores", required=True, help="threshold_rule.py score files, same models")
    ap.add_argument("--out", help="write the table (markdown)")
    ap.add_argument(
        "--threshold-se",
        type=float,
        default=DEFAULT_SE,
        help="the operating-point rule's standard errors for the tuning scores (1: the rule of "
        "sweeps v5 / v6 and of docs/results/weight_mix/objects.md)",
    )
    args = ap.parse_args()
    evals, scores = Path(args.sweep) / "evals", Path(args.scores)
    lines = [
        "Gain over the zero-shot row, points of mean rot acc@5/10/20, averaged per object: "
        "mean ± SE over objects | mean over family objects (count) | over the others | "
        "objects with a gain.",
        "",
        "| model | test: mean ± SE | family | others | gaining "
        "| tuning: mean ± SE | family | others | gaining |",
        "|---|" + "---:|" * 8,
    ]
    per_object: dict[str, list[float]] = {}
    for path in sorted(evals.glob("*-n*.json")):
        name = path.stem
        matcher, n = name.rsplit("-n", 1)
        if n == "0" or not (scores / f"{name}.json").is_file():
            continue
        test = object_gains(test_hits(path), test_hits(evals / f"{matcher}-n0.json"))
        tune = object_gains(
            tuning_hits(scores / f"{name}.json", args.threshold_se),
            tuning_hits(scores / f"{matcher}-n0.json", args.threshold_se),
        )
        lines.append(f"| {name} | {summary(test)} | {summary(tune)} |")
        for o, g in test.items():
            per_object.setdefault(o, []).append(g)
    lines += [
        "",
        "Test objects, gain averaged over the models above (points), lowest first:",
        "",
        "| object | mean gain | models gaining |",
        "|---|---:|---:|",
        *(
            f"| {o} | {np.mean(g):+.1f} | {sum(v > 0 for v in g)}/{len(g)} |"
            for o, g in sorted(per_object.items(), key=lambda item: np.mean(item[1]))
        ),
    ]
    table = "\n".join(lines)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
