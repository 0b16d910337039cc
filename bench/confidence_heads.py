"""LightGlue's early exit and pruning with stale vs retrained confidence heads (not a test).

For a fine-tuned LightGlue checkpoint (``--ckpt``) and the same checkpoint after ``adapt
confidence`` (``--calibrated``), matches every pair of a rendered dataset (``--pairs``) four
ways and reports pose accuracy, the matcher's time per pair (features excluded, computed once)
and how many keypoints get the same match as the full computation:

* ``full``: all layers, no pruning (``depth_confidence = width_confidence = -1``; the export's
  setting for stale heads, and what fine-tuning validated);
* ``stale``: early exit and pruning on (0.95 / 0.99) with the heads the bundled weights came with;
* ``trained``: early exit and pruning on with the retrained heads;
* ``trained_exit_only``: early exit only (no pruning, whose gathers cost time on a CPU).

    .venv/bin/python bench/confidence_heads.py --ckpt demo/checkpoint \
        --calibrated demo/checkpoint-conf --pairs demo/bench-pairs --out runs/confidence.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import adapt
from adapt.cli import configure_cpu_runtime
from adapt.evaluation.evaluate import THRESHOLDS, pose_outcome
from adapt.evaluation.metrics import pose_accuracy
from adapt.evaluation.pose import PoseEstimator
from adapt.pairs.rendered import _view_tensors, collate
from synth.dataset import PairDataset

#: LightGlue's own early-exit / pruning settings (kornia's and the reference's defaults).
ON = {"depth_confidence": 0.95, "width_confidence": 0.99}
OFF = {"depth_confidence": -1, "width_confidence": -1}


def run_pair(matcher: adapt.Matcher, item: dict, rec, repeats: int) -> tuple:
    """matches0 (N), the fastest of ``repeats`` matcher runs (s) and the rotation error (deg)."""
    batch = collate([item])
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        with torch.no_grad():
            pred = matcher.pipeline.matcher(batch)
        seconds.append(time.perf_counter() - start)
    m0 = pred["matches0"][0].numpy()
    valid = m0 >= 0
    k0, k1 = item["keypoints0"].numpy(), item["keypoints1"].numpy()
    pose = PoseEstimator().estimate(k0[valid], k1[m0[valid]], rec.K(0), rec.K(1))
    return m0, min(seconds), pose_outcome(pose, rec.T_1_0_matrix, int(valid.sum()))["rot_err"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--calibrated", required=True)
    ap.add_argument("--pairs", required=True, help="rendered dataset folder")
    ap.add_argument("--out", required=True)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per pair (the fastest)")
    args = ap.parse_args()
    configure_cpu_runtime()
    pairs = PairDataset(args.pairs)
    variants = {
        "full": adapt.load(args.ckpt, **OFF),
        "stale": adapt.load(args.ckpt, **ON),
        "trained": adapt.load(args.calibrated, **ON),
        "trained_exit_only": adapt.load(args.calibrated, **{**ON, "width_confidence": -1}),
    }
    features = variants["full"].pipeline.features
    results = {name: {"matches0": [], "seconds": [], "rot_err": []} for name in variants}
    for i, rec in enumerate(pairs.records):  # variants interleaved: machine load hits all alike
        item = {}
        for v in (0, 1):
            feats = features(pairs[i][f"image{v}"])
            item.update(_view_tensors(feats, v, (rec.width, rec.height)))
        for name, matcher in variants.items():
            for key, value in zip(("matches0", "seconds", "rot_err"),
                                  run_pair(matcher, item, rec, args.repeats)):  # fmt: skip
                results[name][key].append(value)
    rows = {}
    for name, r in results.items():
        same = [float(np.mean(a == b)) for a, b in zip(r["matches0"], results["full"]["matches0"])]
        rows[name] = {
            "pairs": len(pairs),
            **{f"acc@{t}": v for t, v in pose_accuracy(r["rot_err"], THRESHOLDS).items()},
            "matcher_ms_per_pair": 1000 * float(np.median(r["seconds"])),
            "same_match_as_full_%": 100 * float(np.mean(same)),
        }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    for name, row in rows.items():
        print(name, {k: round(v, 1) for k, v in row.items()})


if __name__ == "__main__":
    main()
