"""Which operating-point rule picks good match thresholds? Measured on a sweep's *tuning* objects.

Every checkpoint carries the match threshold chosen on its validation objects
(:mod:`adapt.evaluation.operating_point`). Whether a rule picks well can be measured without the
test or the validation objects: the tuning objects are split at random into a stand-in
validation set (V objects, k pairs per object and subset, as the recipe renders) and the rest;
the rule picks a threshold on the stand-in and that threshold is scored on the rest, against the
best threshold there (the *regret*, in points of mean rot acc@5/10/20).

Two steps, so that the slow one runs in parallel processes and resumes:

* ``score``: each model (a matcher name = its shipped base, zero-shot; or a fine-tune folder =
  its kept ``best`` weights, with its card's threshold removed) is matched once per pair at
  threshold 0 on ``--pairs`` test-style pairs per tuning object and subset, and every threshold
  of ``--grid`` is scored from that pass (:func:`grid_results`); the per-pair rotation errors go
  to ``<out>/<model>.json``, skipped when present.
* ``replay``: the rules of :data:`RULES` replayed on ``--draws`` random stand-in validation sets
  per configuration ``VxK``, for every model scored, written as a table and a JSON.

    OMP_NUM_THREADS=1 .venv/bin/python bench/threshold_rule.py score \\
        --meshes ../shared/meshes/ycb --split runs/sweep_ycb_v4/results.json \\
        --out runs/threshold_rule \\
        --model omniglue --model runs/sweep_ycb_v4/runs/omniglue-n10-e81d8fc3
    .venv/bin/python bench/threshold_rule.py replay --out runs/threshold_rule
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from adapt.evaluation.evaluate import THRESHOLDS
from adapt.evaluation.operating_point import lowest_within_se, rotation_hits

#: Thresholds scored per pair (the operating-point grid and one below it).
SCORED_GRID = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3)


def model_name(spec: str) -> str:
    """``omniglue`` -> ``omniglue-n0``; a fine-tune folder ``omniglue-n10-e81d8fc3`` ->
    ``omniglue-n10``."""
    run, weight = split_mix(spec)
    p = Path(run)
    if not p.exists():
        return f"{spec}-n0"
    name = "-".join(p.name.split("-")[:2])
    return name if weight is None else f"{name}-mix{weight:g}"


def split_mix(spec: str) -> tuple[str, float | None]:
    """``FOLDER@0.5`` -> (FOLDER, 0.5): the fine-tune's weights mixed with its base's, 0.5 on
    the fine-tune (WiSE-FT); a spec without ``@`` -> (spec, None)."""
    if "@" not in spec:
        return spec, None
    run, weight = spec.rsplit("@", 1)
    return run, float(weight)


def score(args: argparse.Namespace) -> int:
    from checkpoint_scores import GridScorer, checkpoint_folder, mixed_checkpoint_folder

    split = json.loads(Path(args.split).read_text())["split"]
    scorer = GridScorer(args.recipe, args.meshes, args.pairs)
    sets = scorer.test_sets(split[args.objects])
    if args.render_only:
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for spec in args.model:
        path = out / f"{model_name(spec)}.json"
        if path.is_file():
            print(f"{path} exists; skipped", flush=True)
            continue
        name = model_name(spec)
        with tempfile.TemporaryDirectory() as tmp:
            run_spec, weight = split_mix(spec)
            run = Path(run_spec)
            if weight is not None:
                spec = str(mixed_checkpoint_folder(run, weight, Path(tmp) / "best"))
            elif run.exists():
                spec = str(checkpoint_folder(run, run / "best.safetensors", Path(tmp) / "best"))
            results = scorer.grid(spec, sets, SCORED_GRID, name)
        rows = results[SCORED_GRID[0]].pairs
        payload = {
            "model": str(run),
            "mix_weight": weight,
            "grid": list(SCORED_GRID),
            "objects": [r["mesh_id"] for r in rows],
            "pair_ids": [r["pair_id"] for r in rows],
            "subsets": [r["subset"] for r in rows],
            "rot_err": {
                str(th): [None if r["rot_err"] is None else float(r["rot_err"]) for r in res.pairs]
                for th, res in results.items()
            },
        }
        path.write_text(json.dumps(payload))
        means = [
            round(100 * float(rotation_hits(errs(payload, th)).mean()), 1) for th in SCORED_GRID
        ]
        print(f"{path.stem}: mean rot acc by threshold {means}", flush=True)
    return 0


def errs(payload: dict[str, Any], th: float) -> np.ndarray:
    """Per pair: rotation error in deg at threshold ``th`` (inf where no pose)."""
    return np.array([np.inf if e is None else e for e in payload["rot_err"][str(th)]], float)


def auc_terms(rot_err: np.ndarray) -> np.ndarray:
    """Per pair: its share of the mean rotation AUC@5/10/20, in 0..1 (a pair at error e adds
    ``1 - e/t`` below each threshold t): a smoother score than the accuracy steps."""
    return np.mean([np.clip(1 - rot_err / t, 0, 1) for t in THRESHOLDS], axis=0)


def _argmax_high(row: np.ndarray) -> int:
    return len(row) - 1 - int(np.argmax(row[::-1]))


def _argmax_low(row: np.ndarray) -> int:
    return int(np.argmax(row))


def _smoothed(row: np.ndarray) -> int:
    """Best mean of each threshold and its grid neighbours (adjacent thresholds' scores are
    strongly paired, so the neighbours average out part of the noise); ties to the higher."""
    padded = np.concatenate([row[:1], row, row[-1:]])
    return _argmax_high((padded[:-2] + padded[1:-1] + padded[2:]) / 3)


#: name -> (per-pair score, chooser): the chooser gets ``G x P`` per-pair scores of the stand-in
#: validation pairs (grid thresholds x pairs) and returns the chosen threshold's index.
RULES: dict[str, tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], int]]] = {
    "acc, ties high (to session 9)": (rotation_hits, lambda s: _argmax_high(s.mean(axis=1))),
    "acc, ties low": (rotation_hits, lambda s: _argmax_low(s.mean(axis=1))),
    "acc, neighbour-smoothed": (rotation_hits, lambda s: _smoothed(s.mean(axis=1))),
    "acc, lowest within 1 SE (sessions 10-14)": (rotation_hits, lambda s: lowest_within_se(s, 1)),
    "acc, lowest within 2 SE (current)": (rotation_hits, lambda s: lowest_within_se(s, 2)),
    "acc, lowest within 3 SE": (rotation_hits, lambda s: lowest_within_se(s, 3)),
    # a reference, not a rule: no validation at all
    "fixed at the grid's lowest": (rotation_hits, lambda s: 0),
    "auc, ties high": (auc_terms, lambda s: _argmax_high(s.mean(axis=1))),
    "auc, neighbour-smoothed": (auc_terms, lambda s: _smoothed(s.mean(axis=1))),
}


def replay_model(
    payload: dict[str, Any],
    grids: dict[str, list[float]],
    configs: list[tuple[int, int]],
    draws: int,
    seed: int,
) -> dict[str, Any]:
    """The rules on random stand-in validation sets of one model's tuning-object pairs.

    Args:
        payload: what ``score`` wrote for the model.
        grids: ``{name: thresholds}`` the rules choose among (each a subset of the scored ones).
        configs: ``(V, k)``: V stand-in validation objects, k pairs per object and subset.

    Returns:
        ``{"all_objects": [...], "VxK": {"<grid> / <rule>": {"regret", "regret_sd",
        "chosen": {threshold: share}}}}``; regrets in points of mean rot acc on the objects not
        drawn, against the best of *all* scored thresholds there, so grids compare.
    """
    scored = [float(t) for t in payload["grid"]]
    e = np.stack([errs(payload, th) for th in scored])  # G x P
    acc = rotation_hits(e)
    scores = {name: fn(e) for name, (fn, _) in RULES.items()}
    combos = {
        f"{g} / {name}": ([scored.index(t) for t in ths], name)
        for g, ths in grids.items()
        for name in RULES
    }
    objects = np.array(payload["objects"])
    subsets = np.array(payload["subsets"])
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"all_objects": (100 * acc.mean(axis=1)).round(2).tolist()}
    for n_obj, k in configs:
        regrets: dict[str, list[float]] = {c: [] for c in combos}
        chosen: dict[str, list[int]] = {c: [] for c in combos}
        for _ in range(draws):
            drawn, idx = draw_standin(rng, objects, subsets, n_obj, k)
            held = 100 * acc[:, ~np.isin(objects, drawn)].mean(axis=1)
            for c, (rows, name) in combos.items():
                t = rows[RULES[name][1](scores[name][rows][:, idx])]
                regrets[c].append(float(held.max() - held[t]))
                chosen[c].append(t)
        reg = {c: np.array(v) for c, v in regrets.items()}
        out[f"{n_obj}x{k}"] = {
            c: {
                "regret": float(reg[c].mean()),
                "regret_sd": float(reg[c].std()),
                # the bad draws, which the harm of a fine-tune's row comes from
                "regret_over_2": float(np.mean(reg[c] > 2)),
                "regret_over_3": float(np.mean(reg[c] > 3)),
                "regret_p95": float(np.percentile(reg[c], 95)),
                "regret_max": float(reg[c].max()),
                "chosen": {
                    str(scored[t]): float(np.mean(np.array(chosen[c]) == t))
                    for t in sorted(set(chosen[c]))
                },
            }
            for c in combos
        }
    return out


def draw_standin(
    rng: np.random.Generator, objects: np.ndarray, subsets: np.ndarray, n_obj: int, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """A stand-in validation set: ``n_obj`` objects drawn at random, and the indices of ``k``
    random pairs per drawn object and subset."""
    drawn = rng.choice(np.unique(objects), size=n_obj, replace=False)
    idx = np.concatenate(
        [
            rng.choice(np.flatnonzero((objects == o) & (subsets == s)), size=k, replace=False)
            for o in drawn
            for s in np.unique(subsets[objects == o])
        ]
    )
    return drawn, idx


def replay(args: argparse.Namespace) -> int:
    out = Path(args.out)
    files = sorted(p for p in out.glob("*-n*.json"))
    if not files:
        raise SystemExit(f"no scored models in {out}; run `score` first")
    grids = {}
    for item in args.grid:
        name, _, values = item.partition("=")
        # the rules read a grid from its lowest threshold up (lowest_within_se, "fixed")
        grids[name] = sorted(float(x) for x in values.split(","))
    payloads = {p.stem: json.loads(p.read_text()) for p in files}
    scored = [float(t) for t in next(iter(payloads.values()))["grid"]]
    for name, payload in payloads.items():
        if [float(t) for t in payload["grid"]] != scored:
            raise SystemExit(
                f"{out / name}.json was scored on the grid {payload['grid']}, the others on "
                f"{scored}; score every model on one grid"
            )
    for name, ths in grids.items():
        missing = [t for t in ths if t not in scored]
        if missing:
            raise SystemExit(f"--grid {name}: {missing} not scored (scored: {scored})")
    per_model = {
        name: replay_model(payload, grids, args.configs, args.draws, args.seed)
        for name, payload in payloads.items()
    }
    lines = [
        "Mean rot acc@5/10/20 (%) on all the tuning objects' pairs, per scored threshold:",
        "",
        "| model | " + " | ".join(str(t) for t in scored) + " |",
        "|---|" + "---:|" * len(scored),
        *(
            f"| {m} | " + " | ".join(f"{v:.1f}" for v in r["all_objects"]) + " |"
            for m, r in per_model.items()
        ),
        "",
        f"Regret: the best scored threshold on the held-out tuning objects minus the rule's "
        f"threshold there, in points of mean rot acc@5/10/20, mean over {args.draws} draws of "
        f"the stand-in validation objects. Grids: "
        + "; ".join(f"{g} = {v}" for g, v in grids.items()),
        "",
        "| stand-in validation | grid / rule | " + " | ".join(per_model) + " | mean |",
        "|---|---|" + "---:|" * (len(per_model) + 1),
    ]
    summary: dict[str, dict[str, float]] = {}
    for n_obj, k in args.configs:
        cfg = f"{n_obj}x{k}"
        for combo in next(iter(per_model.values()))[cfg]:
            vals = [m[cfg][combo]["regret"] for m in per_model.values()]
            summary.setdefault(cfg, {})[combo] = float(np.mean(vals))
            cells = " | ".join(f"{v:.2f}" for v in vals)
            lines.append(
                f"| {n_obj} obj x {k}+{k} ({2 * n_obj * k} pairs) | {combo} | {cells} "
                f"| **{np.mean(vals):.2f}** |"
            )
    lines += [
        "",
        "The bad draws, over all the models above: the share of draws whose regret exceeds 2 and "
        "3 points, the 95th percentile (the worst model's) and the worst draw (points):",
        "",
        "| stand-in validation | grid / rule | mean regret | > 2 points | > 3 points | p95 "
        "| worst |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for n_obj, k in args.configs:
        cfg = f"{n_obj}x{k}"
        for combo in next(iter(per_model.values()))[cfg]:
            r = [m[cfg][combo] for m in per_model.values()]
            lines.append(
                f"| {n_obj} obj x {k}+{k} | {combo} | {np.mean([x['regret'] for x in r]):.2f} "
                f"| {100 * np.mean([x['regret_over_2'] for x in r]):.1f} % "
                f"| {100 * np.mean([x['regret_over_3'] for x in r]):.1f} % "
                f"| {max(x['regret_p95'] for x in r):.2f} | {max(x['regret_max'] for x in r):.2f} |"
            )
    table = "\n".join(lines)
    print(table)
    (out / "replay.md").write_text(table + "\n")
    (out / "replay.json").write_text(
        json.dumps(
            {"grids": grids, "draws": args.draws, "summary": summary, "models": per_model},
            indent=1,
        )
    )
    return 0


def parse_configs(text: str) -> list[tuple[int, int]]:
    """``"4x8,4x16"`` -> ``[(4, 8), (4, 16)]`` (objects x pairs per object and subset)."""
    return [(int(v), int(k)) for v, _, k in (item.partition("x") for item in text.split(","))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("score", help="per-pair errors of each model at every scored threshold")
    s.add_argument("--meshes", required=True)
    s.add_argument("--split", required=True, help="a sweep's results.json (its 'split')")
    s.add_argument(
        "--model",
        action="append",
        default=[],
        help="matcher name, fine-tune folder, or FOLDER@W (its best mixed with its base, W on it)",
    )
    s.add_argument("--pairs", type=int, default=16, help="per tuning object and subset")
    s.add_argument(
        "--objects",
        choices=("tune", "test"),
        default="tune",
        help="the split's tuning objects (rules, recipes) or, to report a model chosen on them "
        "beside the sweep's rows, its test objects (with --pairs 20, the sweep's test pairs)",
    )
    s.add_argument("--recipe", default="quick")
    s.add_argument("--render-only", action="store_true", help="render the pairs, then stop")
    s.add_argument("--out", required=True, help="folder of per-model JSONs")
    r = sub.add_parser("replay", help="replay the rules on stand-in validation sets")
    r.add_argument("--out", required=True, help="the folder `score` wrote")
    r.add_argument(
        "--grid",
        action="append",
        default=None,
        help="NAME=t1,t2,... thresholds the rules choose among (repeatable)",
    )
    r.add_argument("--configs", type=parse_configs, default=parse_configs("4x4,4x8,4x16,8x8"))
    r.add_argument("--draws", type=int, default=2000)
    r.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.cmd == "replay" and not args.grid:
        args.grid = ["current=0.01,0.02,0.05,0.1,0.2,0.3", "low=0.005,0.01,0.02,0.05,0.1,0.2,0.3"]
    return score(args) if args.cmd == "score" else replay(args)


if __name__ == "__main__":
    raise SystemExit(main())
