"""Benchmark the matchers: time per pair at paper size, as ratios to LightGlue.

One run measures, for 512 and 1024 keypoints per image (B = 1, synthetic homography pairs with
random 768-d DINO-like guidance features):

* forward (``eval()``, ``no_grad``) and forward + backward (``train()``, NLL loss) of lightglue
  (all 9 layers: kornia's inference with early stop and pruning off, and the training forward),
  omniglue (DINOv2 guidance with the dense-mask attention, the default; without guidance),
  superglue; plus forward only of lightglue with kornia's adaptive inference (early stopping,
  point pruning) and, with ``--gather-model``, of omniglue with gathered (pruned) attention;
* OmniGlue's cross-attention alone (one block, both directions, 256-d, 4 heads, guide_ratio 0.5):
  pruned with gathered keys versus the equivalent dense-with-mask attention versus full attention.

Usage::

    .venv/bin/python bench/matchers.py              # CPU, threads=2, about 4 minutes idle
    .venv/bin/python bench/matchers.py --device cuda --sizes 512 1024 2048

Timing: one warm-up run of everything, then ``--repeats`` rounds in which every variant runs
once (round robin, so that a change of load on a shared machine hits all alike); the tables give
the median per variant and its ratio to the reference row.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning: on a shared CPU, spinning threads that wait for
# a descheduled sibling made timings 10-50x slower and erratic.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # synthetic_pairs

from synthetic_pairs import homography_pair  # noqa: E402

from adapt.models import get_matcher  # noqa: E402
from adapt.models.attention import AttentionalPropagation, topk_selection  # noqa: E402

Job = Callable[[], None]


def round_robin(jobs: dict[str, Job], repeats: int, device: torch.device) -> dict[str, float]:
    """Median wall time (ms) of each job: one warm-up, then ``repeats`` interleaved rounds."""

    def once(fn: Job) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - t) * 1e3

    for fn in jobs.values():
        once(fn)
    times: dict[str, list[float]] = {k: [] for k in jobs}
    for _ in range(repeats):
        for key, fn in jobs.items():
            times[key].append(once(fn))
    return {k: statistics.median(v) for k, v in times.items()}


def _forward(model: torch.nn.Module, data: dict) -> None:
    model.eval()
    with torch.no_grad():
        model(data)


def _forward_backward(model: torch.nn.Module, data: dict) -> None:
    model.train()
    model.zero_grad(set_to_none=True)
    model.loss(model(data), data)["total"].sum().backward()


def _cross(block, desc, pos, mask, sel, impl: str, grad: bool) -> None:
    """Both directions of one cross-attention block (with backward when ``grad``)."""
    x0, x1 = (t.clone().requires_grad_(grad) for t in desc)
    with torch.set_grad_enabled(grad):
        out0 = block(x0, x1, mask, pos[0], pos[1], sel[0], impl)
        out1 = block(x1, x0, mask, pos[1], pos[0], sel[1], impl)
        if grad:
            (out0.sum() + out1.sum()).backward()


#: label -> (matcher, conf, with forward+backward)
MODELS: dict[str, tuple[str, dict, bool]] = {
    "lightglue": ("lightglue", {"depth_confidence": -1, "width_confidence": -1}, True),
    "lightglue (kornia adaptive inference)": ("lightglue", {}, False),
    "omniglue (dino guidance, dense mask)": ("omniglue", {"guide_impl": "dense"}, True),
    "omniglue (no guidance)": ("omniglue", {"guidance": "none"}, True),
    "superglue": ("superglue", {}, True),
}


#: with --gather-model: the full model with gathered (pruned) cross-attention, forward only
GATHER_MODEL = ("omniglue (dino guidance, gathered)", ("omniglue", {"guide_impl": "gather"}, False))


def bench_models(sizes: list[int], repeats: int, device: torch.device) -> dict:
    models = {}
    for label, (name, conf, _) in MODELS.items():
        torch.manual_seed(0)
        models[label] = get_matcher(name, conf).to(device)
    rows: dict[str, dict[str, float]] = {label: {} for label in MODELS}
    for n in sizes:
        data = homography_pair(np.random.default_rng(n), n, n, dino_dim=768)
        data = {k: v.to(device) for k, v in data.items()}
        jobs: dict[str, Job] = {}
        for label, (_, _, backward) in MODELS.items():
            jobs[f"{label}|fwd {n}"] = partial(_forward, models[label], data)
            if backward:
                jobs[f"{label}|fwd+bwd {n}"] = partial(_forward_backward, models[label], data)
        for key, ms in round_robin(jobs, repeats, device).items():
            label, col = key.split("|")
            rows[label][col] = ms
        for label in rows:
            rows[label].setdefault(f"fwd+bwd {n}", float("nan"))
        print(f"  models n={n} done", file=sys.stderr, flush=True)
    return rows


def bench_cross_attention(sizes: list[int], repeats: int, device: torch.device) -> dict:
    rows: dict[str, dict[str, float]] = {}
    torch.manual_seed(0)
    block = AttentionalPropagation(256, 4).to(device)
    for n in sizes:
        g = torch.Generator().manual_seed(n)
        d0, d1, p0, p1 = (torch.randn(1, n, 256, generator=g).to(device) for _ in range(4))
        dino0, dino1 = (torch.randn(1, n, 768, generator=g).to(device) for _ in range(2))
        mask = torch.ones(1, n, dtype=torch.bool, device=device)
        sel = (topk_selection(dino0, dino1, mask, 0.5), topk_selection(dino1, dino0, mask, 0.5))
        jobs: dict[str, Job] = {}
        for label, s, impl in (
            ("pruned 0.5, gathered keys", sel, "gather"),
            ("pruned 0.5, dense + mask", sel, "dense"),
            ("full cross-attention", (None, None), "dense"),
        ):
            run = partial(_cross, block, (d0, d1), (p0, p1), mask, s, impl)
            jobs[f"{label}|fwd {n}"] = partial(run, False)
            jobs[f"{label}|fwd+bwd {n}"] = partial(run, True)
        for key, ms in round_robin(jobs, repeats, device).items():
            label, col = key.split("|")
            rows.setdefault(label, {})[col] = ms
        print(f"  cross-attention n={n} done", file=sys.stderr, flush=True)
    return rows


def table(title: str, rows: dict[str, dict[str, float]], ref: str) -> str:
    cols = list(rows[ref].keys())
    head = f"| {title} | " + " | ".join(f"{c} ms (x {ref})" for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for label, vals in rows.items():
        cells = []
        for c in cols:
            v, r = vals[c], rows[ref][c]
            cells.append("-" if v != v else f"{v:.0f} ({v / r:.2f})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (CPU)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--gather-model", action="store_true", help="add omniglue with gathered attention (slow)"
    )
    ap.add_argument(
        "--flush-denormal",
        action="store_true",
        help="torch.set_flush_denormal(True): CPU training of the pretrained LightGlue runs into "
        "denormal floats (tiny attention/assignment probabilities), which this speeds up",
    )
    args = ap.parse_args()
    if args.gather_model:
        MODELS[GATHER_MODEL[0]] = GATHER_MODEL[1]
    if args.flush_denormal:
        torch.set_flush_denormal(True)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    t = time.perf_counter()
    print(
        f"# torch {torch.__version__}, {device}, threads={torch.get_num_threads()}, B=1, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, repeats={args.repeats}, "
        f"flush_denormal={args.flush_denormal}"
    )
    models = bench_models(args.sizes, args.repeats, device)
    print(table("matcher (paper size)", models, "lightglue"))
    print()
    cross = bench_cross_attention(args.sizes, args.repeats, device)
    print(table("omniglue cross-attention, 1 block", cross, "full cross-attention"))
    print(f"\n# total {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
