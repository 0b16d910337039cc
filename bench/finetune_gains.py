"""Before/after table of low-shot fine-tuning on held-out objects (not a test; minutes to hours).

Splits the objects under --meshes into a fixed test group and a training pool (by --split-seed),
evaluates the base matcher zero-shot on rendered test pairs, fine-tunes it with the recipe on
--instances objects of the pool (validation objects also from the pool), evaluates the best
checkpoint on the same test pairs, and writes a markdown table with paired standard errors.

    .venv/bin/python bench/finetune_gains.py --meshes ../shared/meshes/ycb --out runs/gains \
        --recipe quick --instances 10 --test-objects 24 [key=value ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from adapt.cli import configure_cpu_runtime
from adapt.core.device import resolve_device
from adapt.evaluation.evaluate import evaluate_pairs, matcher_fn
from adapt.evaluation.metrics import paired_difference, resolvable_difference
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.finetune import FinetuneJob
from adapt.jobs.recipe import build_config
from adapt.models import get_matcher
from adapt.pairs.rendered import FrozenFeatures, MatchingPairs, render_sets
from adapt.training.checkpoint import load_weights
from adapt.training.checkpoint_folder import build_matcher, checkpoint_card, checkpoint_weights
from synth.gt import KeypointLabeler
from synth.meshes import scan_meshes

THRESHOLDS = (5, 10, 20)


def split_objects(meshes: Path, n_test: int, seed: int) -> tuple[list[str], list[str]]:
    ids = [r.mesh_id for r in scan_meshes(meshes)]
    order = np.random.default_rng(seed).permutation(len(ids))
    test = sorted(ids[i] for i in order[:n_test])
    return test, sorted(set(ids) - set(test))


def table(before: list[dict], after: list[dict]) -> tuple[str, dict]:
    rows, numbers = [], {}
    lines = [
        "| subset | pairs | metric | zero-shot | fine-tuned | gain (paired SE) |",
        "|---|---|---|---|---|---|",
    ]
    for subset in sorted({p["subset"] for p in before}) + ["all"]:
        b = [p for p in before if subset in ("all", p["subset"])]
        a = [p for p in after if subset in ("all", p["subset"])]
        assert [p["pair_id"] for p in b] == [p["pair_id"] for p in a]
        for th in THRESHOLDS:
            sb = [100.0 * (p["rot_err"] < th) for p in b]
            sa = [100.0 * (p["rot_err"] < th) for p in a]
            d = paired_difference(sb, sa)
            key = f"{subset}/acc@{th}"
            numbers[key] = {"before": np.mean(sb), "after": np.mean(sa), **d}
            lines.append(
                f"| {subset} | {len(b)} | acc@{th} | {np.mean(sb):.1f} | {np.mean(sa):.1f} | "
                f"{d['mean']:+.1f} ({d['se']:.1f}) |"
            )
        fb = sum(p["failed"] for p in b)
        fa = sum(p["failed"] for p in a)
        lines.append(f"| {subset} | {len(b)} | failures | {fb} | {fa} | {fa - fb:+d} |")
        numbers[f"{subset}/failures"] = {"before": fb, "after": fa}
    rows.append("\n".join(lines))
    return "\n".join(rows), numbers


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--meshes", default=str(Path(__file__).parents[1].parent / "shared/meshes/ycb"))
    ap.add_argument("--out", default="runs/gains")
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--instances", type=int, default=10)
    ap.add_argument("--test-objects", type=int, default=24)
    ap.add_argument("--test-pairs", default="easy=4,hard=4", help="pairs per test object")
    ap.add_argument("--split-seed", type=int, default=123)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    configure_cpu_runtime()

    t0 = time.time()
    meshes, out = Path(args.meshes), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    conf = build_config(args.recipe, args.overrides)
    conf["data"]["instances"] = args.instances
    test_ids, pool = split_objects(meshes, args.test_objects, args.split_seed)
    conf["data"]["exclude_ids"] = test_ids
    test_pairs_per = {k: int(v) for k, v in (kv.split("=") for kv in args.test_pairs.split(","))}

    # Test pairs: their own seed offset, so they share no view with training or validation.
    cache = Path(conf["data"]["cache_dir"])
    recs = [r for r in scan_meshes(meshes) if r.mesh_id in set(test_ids)]
    test_sets = render_sets(meshes, recs, conf["render"], test_pairs_per, cache, True, 2000)
    fconf = dict(conf["features"])
    fconf["cache_dir"] = fconf.get("cache_dir") or str(cache / "features")
    features = FrozenFeatures(fconf)
    test = MatchingPairs(test_sets, features, KeypointLabeler(conf["labels"]))
    test.precompute(True, desc="features (test)")
    estimator = PoseEstimator(conf["eval"]["pose"])
    device = resolve_device(conf["train"]["device"])

    mconf = dict(conf["matcher"])
    name = mconf.pop("name")
    zero = out / "zero_shot.json"
    if zero.is_file():
        before = json.loads(zero.read_text())
    else:
        base = get_matcher(name, mconf).to(device)
        before = evaluate_pairs(test, matcher_fn(base, device), estimator, desc="zero-shot").pairs
        zero.write_text(json.dumps(before))
    t_zero = time.time() - t0

    ckpt = out / f"{name}-{args.instances}"
    job = FinetuneJob(meshes, conf, ckpt, resume=True)
    job.prepare()
    fit = job.fit()
    tuned = build_matcher(checkpoint_card(ckpt))
    load_weights(checkpoint_weights(ckpt, "best"), tuned)
    after = evaluate_pairs(
        test, matcher_fn(tuned.to(device), device), estimator, desc="tuned"
    ).pairs
    (out / "fine_tuned.json").write_text(json.dumps(after))

    md, numbers = table(before, after)
    n = len(before)
    res = resolvable_difference(n, p=0.5, rho=0.5)
    header = (
        f"{name}, {args.instances} training instances of {meshes.name} "
        f"(test: {len(test_ids)} held-out objects, {n} pairs; pose estimation: "
        f"{estimator.backend_name}; background: {conf['render']['background']['kind']}). "
        f"Accuracy = % of pairs with rotation error below the threshold. Gains are paired "
        f"(same test pairs); at {n} pairs a difference of about {res:.1f} points is 2 SE "
        f"(p=0.5, before/after correlation 0.5).\n\n"
    )
    report = {
        "numbers": numbers,
        "test_ids": test_ids,
        "train_ids": job.card()["instances"],
        "fit": {k: v for k, v in fit.items() if k != "timings"},
        "timings": fit.get("timings"),
        "seconds_total": time.time() - t0,
        "seconds_zero_shot_eval": t_zero,
        "conf": conf,
    }
    (out / "gains.json").write_text(json.dumps(report, indent=1, default=str))
    (out / "gains.md").write_text(header + md + "\n")
    print(header + md)


if __name__ == "__main__":
    main()
