"""A sweep's fine-tune trained again with a few recipe overrides, scored beside the original on
the sweep's tuning objects (not a test; one fine-tune plus two scorings, ~50 min on one core).

For a hypothesis about one recipe value. The variant starts from the original's card recipe
with only the overrides changed: same base, training and validation objects, steps and seed,
so the two runs differ by the overrides alone. Both are scored on the split's *tuning* objects
(never its test or validation objects) at ``--pairs`` test-style pairs per object and subset:

- at each model's own card threshold (chosen on its validation objects, what ``adapt eval``
  uses), and at one common threshold (``--common``), so that a change in the scores' scale
  cannot hide behind the threshold;
- per subset: rotation acc@5/10/20 and the variant's paired change ± SE; pooled match precision
  against the depth labels, correct matches per pair and its paired change ± SE.

Finished fine-tunes and scorings are reused, so an interrupted run continues where it stopped.
Where the sweep's run folder is gone (a new checkout), ``--original MATCHER:N`` trains that
fine-tune again from the config in the sweep's ``results.json``, into ``OUT/original``: the same
recipe, objects, pairs and seed, but not always the same weights, since float rounding differs
between machines and grows over training (a retrain of v8's OmniGlue 10 validated
43.2 / 38.5 / 39.6 at steps 200 / 400 / 600, v8's run 44.3 / 39.1 / 46.9), so the variant is
compared with the retrained original, trained here too. ``--only original`` / ``--only
variant`` train one of the two and stop, so that both can train side by side on two cores:

    A=".venv/bin/python bench/finetune_variant.py --meshes ../shared/meshes/ycb \\
        --original omniglue:10 --split docs/results/ycb_sweep_v10/results.json.gz \\
        --out runs/variant_focus data.focus.factor=3 data.focus.subsets=[easy]"
    $A --only original & $A --only variant & wait; $A

    .venv/bin/python bench/finetune_variant.py --meshes ../shared/meshes/ycb \\
        --run runs/sweep_ycb_v8/runs/omniglue-n10-9cfe6012 \\
        --split runs/sweep_ycb_v8/results.json --out runs/variant_nll025 \\
        matcher.loss.nll_balancing=0.25

``--base DIR`` starts the variant from another checkpoint folder (a candidate base, e.g. one
validated step of a longer pretraining exported as a base would ship, ``adapt pretrain ...
--resume --export DIR --which step:N``) with the original's recipe, so the two differ by their
base alone; overrides may be added to it:

    .venv/bin/python bench/finetune_variant.py --meshes ../shared/meshes/ycb \\
        --run runs/variant_focus/original --split docs/results/ycb_sweep_v10/results.json \\
        --base runs/stage3_more_candidates/step600 --out runs/variant_base_more
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gains_by_zero_shot import gains_by_zero_shot, pooled_precision, table_lines  # noqa: E402

from adapt.evaluation.evaluate import THRESHOLDS  # noqa: E402
from adapt.evaluation.metrics import paired_difference  # noqa: E402
from adapt.jobs.recipe import recipe_checks, recipe_schema  # noqa: E402
from adapt.studies.report import paired_gain  # noqa: E402
from synth.config import check_values, deep_update, merge, parse_overrides  # noqa: E402
from synth.dataset import json_file, read_json  # noqa: E402

#: per-pair fields kept from a scoring (enough for every number this script prints)
ROW_FIELDS = ("mesh_id", "pair_id", "subset", "rot_err", "n_matches", "n_predicted", "n_correct")


def variant_conf(card: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """The original run's recipe (its card's ``recipe``) with ``overrides`` (``key=value``),
    checked as every recipe is (an unknown key or a bad value fails here, before training)."""
    conf = deep_update(copy.deepcopy(card["recipe"]), parse_overrides(overrides))
    return check_values(merge(recipe_schema(), conf), recipe_checks())


def train_variant(
    meshes: str, conf: dict[str, Any], folder: Path, progress: bool, base: Path | None = None
) -> None:
    """Fine-tune ``conf`` into ``folder`` from ``base`` (a checkpoint folder; None: the
    matcher's shipped base), resuming a partial run; a finished one is kept."""
    from adapt.jobs.finetune import FinetuneJob
    from adapt.studies.sweep import run_state

    state = run_state(folder, conf, base)
    if state == "finished":
        print(f"reusing the finished fine-tune {folder}", flush=True)
        return
    print(f"fine-tuning into {folder}" + (" (resuming)" if state == "partial" else ""), flush=True)
    job = FinetuneJob(meshes, conf, folder, base=base, resume=state == "partial", progress=progress)
    job.prepare()
    job.fit()


def sweep_finetune_conf(meshes: str, results: dict[str, Any], spec: str) -> dict[str, Any]:
    """The config a sweep gave its fine-tune ``spec`` (``MATCHER:N``), built again from the
    sweep's ``results.json`` (its config; the split it records must come out the same)."""
    from adapt.studies.sweep import plan_sweep

    matcher, _, n = spec.partition(":")
    if not n.isdigit() or int(n) == 0:
        raise SystemExit(f"--original {spec!r}: expected MATCHER:N with N > 0, e.g. omniglue:10")
    plan = plan_sweep(Path(meshes), results["config"])
    recorded = results["split"]
    again = plan.split.to_json(plan.instances)
    if any(again[k] != recorded.get(k) for k in ("test", "val", "tune", "train_pool")):
        raise SystemExit("the sweep's split does not come out the same from its config here")
    if (matcher, int(n)) not in plan.ft_confs:
        raise SystemExit(f"the sweep has no fine-tune {spec}: {sorted(plan.ft_confs)}")
    return plan.ft_confs[(matcher, int(n))]


def run_base_of(card: dict[str, Any]) -> Path | None:
    """The base checkpoint a fine-tune's card started from where it is not its matcher's shipped
    base (None: the shipped base or LightGlue's bundled weights)."""
    from adapt.training.checkpoint_folder import BASE_DIR

    entry = card.get("base") or {}
    if entry.get("kind") != "checkpoint" or not entry.get("path"):
        return None
    path = Path(entry["path"])
    return None if path.resolve().is_relative_to(BASE_DIR.resolve()) else path


def card_threshold(folder: Path) -> float:
    """The match threshold a checkpoint folder's card chose on its validation objects."""
    card = json.loads((folder / "card.json").read_text())
    point = card.get("operating_point") or {}
    if "match_threshold" not in point:
        raise SystemExit(f"{folder}/card.json has no chosen operating point; finish the run")
    return float(point["match_threshold"])


def scored_rows(scorer: Any, sets: list, folder: Path, grid: list[float], path: Path) -> dict:
    """``{str(threshold): rows}`` of the checkpoint ``folder`` on ``sets``, cached in ``path``."""
    if path.is_file():
        cached = json.loads(path.read_text())
        fields = set(next(iter(cached["rows"].values()), [{}])[0])
        scored = all(str(t) in cached["rows"] for t in grid)
        if cached["model"] == str(folder) and scored and fields >= set(ROW_FIELDS):
            return cached["rows"]
    results = scorer.grid(str(folder), sets, grid, folder.name)
    rows = {
        str(t): [{k: r[k] for k in ROW_FIELDS} for r in res.pairs] for t, res in results.items()
    }
    path.write_text(json.dumps({"model": str(folder), "rows": rows}))
    return rows


def match_summary(ref: list[dict], rows: list[dict]) -> dict[str, float]:
    """Pooled precision (%) of both row sets, as the report pools it (correct matches over the
    matches whose keypoints have a depth label), correct matches per pair and the paired change
    of the latter (± SE) on the pairs both have."""
    key = {(r["subset"], r["pair_id"]): r for r in ref}
    both = [
        (key[(r["subset"], r["pair_id"])], r) for r in rows if (r["subset"], r["pair_id"]) in key
    ]

    d = paired_difference([a["n_correct"] for a, _ in both], [b["n_correct"] for _, b in both])
    return {
        "precision_ref": pooled_precision([a for a, _ in both]),
        "precision": pooled_precision([b for _, b in both]),
        "correct_ref": float(np.mean([a["n_correct"] for a, _ in both])),
        "correct": float(np.mean([b["n_correct"] for _, b in both])),
        "correct_change": d["mean"],
        "correct_se": d["se"],
    }


def _change(mean: float, se: float | None) -> str:
    """``+1.2 ± 0.3``; ``+1.2 ± n/a`` where one pair gives no SE."""
    spread = "n/a" if se is None or not math.isfinite(se) else f"{se:.1f}"
    return f"{mean:+.1f} ± {spread}"


def comparison_lines(ref: list[dict], rows: list[dict], names: tuple[str, str]) -> list[str]:
    """A markdown table: per subset, acc@5/10/20 (reference -> variant, change ± SE) and the
    match numbers of :func:`match_summary`."""
    lines = [
        f"| subset | pairs | acc@{THRESHOLDS[0]:g}/{THRESHOLDS[1]:g}/{THRESHOLDS[2]:g}, "
        f"{names[0]} | {names[1]} | change ± SE @{THRESHOLDS[0]:g} / @{THRESHOLDS[1]:g} / "
        f"@{THRESHOLDS[2]:g} | precision | correct / pair (change ± SE) |",
        "|---|---:|---|---|---|---|---|",
    ]
    for subset in sorted({r["subset"] for r in ref}) + ["all"]:
        a = [r for r in ref if subset in ("all", r["subset"])]
        b = [r for r in rows if subset in ("all", r["subset"])]
        gains = [paired_gain(a, b, t) for t in THRESHOLDS]
        m = match_summary(a, b)
        lines.append(
            f"| {subset} | {gains[0]['n']} | "
            + " / ".join(f"{g['acc_ref']:.1f}" for g in gains)
            + " | "
            + " / ".join(f"{g['acc']:.1f}" for g in gains)
            + " | "
            + " / ".join(_change(g["gain"], g["se"]) for g in gains)
            + f" | {m['precision_ref']:.1f} → {m['precision']:.1f} % | "
            f"{m['correct_ref']:.1f} → {m['correct']:.1f} "
            f"({_change(m['correct_change'], m['correct_se'])}) |"
        )
    return lines


def by_original_lines(ref: list[dict], rows: list[dict]) -> list[str]:
    """Per subset, the pairs grouped by the original's rotation error
    (:func:`gains_by_zero_shot.gains_by_zero_shot`): correct matches, their change, precision
    and acc@5, original -> variant."""
    subsets = sorted({r["subset"] for r in ref})
    groups = {
        f"variant, {s}": gains_by_zero_shot(
            [r for r in ref if r["subset"] == s], [r for r in rows if r["subset"] == s]
        )
        for s in subsets
    }
    return table_lines(groups, "original")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True)
    origin = ap.add_mutually_exclusive_group(required=True)
    origin.add_argument("--run", help="the original fine-tune folder (its card.json)")
    origin.add_argument(
        "--original",
        metavar="MATCHER:N",
        help="train the sweep's fine-tune of MATCHER at N instances again into OUT/original, "
        "from the --split results.json's config (when its run folder is gone)",
    )
    ap.add_argument("--split", required=True, help="the sweep's results.json (its 'split')")
    ap.add_argument("--out", required=True)
    ap.add_argument("--recipe", default="quick", help="the recipe whose test renders score both")
    ap.add_argument("--pairs", type=int, default=16, help="per tuning object and subset")
    ap.add_argument("--common", type=float, default=0.2, help="the common match threshold")
    ap.add_argument("--progress", action="store_true", help="training progress bar")
    ap.add_argument(
        "--only",
        choices=("original", "variant"),
        help="train only this run and stop (with --original, to train both side by side; "
        "a later call without --only reuses them)",
    )
    ap.add_argument(
        "--base",
        help="checkpoint folder the variant starts from instead of the original's base "
        "(a candidate base; the original keeps the shipped one)",
    )
    ap.add_argument("overrides", nargs="*", help="key=value: what the variant changes")
    args = ap.parse_args()
    if not args.overrides and not args.base:
        ap.error("give the variant's overrides (key=value), a --base, or both")
    base = Path(args.base) if args.base else None
    if base is not None and not (base / "card.json").is_file():
        raise SystemExit(f"--base {base}: not a checkpoint folder (it has no card.json)")
    changes = [*([f"base={base}"] if base else []), *args.overrides]

    from checkpoint_scores import GridScorer

    from adapt.studies.sweep import given_base

    out = Path(args.out)
    for given, path in (("--split", args.split), ("--run", args.run and f"{args.run}/card.json")):
        if path and json_file(path) is None:
            raise SystemExit(f"{given}: {path} is not a file (a sweep's results.json / a run)")
    results = read_json(args.split)
    split = results["split"]
    tuning = split.get("tune") or []
    if not tuning:
        raise SystemExit(f"{args.split} records no tuning objects")
    out.mkdir(parents=True, exist_ok=True)
    if args.original:
        run = out / "original"
        original = sweep_finetune_conf(args.meshes, results, args.original)
        # the base the sweep gave this matcher (sweep.bases), else the shipped one
        run_base = given_base(results["config"], original["matcher"]["name"])
        if args.only != "variant":
            train_variant(args.meshes, original, run, args.progress, run_base)
        conf = variant_conf({"recipe": original}, args.overrides)
    else:
        if args.only == "original":
            raise SystemExit("--only original needs --original (with --run it is trained)")
        run = Path(args.run)
        card = json.loads((run / "card.json").read_text())
        conf = variant_conf(card, args.overrides)
        run_base = run_base_of(card)
    base = base or run_base  # without --base the variant starts where the original did
    used = set(conf["data"]["train_ids"] or []) | set(conf["data"]["val_ids"] or [])
    if used & set(tuning) or set(tuning) & set(split["test"]):
        raise SystemExit("the tuning objects overlap the training, validation or test objects")
    (out / "overrides.json").write_text(
        json.dumps({"run": str(run), "overrides": args.overrides, "base": args.base})
    )
    variant = out / "finetune"
    if args.only != "original":
        train_variant(args.meshes, conf, variant, args.progress, base)
    if args.only:
        return 0

    scorer = GridScorer(args.recipe, args.meshes, args.pairs)
    sets = scorer.test_sets(tuning)
    own = {"original": card_threshold(run), "variant": card_threshold(variant)}
    grid = sorted({own["original"], own["variant"], args.common})
    rows = {
        "original": scored_rows(scorer, sets, run, grid, out / "scores_original.json"),
        "variant": scored_rows(scorer, sets, variant, grid, out / "scores_variant.json"),
    }
    names = ("original", "variant")
    text = [
        f"# {run} and its variant {' '.join(changes)}",
        "",
        f"Scored on {len(tuning)} tuning objects x {args.pairs} pairs per subset "
        f"({args.recipe} recipe test renders). Changes are variant minus original, paired.",
        "",
        f"## Each at its own card threshold (original {own['original']:g}, "
        f"variant {own['variant']:g})",
        "",
        *comparison_lines(
            rows["original"][str(own["original"])], rows["variant"][str(own["variant"])], names
        ),
        "",
        "## By the original's rotation error, each at its own card threshold",
        "",
        "Where the variant changes the matches: each subset's pairs grouped by the original's",
        "pose (already right, close, or wrong by 20 deg or more / no pose).",
        "",
        *by_original_lines(
            rows["original"][str(own["original"])], rows["variant"][str(own["variant"])]
        ),
        "",
        f"## Both at {args.common:g}",
        "",
        *comparison_lines(
            rows["original"][str(args.common)], rows["variant"][str(args.common)], names
        ),
        "",
    ]
    (out / "compare.md").write_text("\n".join(text))
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
