"""One sweep's gains on two disjoint parts of its test pairs: a replication of every cell.

A sweep grown from ``K`` to more test pairs per object and subset (``--pairs-per-object``;
pair ``k`` of an object is the same whatever the count) holds the pairs the smaller sweep
reported (index < K) and pairs no earlier choice has seen (index >= K). Each fine-tuned
model's gain in the mean of rot acc@5/10/20 over its zero-shot row is given on both parts and
on all pairs (points +- paired SE, object-clustered SE in brackets; bold at 2 paired SE).

    .venv/bin/python bench/sweep_halves.py runs/sweep_ycb_v9 --first 20 \\
        --out docs/results/ycb_sweep_v10/halves.md
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from adapt.evaluation.metrics import clustered_difference, paired_difference
from adapt.studies.report import (
    check_protocols,
    label,
    label_subset,
    load_results,
    mean_success_by_pair,
    object_of,
)


def pair_index(key: str) -> int:
    """The per-object index of a pair key ``subset:<mesh_id>/<index>``."""
    return int(key.rsplit("/", 1)[1])


def gain_cell(a: dict[str, float], b: dict[str, float], keep: Callable[[str], bool]) -> str:
    """``+G +- SE (object SE)`` of ``b - a`` (per-pair outcomes of
    :func:`adapt.studies.report.mean_success_by_pair`) on the pair keys both have and ``keep``
    accepts."""
    keys = sorted(k for k in b if k in a and keep(k))
    if not keys:
        return "n/a"
    za, tb = [100 * a[k] for k in keys], [100 * b[k] for k in keys]
    p = paired_difference(za, tb)
    c = clustered_difference(za, tb, [object_of(k) for k in keys])
    text = f"{p['mean']:+.1f} +- {p['se']:.1f} ({c['se']:.1f})"
    return f"**{text}**" if p["mean"] > 2 * p["se"] else text


def halves_table(results: dict[str, Any], first: int) -> list[str]:
    """Markdown rows ``| model | #train | subset | pairs < first | pairs >= first | all |``.

    Raises:
        ProtocolMismatch: as the sweep's report does, for rows scored differently.
    """
    check_protocols(results)
    models = results["models"]
    zero = {
        m["matcher"]: mean_success_by_pair(m["pairs"]) for m in models if m["kind"] == "zero-shot"
    }
    lines = [
        f"| model | #train | subset | pairs 0-{first - 1} | pairs {first}+ | all |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for m in models:
        if m["kind"] != "fine-tuned" or m["matcher"] not in zero:
            continue
        z, t = zero[m["matcher"]], mean_success_by_pair(m["pairs"])
        for subset in ("hard", "easy", "all"):

            def of(k: str, subset: str = subset) -> bool:
                return subset == "all" or k.startswith(f"{subset}:")

            cells = [
                gain_cell(z, t, lambda k, of=of: of(k) and pair_index(k) < first),
                gain_cell(z, t, lambda k, of=of: of(k) and pair_index(k) >= first),
                gain_cell(z, t, of),
            ]
            lines.append(
                f"| {label(m['matcher'])} | {m['instances']} | {label_subset(subset)} | "
                + " | ".join(cells)
                + " |"
            )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", help="sweep folder (or its results.json)")
    ap.add_argument("--first", type=int, required=True, help="pairs per object of the first part")
    ap.add_argument("--out", help="also write the table here (Markdown)")
    args = ap.parse_args()
    if args.first < 1:
        ap.error(f"--first must be at least 1, got {args.first}")
    try:
        results = load_results(args.sweep)
        text = "\n".join(halves_table(results, args.first)) + "\n"
    except (FileNotFoundError, ValueError) as e:  # ProtocolMismatch is a ValueError
        print(f"sweep_halves: {e}", file=sys.stderr)
        return 2
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
