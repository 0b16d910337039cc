"""Pool several ``bench/finetune_variant.py`` comparisons of one recipe change, one per training
seed, so that the change is measured over training runs, not on one draw of them.

One fine-tune is one draw: another ``train.seed`` (data order) moves its tuning-object scores by
points. Each folder given here is a finetune_variant ``--out`` of the same change at another seed
(its original and its variant trained with that seed). Per pair of the tuning objects, each
model's success at each model's own card threshold is averaged over the folders, and the change
is the paired mean of variant minus original, ± SE over the pairs, with each folder's own change
beside it. The spread of those per-folder changes shows what one run alone could have shown.

    .venv/bin/python bench/variant_replicates.py runs/variant_focus runs/variant_focus_seed1 \\
        --out docs/results/focus/replicates.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from finetune_variant import card_threshold  # noqa: E402

from adapt.evaluation.evaluate import THRESHOLDS  # noqa: E402
from adapt.evaluation.metrics import paired_difference  # noqa: E402
from adapt.studies.report import success_by_pair  # noqa: E402


def own_rows(folder: Path) -> dict[str, list[dict[str, Any]]]:
    """``{"original": rows, "variant": rows}`` of a finetune_variant folder, each model's rows
    at its own card threshold."""
    needed = [folder / n for n in ("overrides.json", "scores_original.json", "scores_variant.json")]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise SystemExit(
            f"{folder} is not a finished finetune_variant --out folder (missing "
            f"{', '.join(missing)}); run bench/finetune_variant.py into it first"
        )
    run = Path(json.loads((folder / "overrides.json").read_text())["run"])
    out = {}
    for name, model in (("original", run), ("variant", folder / "finetune")):
        scores = json.loads((folder / f"scores_{name}.json").read_text())["rows"]
        th = str(card_threshold(model))
        if th not in scores:
            raise SystemExit(f"{folder}/scores_{name}.json has no rows at its threshold {th}")
        out[name] = scores[th]
    return out


def pooled_change(
    replicates: list[dict[str, list[dict[str, Any]]]], th: float, subset: str | None = None
) -> dict[str, Any]:
    """Variant minus original at ``th`` deg (points), pooled over ``replicates``.

    Args:
        replicates: per training seed, ``{"original": rows, "variant": rows}``.
        th: rotation threshold (deg).
        subset: only the pairs of this subset (None: all).

    Returns:
        ``mean`` and ``se`` (points) of the per-pair change averaged over the replicates, on the
        ``n`` pairs every model has; ``each``: every replicate's own mean change (points).
    """

    def hits(rows: list[dict[str, Any]]) -> dict[str, float]:
        return success_by_pair([r for r in rows if subset in (None, r["subset"])], th)

    per = [(hits(r["original"]), hits(r["variant"])) for r in replicates]
    keys = sorted(set.intersection(*(set(a) & set(b) for a, b in per)))
    if not keys:
        return {"n": 0, "mean": float("nan"), "se": float("nan"), "each": []}
    a = [sum(o[k] for o, _ in per) / len(per) for k in keys]
    b = [sum(v[k] for _, v in per) / len(per) for k in keys]
    d = paired_difference(a, b)
    each = [100 * paired_difference([o[k] for k in keys], [v[k] for k in keys])["mean"]
            for o, v in per]  # fmt: skip
    return {"n": len(keys), "mean": 100 * d["mean"], "se": 100 * d["se"], "each": each}


def table(replicates: list[dict[str, list[dict[str, Any]]]], names: list[str]) -> list[str]:
    lines = [
        "| subset | pairs | threshold | pooled change ± SE | " + " | ".join(names) + " |",
        "|---|---:|---:|---|" + "---:|" * len(names),
    ]
    for subset in ("easy", "hard", None):
        for th in THRESHOLDS:
            c = pooled_change(replicates, th, subset)
            lines.append(
                f"| {subset or 'all'} | {c['n']} | @{th:g} | {c['mean']:+.1f} ± {c['se']:.1f} | "
                + " | ".join(f"{e:+.1f}" for e in c["each"])
                + " |"
            )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", help="finetune_variant --out folders, one per seed")
    ap.add_argument("--out", help="also write the table here (markdown)")
    args = ap.parse_args()
    folders = [Path(f) for f in args.folders]
    replicates = [own_rows(f) for f in folders]
    text = "\n".join(table(replicates, [f.name for f in folders])) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
