"""Pretraining throughput of OmniGlue and SuperGlue on this machine, per model size.

One training step is what :class:`adapt.training.Trainer` does in pretraining: forward in
``train()`` mode, the NLL loss, backward, gradient clipping and an AdamW update, on a batch of
synthetic homography pairs (``tests/synthetic_pairs.py``) with the keypoint count of the shipped
bases (512 per image, ALIKED's 128-d descriptors). Frozen features are not included (the
pretraining caches them once; see ``bench/train_throughput.py`` for the data side).

Usage::

    .venv/bin/python bench/pretrain_throughput.py                       # CPU, both matchers
    .venv/bin/python bench/pretrain_throughput.py --sizes paper --keypoints 256 512 --steps 10
    .venv/bin/python bench/pretrain_throughput.py --device cuda --batch 16

Prints one row per (matcher, size, keypoints): seconds per step (median of ``--steps`` after
one warm-up step), steps/s and pairs/s; ``--out`` writes them as JSON. A shared machine gives
pessimistic numbers: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # synthetic_pairs

from synthetic_pairs import collate, homography_pair  # noqa: E402

from adapt.models import get_matcher  # noqa: E402
from adapt.models.base import SIZE_PRESETS  # noqa: E402

#: A mid size between the two presets (what a CPU can train for a few thousand steps in hours).
SIZES = {**SIZE_PRESETS, "mid": {"dim": 192, "n_layers": 6, "heads": 4}}


def step_seconds(
    matcher: str, size: str, keypoints: int, batch: int, steps: int, device: torch.device
) -> list[float]:
    """Wall seconds of ``steps`` training steps (after one warm-up step)."""
    conf = {"size": "paper", **SIZES[size], "input_dim": 128}
    if matcher == "omniglue":
        conf["guidance"] = "none"
    model = get_matcher(matcher, conf).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    pairs = [homography_pair(rng, n0=keypoints, n1=keypoints, desc_dim=128) for _ in range(batch)]
    data = {k: v.to(device) for k, v in collate(pairs).items()}
    times = []
    for i in range(steps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        pred = model(data)
        loss = model.loss(pred, data)["total"].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t)
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--matchers", nargs="+", default=["omniglue", "superglue"])
    ap.add_argument("--sizes", nargs="+", default=["cpu-small", "mid", "paper"])
    ap.add_argument("--keypoints", nargs="+", type=int, default=[512])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    rows = []
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device {device}, threads {torch.get_num_threads()}, batch {args.batch}, "
          f"load average {load:.1f}")  # fmt: skip
    print("| matcher | size | keypoints | s/step | steps/s | pairs/s |")
    print("|---|---|---:|---:|---:|---:|")
    for matcher in args.matchers:
        for size in args.sizes:
            for k in args.keypoints:
                s = statistics.median(
                    step_seconds(matcher, size, k, args.batch, args.steps, device)
                )
                row = {
                    "matcher": matcher,
                    "size": size,
                    "keypoints": k,
                    "batch": args.batch,
                    "s_per_step": s,
                    "steps_per_s": 1 / s,
                    "pairs_per_s": args.batch / s,
                }
                rows.append(row)
                print(
                    f"| {matcher} | {size} | {k} | {s:.2f} | {1 / s:.2f} | {args.batch / s:.2f} |"
                )
    if args.out:
        meta = {"device": str(device), "threads": torch.get_num_threads(), "load": load}
        Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
