"""Fine-tuning throughput with cached against uncached frozen features (not a test; minutes).

Renders (or reuses) a few training pairs, then runs the same short fine-tune twice:

- cached: the frozen features come from the feature cache (``adapt finetune``'s normal path:
  ``prepare()`` fills the cache once, every later step reads it);
- uncached: no feature cache, so every training item runs the frozen extractor again in the
  data-loader workers, as a pipeline without a cache would.

It prints and writes (``--out``/throughput.json) the steps/s of both, their ratio, and the share
of wall time the training loop spent waiting for data in each.

    .venv/bin/python bench/train_throughput.py --meshes ../shared/meshes/ycb --steps 30
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from adapt.cli import configure_cpu_runtime
from adapt.jobs.finetune import FinetuneJob
from adapt.jobs.recipe import build_config
from adapt.pairs.rendered import MatchingPairs, render_sets
from synth.gt import KeypointLabeler


def run(meshes: Path, conf: dict, out: Path, cached: bool) -> dict:
    if out.exists():
        shutil.rmtree(out)
    job = FinetuneJob(meshes, conf, out, progress=False)
    data = conf["data"]
    sets = render_sets(meshes, job.train_objs, conf["render"], data["pairs"],
                       Path(data["cache_dir"]), False)  # fmt: skip
    if cached:
        job.features.cache.root = Path(data["cache_dir"]) / "features-bench"
    else:
        job.features.cache = None
    pairs = MatchingPairs(sets, job.features, KeypointLabeler(conf["labels"]),
                          max_keypoints=data["train_keypoints"])  # fmt: skip
    t0 = time.perf_counter()
    if cached:
        pairs.precompute(progress=False)
    t_fill = time.perf_counter() - t0
    job.train_pairs = pairs
    fit = job.fit()
    timings = fit["timings"]
    steps = fit["steps_this_run"]
    return {
        "cached": cached,
        "steps": steps,
        "pairs": len(pairs),
        "wall_s": timings["wall_s"],
        "steps_per_s": steps / timings["wall_s"],
        "data_wait_s": timings["data_wait_s"],
        "data_wait_frac": timings["data_wait_frac"],
        "cache_fill_s": round(t_fill, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--meshes", default=str(Path(__file__).parents[1].parent / "shared/meshes/ycb"))
    ap.add_argument("--out", default="runs/bench_throughput")
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    configure_cpu_runtime()
    meshes, out = Path(args.meshes), Path(args.out)
    conf = build_config(args.recipe, [
        f"data.instances={args.objects}", "data.val_instances=0", f"train.steps={args.steps}",
        f"train.val_every={args.steps + 1}", f"data.cache_dir={out / 'cache'}",
        "data.pairs={easy: 4, hard: 4}", *args.overrides,
    ])  # fmt: skip
    runs = [run(meshes, conf, out / name, cached) for name, cached in
            (("cached", True), ("uncached", False))]  # fmt: skip
    result = {
        "runs": runs,
        "ratio_cached_over_uncached": runs[0]["steps_per_s"] / runs[1]["steps_per_s"],
        "conf": {k: conf[k] for k in ("features", "train", "data")},
    }
    (out / "throughput.json").write_text(json.dumps(result, indent=1, default=str))
    for r in runs:
        print(f"{'cached' if r['cached'] else 'uncached':9s} {r['steps_per_s']:.3f} steps/s, "
              f"data wait {100 * r['data_wait_frac']:.1f}% of {r['wall_s']:.0f} s "
              f"({r['steps']} steps, batch {conf['train']['batch_size']}, "
              f"{conf['train']['num_workers']} workers)")  # fmt: skip
    print(f"ratio cached/uncached: {result['ratio_cached_over_uncached']:.2f}x")


if __name__ == "__main__":
    main()
