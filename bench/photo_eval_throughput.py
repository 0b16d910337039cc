"""Throughput of an evaluation on posed photos (not a test): pairs/s of `adapt eval --photos`'s
work for one model, split into the features of every photo (undistort, resize, extract: once per
photo) and the matching + pose of every pair.

    .venv/bin/python bench/photo_eval_throughput.py --photos ../shared/photos --ckpt lightglue
"""

from __future__ import annotations

import argparse
import time

from adapt.evaluation.evaluate import evaluate_pairs
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.evaluate import build_eval_config, load_eval_model
from adapt.jobs.evaluate_photos import photo_test_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--photos", required=True)
    ap.add_argument("--ckpt", default="lightglue", help="as adapt eval --ckpt")
    ap.add_argument("--pairs-per-object", type=int, default=30)
    ap.add_argument("overrides", nargs="*", help="key=value, as adapt eval")
    args = ap.parse_args()
    conf = build_eval_config("quick", [f"photos.pairs_per_object={args.pairs_per_object}",
                                       "eval.match_threshold={lightglue: 0.01}",
                                       *args.overrides])  # fmt: skip
    model = load_eval_model(args.ckpt, conf)
    pairs = photo_test_pairs(args.photos, model.features, conf)
    photos = {(id(r.views), p) for r in pairs.records for p in r.positions}
    t0 = time.perf_counter()
    pairs.precompute(progress=False)
    t1 = time.perf_counter()
    evaluate_pairs(pairs, model.match, PoseEstimator(conf["eval"]["pose"]), progress=False)
    t2 = time.perf_counter()
    n = len(pairs)
    print(f"{n} pairs of {len(photos)} photos ({len(pairs.objects)} objects), {args.ckpt}")
    print(f"features: {t1 - t0:.1f} s ({(t1 - t0) / len(photos):.2f} s per photo)")
    print(f"matching + pose: {t2 - t1:.1f} s ({n / (t2 - t1):.2f} pairs/s)")
    print(f"whole evaluation: {n / (t2 - t0):.2f} pairs/s")


if __name__ == "__main__":
    main()
