"""Replay checkpoint-selection rules on fine-tunes whose kept steps were scored on tuning objects.

A fine-tune validates every ``train.val_every`` steps on a small validation set (64 pairs)
and keeps the step its rule picks (``train.best_tolerance``; never one that fails to beat step 0).
``bench/checkpoint_scores.py`` scores every kept step on test-style pairs of the *tuning* objects
(336 pairs at 8 per object and subset). This script asks, for each rule, which step it would
have kept from the validation values the run logged, and what that step scores on the tuning
pairs, as a mean gain of rot acc@5/10/20 over the base (points):

- ``strict``: the best validation value; a later equal value does not replace it.
- ``tolerance T``: the trainer's rule (``train.best_tolerance``): a later value within T of the
  best so far replaces it.
- ``last``: the final step, whatever validation says.
- ``last unless below base``: the final step if its validation value beats step 0, else the base.
- ``larger validation``: the step with the best score on half of the tuning objects (168 pairs,
  2.6x the validation set; must beat the base there), judged on the other half, and the other
  way round (two-fold cross-fitting, objects split alternately), so no pair picks its own step.
- ``oracle``: the best step on all tuning pairs; a ceiling, not a rule.

Every rule but ``larger validation`` is judged on the same 336 pairs; the cross-fitted one on
the same pairs too, each half by the other half's choice. Differences to the reference rule are
paired per pair and pooled over runs (the runs' pairs are the same pairs, so the pooled SE is
an approximation that ignores that correlation). The report also gives the noise of a
validation difference between consecutive kept steps: their paired SE on the tuning pairs,
scaled to the validation set's size (the scale of a sensible tolerance).

    .venv/bin/python bench/checkpoint_rules.py runs/checkpoint_scores_v7/*.json \\
        --out docs/results/checkpoint_selection/rules_v7.md
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from adapt.evaluation.operating_point import rotation_hits
from adapt.training.engine import replay_best
from adapt.training.metrics_log import read_rows


def pair_gain(rot_err: Sequence[float], base_err: Sequence[float]) -> np.ndarray:
    """Per-pair gain over the base (``N``, in fractions) in the mean of rot acc@5/10/20."""
    return rotation_hits(np.asarray(rot_err, float)) - rotation_hits(np.asarray(base_err, float))


def metrics_file(scores_file: Path, run: Path) -> Path:
    """The fine-tune's ``metrics.jsonl``: a copy beside the scores file
    (``<scores>.metrics.jsonl``, as docs/results keeps them) or the one in its run folder."""
    beside = scores_file.with_suffix(".metrics.jsonl")
    return beside if beside.is_file() else run / "metrics.jsonl"


def validation_log(metrics: Path) -> tuple[dict[int, float], int]:
    """``{step: val/acc_mean}`` that the fine-tune logged (step 0 is its base) and how many
    pairs it validated on."""
    rows = [r for r in read_rows(metrics) if "val/acc_mean" in r]
    if not rows:
        raise SystemExit(f"{metrics} logs no validation")
    values = {int(r["step"]): float(r["val/acc_mean"]) for r in rows}
    return values, int(round(float(rows[0]["val/n_pairs"])))


def engine_rule(values: dict[int, float], tolerance: float) -> int:
    """The step the training engine keeps (:func:`adapt.training.engine.replay_best`)."""
    return int(replay_best(sorted(values.items()), "max", tolerance)["step"])


def last_rule(values: dict[int, float], unless_below_base: bool) -> int:
    """The final step; with ``unless_below_base``, the base if the final step's validation
    value does not beat step 0."""
    last = max(values)
    return 0 if unless_below_base and not values[last] > values[0] else last


RULES: dict[str, Callable[[dict[int, float]], int]] = {
    "strict": lambda v: engine_rule(v, 0.0),
    "tolerance 2 (sweep v7)": lambda v: engine_rule(v, 2.0),
    "tolerance 3": lambda v: engine_rule(v, 3.0),
    "tolerance 4": lambda v: engine_rule(v, 4.0),
    "tolerance 5": lambda v: engine_rule(v, 5.0),
    "tolerance 6 (recipe since session 17)": lambda v: engine_rule(v, 6.0),
    "tolerance inf": lambda v: engine_rule(v, math.inf),
    "last": lambda v: last_rule(v, False),
    "last unless below base": lambda v: last_rule(v, True),
}
REFERENCE_RULE = "tolerance 2 (sweep v7)"  # the quick recipe's rule of the sweep-v7 fine-tunes


def object_halves(n_pairs: int, pairs_per_object: int) -> np.ndarray:
    """Half (0/1) of each pair: objects alternate; a scores file holds the easy pairs and then
    the hard pairs, each ``pairs_per_object`` consecutive pairs per object in the same order."""
    per_subset = n_pairs // 2
    if n_pairs % 2 or per_subset % pairs_per_object:
        raise SystemExit(f"{n_pairs} pairs do not split into 2 subsets of {pairs_per_object}")
    obj = np.arange(per_subset) // pairs_per_object
    return np.concatenate([obj % 2, obj % 2])


def choose_on(gains: dict[int, np.ndarray], mask: np.ndarray) -> int:
    """The step with the best mean gain over the pairs ``mask``; 0 (the base) unless a step
    beats it."""
    best, value = 0, 0.0
    for step in sorted(gains):
        g = float(gains[step][mask].mean())
        if step > 0 and g > value:
            best, value = step, g
    return best


def replay(scores_file: Path) -> dict:
    """Every rule's step and its per-pair tuning gains, for one scored fine-tune."""
    data = json.loads(scores_file.read_text())
    run = Path(data["run"])
    scores = data["scores"]
    base = scores["base"]["rot_err"]
    gains = {0: np.zeros(len(base))}
    for name, sc in scores.items():
        if name.startswith("step "):
            gains[int(name.split()[1])] = pair_gain(sc["rot_err"], base)
    values, n_val = validation_log(metrics_file(scores_file, run))
    missing = sorted(set(values) - set(gains))
    if missing:
        raise SystemExit(f"{scores_file}: validated steps {missing} have no tuning scores")
    chosen = {name: rule(values) for name, rule in RULES.items()}
    per_pair = {name: gains[step] for name, step in chosen.items()}
    half = object_halves(len(base), int(data["pairs_per_object"]))
    cross = np.zeros(len(base))
    cross_steps = []
    for h in (0, 1):
        step = choose_on(gains, half != h)
        cross[half == h] = gains[step][half == h]
        cross_steps.append(step)
    chosen["larger validation"] = "/".join(str(s) for s in cross_steps)
    per_pair["larger validation"] = cross
    oracle = max(gains, key=lambda s: float(gains[s].mean()))
    chosen["oracle"], per_pair["oracle"] = oracle, gains[oracle]
    steps = sorted(gains)
    # the noise of a validation difference between consecutive kept steps, at the validation
    # set's size: the paired SE on the tuning pairs, scaled by sqrt(tuning pairs / val pairs)
    step_se = [mean_se(gains[b] - gains[a])[1] * math.sqrt(len(base) / n_val)
               for a, b in zip(steps[:-1], steps[1:])]  # fmt: skip
    return {
        "name": run.name,
        "step_se_at_validation": step_se,
        "validation": values,
        "tuning": {s: 100 * float(g.mean()) for s, g in sorted(gains.items())},
        "chosen": chosen,
        "per_pair": per_pair,
    }


