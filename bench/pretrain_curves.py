"""Validation curves of pretraining runs: one panel per metric, one line per run (and stage).

Reads the ``metrics.jsonl`` of each run folder (``adapt pretrain --out``); a run started with
``--base`` continues the step axis of the stage before it when given in order with ``+``::

    .venv/bin/python bench/pretrain_curves.py \\
        OG=runs/pretrain/omniglue-base-sh+runs/pretrain/omniglue-base-scenes \\
        SG=runs/pretrain/superglue-base-sh+runs/pretrain/superglue-base-scenes \\
        --out docs/results/pretrain_bases/curves.png

Metrics: validation match precision, recall and F1 (%), and the training loss (mean of each
logging interval). Stage boundaries are drawn as dotted lines.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_rows(folder: Path) -> list[dict]:
    path = folder / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"{folder}: no metrics.jsonl (not an `adapt pretrain --out` folder)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="NAME=RUN[+NEXT_STAGE...]")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("val/precision", "val precision %"), ("val/recall", "val recall %"),
              ("val/f1", "val F1 %"), ("loss", "train loss")]  # fmt: skip
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for spec in args.runs:
        name, _, chain = spec.partition("=")
        offset, boundaries = 0, []
        xs: dict[str, list[float]] = {k: [] for k, _ in panels}
        ys: dict[str, list[float]] = {k: [] for k, _ in panels}
        for stage in chain.split("+"):
            rows = read_rows(Path(stage))
            for r in rows:
                for key, _ in panels:
                    if r.get(key) is not None:
                        scale = 100.0 if key.startswith("val/") else 1.0
                        xs[key].append(offset + r["step"])
                        ys[key].append(scale * r[key])
            offset += max((r["step"] for r in rows), default=0)
            boundaries.append(offset)
        for ax, (key, label) in zip(axes, panels):
            (line,) = ax.plot(xs[key], ys[key], marker="o" if key != "loss" else None, ms=3,
                              label=name)  # fmt: skip
            for b in boundaries[:-1]:
                ax.axvline(b, color=line.get_color(), ls=":", lw=1)
            ax.set_title(label)
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