def mean_se(x: np.ndarray) -> tuple[float, float]:
    """Mean and standard error, in points."""
    return 100 * float(x.mean()), 100 * float(x.std(ddof=1) / np.sqrt(len(x)))


def report(runs: Sequence[dict]) -> str:
    """The markdown report: per run, then each rule against the reference rule."""
    lines = ["## Per fine-tune", ""]
    lines += ["validation acc_mean (64 pairs) and tuning gain (points over base) per kept step;"
              " the step each rule keeps", ""]  # fmt: skip
    rules = list(runs[0]["chosen"])
    lines.append("| run | step: val / tuning | " + " | ".join(rules) + " |")
    lines.append("|---|---|" + "---|" * len(rules))
    for r in runs:
        steps = "; ".join(f"{s}: {r['validation'][s]:.1f} / {r['tuning'][s]:+.1f}"
                          for s in sorted(r["validation"]))  # fmt: skip
        picks = " | ".join(f"{r['chosen'][k]} ({mean_se(r['per_pair'][k])[0]:+.1f})" for k in rules)
        lines.append(f"| {r['name']} | {steps} | {picks} |")
    se = [x for r in runs for x in r["step_se_at_validation"]]
    lines += ["", "Paired SE of the validation difference between consecutive kept steps, "
              f"estimated from the tuning pairs at the validation set's size: median "
              f"{np.median(se):.1f}, range {min(se):.1f}-{max(se):.1f} points "
              f"({len(se)} step pairs)."]  # fmt: skip
    lines += ["", f"## Each rule against {REFERENCE_RULE}: mean tuning gain over the runs", ""]
    lines.append("| rule | runs | mean gain | minus tolerance 2, pooled pairs |")
    lines.append("|---|---:|---:|---:|")
    groups = {"all": runs}
    for r in runs:
        groups.setdefault(r["name"].split("-")[0], []).append(r)
    for group, members in groups.items():
        for k in rules:
            gain = np.mean([mean_se(r["per_pair"][k])[0] for r in members])
            ref = REFERENCE_RULE
            diff = np.concatenate([r["per_pair"][k] - r["per_pair"][ref] for r in members])
            m, se = mean_se(diff)
            lines.append(f"| {group}: {k} | {len(members)} | {gain:+.1f} | {m:+.1f} ± {se:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scores", nargs="+", help="bench/checkpoint_scores.py outputs")
    ap.add_argument("--out", help="markdown file for the report (else printed)")
    args = ap.parse_args()
    runs = [replay(Path(f)) for f in sorted(args.scores)]
    text = report(runs)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
