"""The sweep report, rebuilt from ``results.json`` alone (no models, no renders).

``adapt report DIR`` reads ``DIR/results.json`` (written by ``adapt sweep``) and writes:

- ``table.md``: the paper's fine-tuning table (rows: model x #training instances; columns: Hard
  and Easy pose accuracy @5/10/20 deg on the rotation error, the paper's metric), each
  fine-tuned cell with its gain over the same model's zero-shot row (points +- paired standard
  error, and relative gain), the paper's own numbers beside ours (:data:`PAPER_FINETUNE`), the
  same models' accuracy on max(rotation, translation-direction error), the mean gains and the
  do-no-harm check, the matches behind the poses (precision, recall and correct matches per
  pair, with their change), what difference the test set resolves, and the differences
  between our protocol and the paper's, generated from the configs;
- ``categories.md``: the per-category breakdown (both accuracies);
- ``results.csv``: one row per model x subset x category with every number and its config
  (columns named by the summary keys: ``acc@T`` rotation, ``acc_max@T`` / ``auc@T`` max error,
  see :meth:`adapt.evaluation.evaluate.EvalResult.summary`);
- ``gains.png``: accuracy against #instances, per model and subset.

The ``matches_*.png`` pictures need the rendered images, so only ``adapt sweep`` draws them;
``table.md`` lists them from ``results.json``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from adapt.core.protocol import recorded_protocol, require_same_protocol
from adapt.evaluation.evaluate import THRESHOLDS, metric_heading
from adapt.evaluation.metrics import (
    clustered_difference,
    paired_difference,
    pairs_needed,
    resolvable_difference,
)
from adapt.jobs.evaluate import (
    dump_json,
    restore_pairs,
    row_key,
    subset_order,
    summarise,
    write_json,
)
from adapt.jobs.recipe import RUN_IRRELEVANT, drop_legacy_values
from adapt.training.checkpoint_folder import label, model_title
from synth.dataset import json_file, read_json

#: OmniGlue (Jiang et al., "OmniGlue: Generalizable Feature Matching with Foundation Model
#: Guidance", CVPR 2024, arXiv:2405.12979), Table 4: pose accuracy (%, rotation error below
#: 5 / 10 / 20 deg) on GSO-Hard (60-90 deg) and GSO-Easy (15-45 deg), all 17 GSO categories, of
#: OmniGlue (OG) and SuperGlue (SG) fine-tuned on 0 (zero-shot) / 10 / 20 / 30 GSO sneaker
#: instances. The zero-shot rows equal the paper's Table 3 (models trained on MegaDepth).
PAPER_FINETUNE: dict[str, dict[int, dict[str, dict[int, float | None]]]] = {
    "omniglue": {
        0: {"hard": {5: 8.6, 10: 15.3, 20: 25.0}, "easy": {5: 38.4, 10: 54.8, 20: 68.8}},
        10: {"hard": {5: 13.9, 10: 24.6, 20: 36.8}, "easy": {5: 42.4, 10: 60.1, 20: 74.0}},
        20: {"hard": {5: 15.3, 10: 27.0, 20: 39.7}, "easy": {5: 44.1, 10: 61.5, 20: 75.0}},
        30: {"hard": {5: 16.7, 10: 29.1, 20: 42.3}, "easy": {5: 45.8, 10: 62.5, 20: 76.0}},
    },
    "superglue": {
        0: {"hard": {5: 7.2, 10: 13.2, 20: 21.6}, "easy": {5: 32.3, 10: 48.4, 20: 62.9}},
        10: {"hard": {5: 11.6, 10: 20.8, 20: 31.7}, "easy": {5: 38.9, 10: 55.7, 20: 68.6}},
        20: {"hard": {5: 13.0, 10: 22.9, 20: 35.2}, "easy": {5: 40.3, 10: 57.0, 20: 70.5}},
        30: {"hard": {5: 14.6, 10: 25.2, 20: 37.9}, "easy": {5: 42.0, 10: 59.2, 20: 71.2}},
    },
}

#: The paper's protocol, for the differences section (same source as :data:`PAPER_FINETUNE`;
#: only what the paper states).
PAPER_PROTOCOL: dict[str, str] = {
    "data": "GSO renders: training on 10/20/30 sneaker instances; test on all 17 categories, "
    "50 pairs per object (about 140K test pairs); plain rendered background",
    "features": "SuperPoint, 256-d descriptors (OmniGlue and SuperGlue)",
    "guidance": "DINOv2 ViT-B/14 at 630 px long side (OmniGlue); none (SuperGlue)",
    "keypoints": "1024 per image",
    "steps": "fine-tuning schedule not stated (pretraining: lr 3e-5, decay 0.999991, "
    "batch 48); bases trained SH100 -> SH200 -> MegaDepth",
    "pose": "RANSAC on the matches, rotation error by Rodrigues' formula",
}


#: Resolution assumptions: success rate p, before/after correlation rho, z standard errors.
RESOLUTION_P, RESOLUTION_RHO, RESOLUTION_Z = 0.5, 0.5, 2.0


# ----------------------------------------------------------------------------- numbers
def load_results(folder: str | Path) -> dict[str, Any]:
    """``folder/results.json`` of a sweep (or the file itself; gzip-compressed too), checked."""
    given = Path(folder)
    p = json_file(given / "results.json" if given.is_dir() else given)
    if p is None:
        raise FileNotFoundError(f"no results.json at {given}; run `adapt sweep` first")
    try:
        res = read_json(p)
    except (json.JSONDecodeError, UnicodeDecodeError, OSError, EOFError) as e:
        raise ValueError(
            f"{p} cannot be read as JSON ({e}); it may be cut short: rerun the sweep "
            "(finished fine-tunes and evaluations are reused) or restore the file"
        ) from e
    if not isinstance(res, dict):
        raise ValueError(f"{p} is not a sweep results.json (a JSON object expected)")
    if res.get("format") != "omniglue-adapt-sweep":
        raise ValueError(
            f"{p} is not a sweep results.json (format {res.get('format')!r}); "
            "`adapt report` reads the output of `adapt sweep`"
        )
    return res


#: Config keys that may differ between sweeps merged into one report (what each one ran).
MERGEABLE_KEYS = ("matchers", "instances")


#: Config keys (section, key) that may differ between merged sweeps because they change no
#: number: where caches live, devices and worker counts (the fine-tunes' run-irrelevant keys,
#: :data:`adapt.jobs.recipe.RUN_IRRELEVANT`, and ``eval.device``). ``data.threshold_pairs`` is
#: irrelevant to the weights but not to the results (it sets the pairs on which the operating
#: point is chosen), so it must still agree.
MERGE_IRRELEVANT: tuple[tuple[str, str], ...] = tuple(
    k for k in RUN_IRRELEVANT if k != ("data", "threshold_pairs")
) + (("eval", "device"),)


def merge_results(sources: list[dict[str, Any]], names: list[str] | None = None) -> dict[str, Any]:
    """One sweep result from several ``results.json`` of the same protocol (e.g. matchers or
    instance counts run as separate sweeps, on other machines): the union of their models.

    The sources must agree on everything but ``sweep.matchers`` / ``sweep.instances``: the
    config (a key of :data:`adapt.jobs.recipe.LEGACY_VALUES` at its legacy value counts as absent,
    so a sweep from before the key merges with a newer one; keys that change no number, such as
    cache folders and devices, :data:`MERGE_IRRELEVANT`, may differ), the split (test and
    validation objects, and training sets nested as one sweep's: equal for one count, each the
    start of the larger ones), the test pairs and the pictured pairs. The tuning objects may
    differ (by default they are what each sweep's largest fine-tune leaves); the merged split
    is that of the source with the largest fine-tune. A model present in several sources must
    have the same per-pair outcomes there. Gains and resolution are recomputed.
    ``names``: where each source came from (error messages, ``run.merged_from``).

    Raises:
        ValueError: naming the source and what differs from the first one.
    """
    if not sources:
        raise ValueError("nothing to merge")
    first = sources[0]
    names = names or [f"source {i + 1}" for i in range(len(sources))]

    def comparable_config(res: dict[str, Any]) -> dict[str, Any]:
        conf = drop_legacy_values(json.loads(json.dumps(res["config"])))
        for k in MERGEABLE_KEYS:
            conf.get("sweep", {}).pop(k, None)
        for section, key in MERGE_IRRELEVANT:
            if isinstance(conf.get(section), dict):
                conf[section].pop(key, None)
        return conf

    def split_core(res: dict[str, Any]) -> dict[str, Any]:
        # Not the training pool nor the tuning objects: by default the tuning objects are
        # what the run's largest fine-tune leaves (sweep.tune_instances), so sweeps of other
        # sweep.instances differ there by design; their training sets are checked below.
        return {k: res["split"].get(k) for k in ("how", "test", "val")}

    models: dict[str, dict[str, Any]] = {}
    train: dict[str, list[str]] = {}
    files: dict[str, Any] = {}
    for where, res in zip(names, sources):
        checks = (
            ("config (other than sweep.matchers / sweep.instances)", comparable_config),
            ("split (test or validation objects)", split_core),
            ("pictured pairs", lambda r: r["viz"]["pairs"]),
            ("background", lambda r: r.get("background")),
        )
        for what, get in checks:
            if get(res) != get(first):
                raise ValueError(
                    f"{where}: its {what} differs from the first sweep's; only "
                    "sweeps of one recipe, split and test set can be merged"
                )
        for n, ids in res["split"]["train"].items():
            if train.setdefault(n, ids) != ids:
                raise ValueError(f"{where}: its {n}-instance training set differs")
        # the training sets of all sources must be nested like one sweep's (each the first N
        # of one pool order), so that a gain over N compares growing training sets
        counts = sorted(train, key=int)
        for small, large in zip(counts, counts[1:]):
            if train[large][: int(small)] != train[small]:
                raise ValueError(
                    f"{where}: its training sets are not nested with the other sweeps' (the "
                    f"{small}-instance set is not the start of the {large}-instance set); "
                    "only sweeps of one split can be merged"
                )
        for m in res["models"]:
            seen = models.setdefault(m["key"], m)
            if seen["pairs"] != m["pairs"]:
                raise ValueError(
                    f"{where}: model {m['key']} has other per-pair outcomes than "
                    "in an earlier sweep; merge one evaluation of each model"
                )
        for name, picture in res["viz"].get("files", {}).items():
            files.setdefault(name, picture)
    keys = {row_key(p) for p in first["models"][0]["pairs"]} if first["models"] else set()
    for key, m in models.items():
        if {row_key(p) for p in m["pairs"]} != keys:
            raise ValueError(f"model {key} was evaluated on other test pairs than the rest")
    matchers = list(dict.fromkeys(m for res in sources for m in res["matchers"]))
    instances = sorted({int(n) for res in sources for n in res["instances"]})
    order = {m: i for i, m in enumerate(first["baselines"] + matchers)}
    ordered = sorted(
        models.values(),
        key=lambda m: (
            m["kind"] != "baseline",
            order.get(m["matcher"], len(order)),
            m["instances"] or 0,
        ),
    )
    merged = json.loads(json.dumps(first))
    merged["config"]["sweep"]["matchers"] = matchers
    merged["config"]["sweep"]["instances"] = instances
    merged.update(matchers=matchers, instances=instances, models=ordered)
    # The split of the source with the largest fine-tune: its training pool covers every
    # source's training sets and its tuning objects are what none of them trains on, i.e. the
    # split that one sweep of all the counts records.
    widest = max(sources, key=lambda r: max((int(n) for n in r["split"]["train"]), default=0))
    merged["split"] = {**widest["split"], "train": {k: train[k] for k in sorted(train, key=int)}}
    merged["viz"] = {"pairs": first["viz"]["pairs"], "files": files}
    merged["run"] = {
        "seconds": round(sum(float(r.get("run", {}).get("seconds", 0.0)) for r in sources), 3),
        "merged_from": names,
        "finished_at": max(str(r.get("run", {}).get("finished_at", "")) for r in sources),
    }
    merged["gains"] = compute_gains(merged)
    merged["resolution"] = resolution(merged, merged["gains"])
    return merged


def merge_sweeps(sources: list[str | Path], out: str | Path) -> dict[str, Any]:
    """Write ``out/results.json`` as :func:`merge_results` of these sweep folders (or their
    results.json) and copy their match pictures along; returns the merged results. A picture
    that no source folder holds (a sweep whose runs folder is gone, merged from its committed
    results) is dropped from ``viz.files`` and named in ``viz.missing``, so that the report
    links only pictures it has. Nothing is written when the sources do not merge."""
    import shutil

    merged = merge_results([load_results(s) for s in sources], [str(s) for s in sources])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for src in map(Path, sources):
        folder = src if src.is_dir() else src.parent
        if folder.resolve() == out.resolve():
            continue
        for name in merged["viz"]["files"]:  # the pictures only adapt sweep can draw
            if (folder / name).is_file():
                shutil.copy2(folder / name, out / name)
    files = merged["viz"]["files"]
    missing = sorted(name for name in files if not (out / name).is_file())
    merged["viz"]["files"] = {k: v for k, v in files.items() if k not in missing}
    if missing:
        merged["viz"]["missing"] = missing
    write_json(out / "results.json", merged)
    return merged


def _subsets(results: dict[str, Any]) -> list[str]:
    names = {p["subset"] for m in results["models"] for p in m["pairs"]}
    return subset_order(list(names))


def _zero_shot(results: dict[str, Any], matcher: str) -> dict[str, Any] | None:
    for m in results["models"]:
        if m["matcher"] == matcher and m["instances"] == 0:
            return m
    return None


def success_by_pair(rows: list[dict[str, Any]], th: float) -> dict[str, float]:
    """1.0 / 0.0 per pair key: rotation error below ``th`` deg (a failure never succeeds)."""
    return {row_key(p): float(p["rot_err"] < th) for p in restore_pairs(rows)}


def paired_gain(
    ref_rows: list[dict[str, Any]], rows: list[dict[str, Any]], th: float
) -> dict[str, Any]:
    """Accuracy at ``th`` deg of two models on the pairs they share, and the paired gain.

    Args:
        ref_rows, rows: per-pair result rows (``subset``, ``pair_id``, ``rot_err``) of the
            reference and of the compared model.

    Returns:
        ``n`` shared pairs, ``acc_ref`` and ``acc`` (%), ``gain`` (points, ``acc - acc_ref``),
        its paired standard error ``se`` (points; ``None`` below 2 pairs), the object-clustered
        ``se_objects`` (``None`` below 2 objects) and ``relative``
        (% of ``acc_ref``; ``None`` when that is 0).
    """
    a, b = success_by_pair(ref_rows, th), success_by_pair(rows, th)
    ids = sorted(set(a) & set(b))
    d = paired_difference([a[i] for i in ids], [b[i] for i in ids])
    c = clustered_difference([a[i] for i in ids], [b[i] for i in ids], [object_of(i) for i in ids])
    acc0 = 100.0 * float(np.mean([a[i] for i in ids])) if ids else math.nan
    acc = 100.0 * float(np.mean([b[i] for i in ids])) if ids else math.nan
    return {
        "n": d["n"],
        "acc_ref": acc0,
        "acc": acc,
        "gain": 100.0 * d["mean"],
        "se": 100.0 * d["se"] if math.isfinite(d["se"]) else None,
        "se_objects": 100.0 * c["se"] if math.isfinite(c["se"]) else None,
        "relative": 100.0 * (acc - acc0) / acc0 if acc0 > 0 else None,
    }


def check_protocols(results: dict[str, Any]) -> None:
    """Refuse a table whose rows were scored differently (:mod:`adapt.core.protocol`).

    Every model must share the test set, pose estimator and labels; the zero-shot and
    fine-tuned models of one matcher must share the whole protocol (features and operating
    point too), since their difference is the table's gain. Across matchers the features and
    operating point may differ (each matcher at its own threshold).

    Raises:
        ProtocolMismatch: naming the models and the fields that differ.
    """
    models = results["models"]
    protocols = {m["key"]: recorded_protocol(results, m) for m in models}
    require_same_protocol(protocols, allow=("operating_point", "features"))
    for matcher in dict.fromkeys(m["matcher"] for m in models if m["kind"] != "baseline"):
        own = {m["key"]: protocols[m["key"]] for m in models if m["matcher"] == matcher}
        require_same_protocol(own)


def compute_gains(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Gain of every fine-tuned model over its zero-shot row, per subset (and ``all``) and
    threshold: paired difference of per-pair 0/1 success (points), its standard error, and the
    relative gain (% of the zero-shot accuracy; ``None`` when that is 0). The rows must share
    their protocol (:func:`check_protocols`)."""
    check_protocols(results)
    out = []
    for m in results["models"]:
        if m["kind"] != "fine-tuned":
            continue
        z = _zero_shot(results, m["matcher"])
        if z is None:
            continue
        for subset in [*_subsets(results), "all"]:
            rows = [p for p in m["pairs"] if subset in ("all", p["subset"])]
            zrows = [p for p in z["pairs"] if subset in ("all", p["subset"])]
            for th in THRESHOLDS:
                g = paired_gain(zrows, rows, th)
                out.append(
                    {
                        "model": m["key"],
                        "matcher": m["matcher"],
                        "instances": m["instances"],
                        "subset": subset,
                        "threshold": th,
                        "n": g["n"],
                        "acc_zero_shot": g["acc_ref"],
                        "acc": g["acc"],
                        "gain": g["gain"],
                        "se": g["se"],
                        "se_objects": g["se_objects"],
                        "relative": g["relative"],
                    }
                )
    return out


def cluster_se(g: Mapping[str, Any]) -> float | None:
    """The SE a gain is judged by: the object-clustered one (pairs of one object are not
    independent), the pair SE where fewer than two objects leave it undefined."""
    return g.get("se_objects") if g.get("se_objects") is not None else g.get("se")


def mean_success_by_pair(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Per pair key: the mean over :data:`THRESHOLDS` of 0/1 rotation success (the per-pair
    outcome behind a mean of acc@5/10/20)."""
    by = [success_by_pair(rows, th) for th in THRESHOLDS]
    return {k: float(np.mean([b[k] for b in by])) for k in by[0]} if by else {}


def object_of(key: str) -> str:
    """The object (mesh id) of a pair key ``subset:<mesh_id>/<index>``."""
    return key.split(":", 1)[-1].rsplit("/", 1)[0]


def mean_gains(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Gain of every fine-tuned model over its zero-shot row in the mean of acc@5/10/20 (rotation),
    per subset and ``all``: ``gain`` (points), its paired ``se`` and object-clustered
    ``se_objects`` (:func:`clustered_difference`), ``relative`` (% of the zero-shot mean),
    ``resolved`` (``|gain| > 2`` object-clustered SE, :func:`cluster_se`), and
    ``below_zero_shot``: the thresholds whose cell lies below the zero-shot cell by more than
    one object-clustered SE (the "do no harm" check)."""
    per_threshold = compute_gains(results)
    out = []
    for m in results["models"]:
        z = _zero_shot(results, m["matcher"])
        if m["kind"] != "fine-tuned" or z is None:
            continue
        for subset in [*_subsets(results), "all"]:
            a = mean_success_by_pair([p for p in z["pairs"] if subset in ("all", p["subset"])])
            b = mean_success_by_pair([p for p in m["pairs"] if subset in ("all", p["subset"])])
            ids = sorted(set(a) & set(b))
            if not ids:
                continue
            pa, pb = [a[i] for i in ids], [b[i] for i in ids]
            d = paired_difference(pa, pb)
            c = clustered_difference(pa, pb, [object_of(i) for i in ids])
            z_mean = 100.0 * float(np.mean(pa))
            se = 100.0 * d["se"] if math.isfinite(d["se"]) else None
            se_obj = 100.0 * c["se"] if math.isfinite(c["se"]) else None
            judge = se_obj if se_obj is not None else se
            below = [
                g["threshold"] for g in per_threshold
                if g["model"] == m["key"] and g["subset"] == subset
                and cluster_se(g) is not None and g["gain"] < -cluster_se(g)
            ]  # fmt: skip
            out.append(
                {
                    "model": m["key"],
                    "matcher": m["matcher"],
                    "instances": m["instances"],
                    "subset": subset,
                    "n": d["n"],
                    "acc_zero_shot": z_mean,
                    "gain": 100.0 * d["mean"],
                    "se": se,
                    "se_objects": se_obj,
                    "relative": 100.0 * d["mean"] * 100.0 / z_mean if z_mean > 0 else None,
                    "resolved": judge is not None and abs(100.0 * d["mean"]) > RESOLUTION_Z * judge,
                    "below_zero_shot": below,
                }
            )
    return out


def match_changes(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The matches behind the poses, per model and subset (and ``all``): pooled match
    ``precision`` and ``recall`` (%, against the depth labels, at the model's operating point)
    and ``correct`` matches per pair (mean); for a fine-tuned model also ``change``, the paired
    difference in correct matches per pair over its zero-shot row, with its ``se``. Models whose
    pairs have no labels (photos: ``n_gt`` 0 on every pair) are left out."""
    out = []
    for m in results["models"]:
        if not any(p.get("n_gt") for p in m["pairs"]):
            continue
        z = _zero_shot(results, m["matcher"]) if m["kind"] == "fine-tuned" else None
        ref = None if z is None else {row_key(p): p["n_correct"] for p in z["pairs"]}
        for subset in [*_subsets(results), "all"]:
            rows = [p for p in m["pairs"] if subset in ("all", p["subset"])]
            if not rows:
                continue
            summ = m["summary"]["all"] if subset == "all" else m["summary"]["subsets"][subset]
            row: dict[str, Any] = {
                "model": m["key"],
                "matcher": m["matcher"],
                "instances": m["instances"],
                "subset": subset,
                "n": len(rows),
                "precision": summ.get("precision"),
                "recall": summ.get("recall"),
                "correct": float(np.mean([p["n_correct"] for p in rows])),
                "change": None,
                "se": None,
            }
            if ref is not None:
                mine = {row_key(p): p["n_correct"] for p in rows}
                ids = [k for k in mine if k in ref]
                d = paired_difference([ref[i] for i in ids], [mine[i] for i in ids])
                row["change"] = d["mean"]
                row["se"] = d["se"] if math.isfinite(d["se"]) else None
            out.append(row)
    return out


def _paper_relative(matcher: str, n: int, subset: str, th: int) -> float | None:
    rows = PAPER_FINETUNE.get(matcher, {})
    if n not in rows or 0 not in rows:
        return None
    z, v = rows[0].get(subset, {}).get(th), rows[n].get(subset, {}).get(th)
    return None if not z or v is None else 100.0 * (v - z) / z


def adaptation_contrast(
    results: dict[str, Any],
    a: str = "omniglue",
    b: str = "superglue",
    mean: list[dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Which matcher adapts more readily: for every #instances that both ``a`` and ``b`` were
    fine-tuned with, per subset, both mean gains (:func:`mean_gains`) and their difference
    ``a - b`` with its paired SE (per pair: ``(a_ft - a_zs) - (b_ft - b_zs)`` of the mean
    success over the thresholds; the same test pairs for all four models), plus both relative
    gains at 5 deg beside the paper's. ``mean``: :func:`mean_gains` of ``results`` when the
    caller has them already."""
    by_key = {m["key"]: m for m in results["models"]}
    mean = mean_gains(results) if mean is None else mean
    gains = {(g["matcher"], g["instances"], g["subset"]): g for g in mean}
    za, zb = _zero_shot(results, a), _zero_shot(results, b)
    out = []
    if za is None or zb is None:
        return out
    ns = sorted({g[1] for g in gains if g[0] == a} & {g[1] for g in gains if g[0] == b})
    for n in ns:
        fa = next(m for m in by_key.values() if m["matcher"] == a and m["instances"] == n)
        fb = next(m for m in by_key.values() if m["matcher"] == b and m["instances"] == n)
        for subset in [*_subsets(results), "all"]:
            ga, gb = gains.get((a, n, subset)), gains.get((b, n, subset))
            if ga is None or gb is None:
                continue
            sel = [
                mean_success_by_pair([p for p in mm["pairs"] if subset in ("all", p["subset"])])
                for mm in (za, fa, zb, fb)
            ]
            ids = sorted(set.intersection(*(set(x) for x in sel)))
            da = [sel[1][i] - sel[0][i] for i in ids]
            db = [sel[3][i] - sel[2][i] for i in ids]
            d = paired_difference(db, da)
            c = clustered_difference(db, da, [object_of(i) for i in ids])
            se = 100.0 * d["se"] if math.isfinite(d["se"]) else None
            se_obj = 100.0 * c["se"] if math.isfinite(c["se"]) else None
            judge = se_obj if se_obj is not None else se
            rel5 = {}
            for name, zz, ff in ((a, za, fa), (b, zb, fb)):
                g = paired_gain(
                    [p for p in zz["pairs"] if subset in ("all", p["subset"])],
                    [p for p in ff["pairs"] if subset in ("all", p["subset"])], THRESHOLDS[0],
                )  # fmt: skip
                rel5[name] = g["relative"]
            out.append(
                {
                    "instances": n,
                    "subset": subset,
                    "n": d["n"],
                    "gain": {a: ga["gain"], b: gb["gain"]},
                    "se": {a: ga["se"], b: gb["se"]},
                    "se_objects": {a: ga["se_objects"], b: gb["se_objects"]},
                    "difference": 100.0 * d["mean"],
                    "difference_se": se,
                    "difference_se_objects": se_obj,
                    "resolved": judge is not None and abs(100.0 * d["mean"]) > RESOLUTION_Z * judge,
                    "relative_at_5": rel5,
                    "paper_relative_at_5": {
                        name: _paper_relative(name, n, subset, THRESHOLDS[0]) for name in (a, b)
                    },
                }
            )
    return out


def adaptation_verdict(contrast: list[dict[str, Any]], a: str = "omniglue",
                       b: str = "superglue") -> str:  # fmt: skip
    """One plain sentence per subset at the largest #instances of :func:`adaptation_contrast`."""
    if not contrast:
        return (
            f"{label(a)} and {label(b)} were not both fine-tuned with the same #instances, so "
            "this sweep cannot say which adapts more readily."
        )
    n = max(c["instances"] for c in contrast)
    parts = []
    for c in contrast:
        if c["instances"] != n or c["subset"] == "all":
            continue
        diff = c["difference"]
        se = c.get("difference_se_objects") or c["difference_se"]
        sub = label_subset(c["subset"])
        gains = f"{label(a)} {c['gain'][a]:+.1f}, {label(b)} {c['gain'][b]:+.1f} points"
        if c["resolved"]:
            who = label(a) if diff > 0 else label(b)
            parts.append(
                f"{sub}: {who} gains more ({gains}; difference {diff:+.1f} +- {se:.1f}, "
                "resolved at 2 SE)"
            )
        else:
            parts.append(
                f"{sub}: no resolved difference ({gains}; difference {diff:+.1f} +- "
                f"{_f(se)}, below 2 SE)"
            )
    return f"At {n} instances, in the mean of acc@5/10/20 (rotation): " + "; ".join(parts) + "."


def resolution(
    results: dict[str, Any], gains: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """How many test pairs there are and what paired difference they resolve (at
    :data:`RESOLUTION_Z` standard errors, success rate :data:`RESOLUTION_P`, correlation
    :data:`RESOLUTION_RHO`), plus the pairs needed to resolve 5 and 10 points.

    ``gains``: :func:`compute_gains` of ``results`` when the caller has them already."""
    counts: dict[str, int] = {}
    if results["models"]:
        for p in results["models"][0]["pairs"]:
            counts[p["subset"]] = counts.get(p["subset"], 0) + 1
    counts = {s: counts[s] for s in subset_order(list(counts))}
    counts["all"] = sum(counts.values())
    kw = {"p": RESOLUTION_P, "rho": RESOLUTION_RHO, "z": RESOLUTION_Z}
    # The same from the measured paired SEs of this sweep's gains (median over models and
    # thresholds): SE scales as 1/sqrt(n), so n * (z SE / delta)^2 pairs resolve delta points.
    measured: dict[str, dict[str, float | int]] = {}
    gains = compute_gains(results) if gains is None else gains
    for s, n in counts.items():
        ses = [g["se"] for g in gains if g["subset"] == s and g["se"]]
        if n and ses:
            se = float(np.median(ses))
            measured[s] = {
                "median_se": se,
                "resolvable_points": RESOLUTION_Z * se,
                "pairs_needed_2": math.ceil(n * (RESOLUTION_Z * se / 2.0) ** 2),
            }
    return {
        "assumptions": kw,
        "pairs": counts,
        "resolvable_points": {s: resolvable_difference(n, **kw) for s, n in counts.items() if n},
        "pairs_needed": {str(d): pairs_needed(d, **kw) for d in (2, 5, 10)},
        "measured": measured,
    }


def _gain_of(gains: list[dict[str, Any]], key: str, subset: str, th: int) -> dict | None:
    for g in gains:
        if g["model"] == key and g["subset"] == subset and g["threshold"] == th:
            return g
    return None


def _f(v: Any, nd: int = 1, sign: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:+.{nd}f}" if sign else f"{v:.{nd}f}"


# ----------------------------------------------------------------------------- table.md
def _pct(v: Any) -> str:
    return "-" if v is None else f"{_f(v, 0, sign=True)}%"


def _model_name(m: dict[str, Any], results: dict[str, Any] | None = None) -> str:
    """A row's name that says what the model is: guidance, local features and where its
    weights come from (``model.origin``; a fine-tune is named by the base it starts from, the
    ``#train`` column says it was fine-tuned). Results written before the origin was recorded
    keep the bare matcher name."""
    if m["kind"] == "baseline":
        return f"{label(m['matcher'])} (reference)"
    origin = (m.get("model") or {}).get("origin")
    if origin and m["kind"] == "fine-tuned" and results is not None:
        zero = _zero_shot(results, m["matcher"])
        origin = ((zero or {}).get("model") or {}).get("origin") or origin
    return model_title(label(m["matcher"]), origin)


#: How view 1 was drawn (``render.camera.view1``; absent in sweeps made before the key).
VIEW1_TEXT = {
    "rotated": "view 1 = view 0 turned about a random axis through the object (its roll free)",
    "upright": "both views upright within {roll:g} deg of roll",
}


def _protocol_rows(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    conf = results["config"]
    cam, bg = conf["render"]["camera"], conf["render"]["background"]
    split = results["split"]
    ev = conf["eval"]
    tp = results["test_pairs"]
    per_inst = ", ".join(f"{label_subset(b)} {n}" for b, n in conf["data"]["pairs"].items())
    data = (
        f"{tp['objects']} held-out test objects of `{Path(results['meshes']).name}` "
        f"({split['how']}); {ev['pairs_per_object']} test pairs per object and subset "
        f"({tp['n']} pairs); {cam['width']}x{cam['height']} px, fov {cam['fov_deg']} deg, "
        f"{VIEW1_TEXT[cam.get('view1', 'rotated')].format(roll=cam['roll_deg'])}, "
        f"background `{bg['kind']}`; training pairs per instance: {per_inst}; "
        f"{len(split['val'])} validation objects"
    )
    feats, guid, kpts, steps = [], [], [], []
    seen = set()
    for m in results["models"]:
        ident = m["model"]["identity"].get("features", {})
        local = ident.get("local", {})
        name = f"{label(m['matcher'])}: {local.get('extractor', '?')}"
        if local.get("conf", {}).get("model"):
            name += f" ({local['conf']['model']})"
        if name not in seen:
            seen.add(name)
            feats.append(name)
            guid.append(f"{label(m['matcher'])}: {ident.get('guidance', '?')}")
            kpts.append(f"{label(m['matcher'])}: {local.get('conf', {}).get('max_keypoints', '?')}")
    tr = conf["train"]
    steps.append(
        f"{tr['steps']} steps, batch {tr['batch_size']}, lr {tr['lr']:g}, "
        f"best of validation every {tr['val_every']} steps by `{tr['best_metric']}`"
        if split["val"]
        else f"{tr['steps']} steps, batch {tr['batch_size']}, lr {tr['lr']:g}, best by train loss"
    )
    matchers = ", ".join(label(m) for m in results["matchers"])
    pose = results["estimator"] + f", threshold {ev['pose']['ransac_th_px']} px"
    return [
        ("data", data, PAPER_PROTOCOL["data"]),
        ("matchers", matchers, "OmniGlue, SuperGlue"),
        ("features", "; ".join(feats), PAPER_PROTOCOL["features"]),
        ("guidance", "; ".join(guid), PAPER_PROTOCOL["guidance"]),
        ("keypoints", "max per image: " + "; ".join(kpts), PAPER_PROTOCOL["keypoints"]),
        ("steps", "; ".join(steps), PAPER_PROTOCOL["steps"]),
        ("pose", pose, PAPER_PROTOCOL["pose"]),
    ]


def _paper_cell(matcher: str, n: int, subset: str, th: int) -> str:
    v = PAPER_FINETUNE[matcher][n][subset][th]
    if v is None:
        return "TODO"
    z = PAPER_FINETUNE[matcher][0][subset][th]
    if n and z:
        return f"{v:.1f} ({100.0 * (v - z) / z:+.0f}%)"
    return f"{v:.1f}"


def table_markdown(results: dict[str, Any]) -> str:
    """``table.md``: see the module docstring."""
    gains = compute_gains(results)
    cols = [s for s in ("hard", "easy") if s in _subsets(results)] or _subsets(results)
    res = resolution(results, gains)
    tp = results["test_pairs"]
    conf = results["config"]
    lines = [
        f"# Fine-tuning with few instances: `{Path(results['meshes']).name}`",
        "",
        f"Pose accuracy (%): share of test pairs whose rotation error is below 5 / 10 / 20 deg "
        f"(failures count as misses). {tp['n']} test pairs of {tp['objects']} held-out objects "
        f"({', '.join(f'{label_subset(s)} {n}' for s, n in tp['by_subset'].items())}); "
        f"background `{results['background']['kind']}`; pose estimator "
        f"`{results['estimator']}`. Every model is evaluated on the same pairs.",
        "",
        "Fine-tuned cells: accuracy, then (gain over the same model's zero-shot row in points "
        "+- object-clustered standard error, the pair-level SE named beside it; relative "
        "gain). The clustered SE treats each test object as one draw: pairs of one object are "
        "not independent. The paper's rows are its own numbers on its "
        "own data, not comparable cell by cell (see the protocol differences below).",
        "",
    ]
    head = ["Model", "#train inst."] + _subset_heads(cols, "acc")
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---", "---:"] + ["---:"] * (len(head) - 2)) + "|")
    for m in results["models"]:
        cells = [_model_name(m, results), "-" if m["instances"] is None else str(m["instances"])]
        for s in cols:
            summ = m["summary"]["subsets"].get(s, {})
            for t in THRESHOLDS:
                cell = _f(summ.get(f"acc@{t}"))
                g = _gain_of(gains, m["key"], s, t)
                if g is not None:
                    rel = "n/a" if g["relative"] is None else f"{g['relative']:+.0f}%"
                    cell += (f" ({_f(g['gain'], sign=True)} +- {_f(g['se_objects'])}, pair "
                             f"{_f(g['se'])}; {rel})")  # fmt: skip
                cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    for matcher, rows in PAPER_FINETUNE.items():
        for n in sorted(rows):
            cells = [f"**{label(matcher)} (paper)**", str(n)]
            for s in cols:
                for t in THRESHOLDS:
                    cells.append(_paper_cell(matcher, n, s, t) if s in rows[n] else "-")
            lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Paper rows: OmniGlue (Jiang et al., CVPR 2024, arXiv:2405.12979), Table 4 "
        "(SuperPoint + DINOv2 on GSO, trained on sneakers, tested on all 17 categories); "
        "(+N%) is the paper's relative gain over its zero-shot row.",
        "",
        "Max-error accuracy (%) of the same models on the same pairs: share of test pairs whose "
        "max(rotation, translation-direction error) is below 5 / 10 / 20 deg (the SuperGlue / "
        "LightGlue convention; the paper reports no such numbers for GSO):",
        "",
        *_accuracy_table(results, cols, "acc_max"),
        "",
        *photo_table_lines(results),
        *_adaptation_lines(results),
        *_match_lines(results),
        "## What the test set resolves",
        "",
        f"Gains are paired (the same test pairs before and after fine-tuning): the standard "
        f"error is that of the mean per-pair difference of 0/1 success. Assuming a success "
        f"rate of {res['assumptions']['p']:g} and a before/after correlation of "
        f"{res['assumptions']['rho']:g}, a difference is resolved at "
        f"{res['assumptions']['z']:g} standard errors when it exceeds:",
        "",
    ]
    for s, d in res["resolvable_points"].items():
        lines.append(f"- {label_subset(s)}: {res['pairs'][s]} pairs -> {d:.1f} points")
    need = res["pairs_needed"]
    lines += [
        f"- pairs needed per subset to resolve 10 points: {need['10']}; 5 points: {need['5']}; "
        f"2 points: {need['2']}",
    ]
    if res.get("measured"):
        lines += ["", "Measured on this sweep (median paired SE of the gains above):", ""]
        for s, m in res["measured"].items():
            lines.append(
                f"- {label_subset(s)}: SE {m['median_se']:.1f} points at {res['pairs'][s]} "
                f"pairs -> resolves {m['resolvable_points']:.1f} points; 2 points need "
                f"{m['pairs_needed_2']} pairs"
            )
    lines += [
        "",
        "## Protocol differences from the paper",
        "",
        "| | ours | paper |",
        "|---|---|---|",
    ]
    for aspect, ours, paper in _protocol_rows(results):
        lines.append(f"| {aspect} | {ours} | {paper} |")
    ft = [m for m in results["models"] if m["finetune"]]
    if ft:
        lines += [
            "",
            "## Fine-tunes",
            "",
            "Validation: each validated step's acc_mean on the validation pairs at the threshold "
            "the operating-point rule chose for it (in brackets); **bold**: the step kept as "
            "`best` (step 0: the base).",
            "",
            "| model | folder | steps | train objects | pairs | validation |",
            "|---|---|---:|---:|---:|---|",
        ]
        for m in ft:
            f = m["finetune"]
            lines.append(
                f"| {m['key']} | `{f['folder']}` | {f['steps']} | {len(f['train_ids'])} | "
                f"{_f(f.get('train_pairs'), 0)} | {_validation_cell(f)} |"
            )
    files = results.get("viz", {}).get("files", {})
    lines += ["", "## Pictures", ""]
    lines.append(
        "Per-category breakdown: [categories.md](categories.md). Accuracy against #instances: "
        "![gains](gains.png)"
    )
    if files:
        lines += ["", "Same test pairs before and after fine-tuning (green: correct by the depth "
                  "GT, red: wrong; uncertain GT not drawn):", ""]  # fmt: skip
        for name, v in files.items():
            lines.append(f"- [{name}]({name}): {v['matcher']}, {v['subset']} pair `{v['pair_id']}`")
    missing = results.get("viz", {}).get("missing", [])
    if missing:
        lines += ["", f"Not here: {', '.join(missing)} (merged from a sweep whose folder no "
                  "longer held them)."]  # fmt: skip
    seeds = f"`data.seed={conf['data']['seed']}`, `sweep.seed={conf['sweep']['seed']}`"
    lines += ["", f"Seeds: {seeds}; every number and the full config are in results.json and "
              "results.csv.", ""]  # fmt: skip
    return "\n".join(lines)


def photo_view(results: dict[str, Any]) -> dict[str, Any] | None:
    """``results`` as scored on posed photos (``adapt sweep --photos``): the models that have
    photo rows, each with its ``pairs``, ``summary`` and ``protocol`` of the photos; None
    without photo rows."""
    models = [m for m in results["models"] if m.get("photos")]
    if not models:
        return None
    return {
        **results,
        "models": [
            {**m, "pairs": m["photos"]["pairs"], "summary": m["photos"]["summary"],
             "protocol": m["photos"]["protocol"]}
            for m in models
        ],
    }  # fmt: skip


def photo_table_lines(results: dict[str, Any]) -> list[str]:
    """The section of ``table.md`` on posed photos: per model rot acc @5/10/20 per subset and
    the mean gain over its zero-shot row, +- the object-clustered SE (the pair SE beside it)."""
    view = photo_view(results)
    if view is None:
        return []
    info = results.get("photos") or {}
    cols = [s for s in ("hard", "easy") if s in _subsets(view)] or _subsets(view)
    gains = {(g["model"], g["subset"]): g for g in mean_gains(view)}
    counts = ", ".join(f"{label_subset(s)} {n}" for s, n in (info.get("by_subset") or {}).items())
    lines = [
        "## On posed photos",
        "",
        f"The same models on {info.get('n', '?')} pairs of real photos ({counts}) of "
        f"{len(info.get('objects') or [])} objects (`{info.get('path')}`: "
        f"{', '.join(info.get('objects') or [])}), posed by their COLMAP models; rotation "
        "accuracy (%) at 5 / 10 / 20 deg. Mean gain: the gain in the mean of the three over "
        "the same model's zero-shot row on the same photo pairs, points +- object-clustered SE "
        "(pair SE in brackets; pairs of one object are not independent). The photos choose "
        "nothing: every threshold and kept step is the one chosen on the validation objects.",
        "",
    ]
    head = (
        ["Model", "#train inst."]
        + _subset_heads(cols, "acc")
        + [f"mean gain {label_subset(s)}" for s in cols]
    )
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---", "---:"] + ["---:"] * (len(head) - 2)) + "|")
    for m in view["models"]:
        cells = [_model_name(m, view), "-" if m["instances"] is None else str(m["instances"])]
        for s in cols:
            summ = m["summary"]["subsets"].get(s, {})
            cells += [_f(summ.get(f"acc@{t}")) for t in THRESHOLDS]
        for s in cols:
            g = gains.get((m["key"], s))
            cells.append(
                "" if g is None
                else f"{_f(g['gain'], sign=True)} +- {_f(g['se_objects'])} ({_f(g['se'])})"
            )  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def _validation_cell(finetune: dict[str, Any]) -> str:
    """``0: 41.1 (0.01) · **400: 42.2 (0.01)** · 600: 40.6 (0.01)`` of a fine-tune entry
    (results written before its ``validation`` list: the kept step only)."""
    kept = (finetune.get("best") or {}).get("step")
    rows = finetune.get("validation") or []
    if not rows:
        return "" if kept is None else f"kept step {kept}"
    cells = []
    for v in rows:
        th = "" if v.get("threshold") is None else f" ({v['threshold']:g})"
        text = f"{v['step']}: {_f(v.get('acc_mean'), 1)}{th}"
        cells.append(f"**{text}**" if v["step"] == kept else text)
    return " · ".join(cells)


def _adaptation_lines(results: dict[str, Any]) -> list[str]:
    """table.md's section on the mean gains, the do-no-harm check and OG against SG."""
    mg = mean_gains(results)
    if not mg:
        return []
    lines = [
        "## Mean gains and harm",
        "",
        "Gain in the mean of rot acc@5/10/20 over the same model's zero-shot row (points +- "
        "object-clustered SE; pair SE in brackets; relative to the zero-shot mean); resolved: "
        "beyond 2 object-clustered SE. 'below zero-shot' lists the thresholds whose cell is "
        "lower than zero-shot by more than one object-clustered SE.",
        "",
        "| model | subset | zero-shot mean | gain | relative | resolved (2 SE) | below zero-shot |",
        "|---|---|---:|---|---:|---|---|",
    ]
    for g in mg:
        below = ", ".join(f"@{t}" for t in g["below_zero_shot"]) or "none"
        lines.append(
            f"| {g['model']} | {label_subset(g['subset'])} | {_f(g['acc_zero_shot'])} | "
            f"{_f(g['gain'], sign=True)} +- {_f(g['se_objects'])} ({_f(g['se'])}) | "
            f"{_pct(g['relative'])} | {'yes' if g['resolved'] else 'no'} | {below} |"
        )
    contrast = adaptation_contrast(results, mean=mg)
    swept = {m["matcher"] for m in results["models"] if m["kind"] == "fine-tuned"}
    if not {"omniglue", "superglue"} <= swept:
        return lines + [""]
    lines += ["", "## Does OmniGlue adapt more readily than SuperGlue?", ""]
    if contrast:
        lines += [
            "Difference of the two mean gains (OmniGlue - SuperGlue, points +- object-clustered "
            "SE over the same test pairs), and the relative gains at 5 deg beside the paper's:",
            "",
            "| #train | subset | OmniGlue gain | SuperGlue gain | difference | rel. @5 OG / SG "
            "| paper rel. @5 OG / SG |",
            "|---:|---|---|---|---|---|---|",
        ]
        for c in contrast:
            og, sg = "omniglue", "superglue"
            lines.append(
                f"| {c['instances']} | {label_subset(c['subset'])} | "
                f"{_f(c['gain'][og], sign=True)} +- {_f(c['se_objects'][og])} | "
                f"{_f(c['gain'][sg], sign=True)} +- {_f(c['se_objects'][sg])} | "
                f"{_f(c['difference'], sign=True)} +- {_f(c['difference_se_objects'])} | "
                f"{_pct(c['relative_at_5'][og])} / {_pct(c['relative_at_5'][sg])} | "
                f"{_pct(c['paper_relative_at_5'][og])} / {_pct(c['paper_relative_at_5'][sg])} |"
            )
        lines.append("")
    lines += [adaptation_verdict(contrast), ""]
    return lines


def _match_lines(results: dict[str, Any]) -> list[str]:
    """table.md's section on the matches behind the poses (:func:`match_changes`)."""
    changes = [c for c in match_changes(results) if c["subset"] != "all"]
    if not changes:
        return []
    lines = [
        "## Matches behind the poses",
        "",
        "Match precision and recall (%) against the depth labels, pooled over the subset's "
        "pairs, at each model's operating point; correct matches per pair (mean) and, for a "
        "fine-tuned model, its change over the zero-shot row (+- paired SE over the same "
        "pairs). More correct matches need not move the pose accuracy: compare these with the "
        "gains above.",
        "",
        "| model | subset | precision | recall | correct / pair | change |",
        "|---|---|---:|---:|---:|---|",
    ]
    for c in changes:
        change = "-" if c["change"] is None else f"{_f(c['change'], sign=True)} +- {_f(c['se'])}"
        lines.append(
            f"| {c['model']} | {label_subset(c['subset'])} | {_f(c['precision'])} | "
            f"{_f(c['recall'])} | {_f(c['correct'])} | {change} |"
        )
    return lines + [""]


def label_subset(s: str) -> str:
    return {"hard": "Hard", "easy": "Easy", "all": "All"}.get(s, s)


def _subset_heads(subsets: list[str], metric: str) -> list[str]:
    """Column headings ``Hard rot acc@5`` ... of ``metric`` (a summary key before ``@``) per
    subset and threshold."""
    return [
        f"{label_subset(s)} {metric_heading(f'{metric}@{t}')}" for s in subsets for t in THRESHOLDS
    ]


def _accuracy_table(results: dict[str, Any], subsets: list[str], metric: str) -> list[str]:
    """Markdown lines of a table of one summary metric (``acc_max`` ...): one row per model,
    a column per subset and threshold, no gains."""
    head = ["Model", "#train inst.", *_subset_heads(subsets, metric)]
    lines = ["| " + " | ".join(head) + " |"]
    lines.append("|" + "|".join(["---", "---:"] + ["---:"] * (len(head) - 2)) + "|")
    for m in results["models"]:
        cells = [_model_name(m, results), "-" if m["instances"] is None else str(m["instances"])]
        for s in subsets:
            summ = m["summary"]["subsets"].get(s, {})
            cells += [_f(summ.get(f"{metric}@{t}")) for t in THRESHOLDS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------- categories.md
def categories_markdown(results: dict[str, Any]) -> str:
    """``categories.md``: rotation and max-error accuracy @5/10/20 per category and model, Hard
    and Easy."""
    subsets = _subsets(results)
    cats = sorted({p["category"] for m in results["models"] for p in m["pairs"]})
    lines = [
        "# Per-category pose accuracy (%)",
        "",
        "rot acc: rotation error below 5 / 10 / 20 deg (the paper's metric); max(R,t) acc: "
        "max(rotation, translation-direction error) below them; n = test pairs of that "
        "category and subset.",
        "",
    ]
    head = ["Category", "Model", "#train inst."]
    for s in subsets:
        head += [f"{label_subset(s)} n", *_subset_heads([s], "acc"), *_subset_heads([s], "acc_max")]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---", "---", "---:"] + ["---:"] * (len(head) - 3)) + "|")
    for c in cats:
        for m in results["models"]:
            cells = [
                c,
                _model_name(m, results),
                "-" if m["instances"] is None else str(m["instances"]),
            ]
            for s in subsets:
                summ = m["summary"]["categories"].get(s, {}).get(c)
                if summ is None:
                    cells += ["0"] + ["-"] * 2 * len(THRESHOLDS)
                    continue
                cells.append(str(summ["n_pairs"]))
                cells += [_f(summ.get(f"{k}@{t}")) for k in ("acc", "acc_max") for t in THRESHOLDS]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- results.csv
CSV_METRICS = (
    [f"acc@{t}" for t in THRESHOLDS]
    + [f"acc_max@{t}" for t in THRESHOLDS]
    + [f"auc@{t}" for t in THRESHOLDS]
    + ["precision", "recall", "failures", "near_identity", "mean_matches"]
)


def csv_rows(results: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per model x subset (and ``all``) x category (and ``all``)."""
    gains = compute_gains(results)
    conf = results["config"]
    rows = []
    for m in results["models"]:
        summ = m["summary"]
        groups = [("all", "all", summ["all"])]
        for s in subset_order(list(summ["subsets"])):
            groups.append((s, "all", summ["subsets"][s]))
            groups += [(s, c, v) for c, v in summ["categories"][s].items()]
        ft = m["finetune"] or {}
        for s, c, v in groups:
            row: dict[str, Any] = {
                "model": m["key"],
                "matcher": m["matcher"],
                "kind": m["kind"],
                "instances": "" if m["instances"] is None else m["instances"],
                "subset": s,
                "category": c,
                "n_pairs": v.get("n_pairs", 0),
            }
            row.update({k: v.get(k) for k in CSV_METRICS})
            for t in THRESHOLDS:
                g = _gain_of(gains, m["key"], s, t) if c == "all" else None
                row[f"gain@{t}"] = None if g is None else g["gain"]
                row[f"gain_se@{t}"] = None if g is None else g["se"]
                row[f"rel_gain@{t}"] = None if g is None else g["relative"]
            row.update(
                {
                    "ckpt": ft.get("folder", m["model"]["name"]),
                    "recipe_hash": ft.get("recipe_hash", ""),
                    "steps": ft.get("steps", ""),
                    "train_ids": " ".join(ft.get("train_ids", [])),
                    "extractor": m["model"]["identity"]
                    .get("features", {})
                    .get("local", {})
                    .get("extractor", ""),
                    "background": results["background"]["kind"],
                    "estimator": results["estimator"],
                    "pairs_per_object": conf["eval"]["pairs_per_object"],
                }
            )
            rows.append(row)
    return rows


def results_csv(results: dict[str, Any]) -> str:
    rows = csv_rows(results)
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else (f"{v:.6g}" if isinstance(v, float) else v)
                        for k, v in r.items()})  # fmt: skip
    return buf.getvalue()


# ----------------------------------------------------------------------------- gains.png
def plot_gains(results: dict[str, Any], path: str | Path) -> Path:
    """Accuracy against #instances: one panel per subset, a line per matcher and threshold,
    error bars = binomial standard error; baselines as horizontal dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    subsets = [s for s in ("hard", "easy") if s in _subsets(results)] or _subsets(results)
    fig, axes = plt.subplots(1, len(subsets), figsize=(5.2 * len(subsets), 4.0), squeeze=False)
    styles = {5: ":", 10: "--", 20: "-"}
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    matchers = list(dict.fromkeys(m["matcher"] for m in results["models"]))
    for ax, s in zip(axes[0], subsets):
        for ci, matcher in enumerate(matchers):
            ms = [m for m in results["models"] if m["matcher"] == matcher]
            color = colors[ci % len(colors)]
            for t in THRESHOLDS:
                accs, ses, xs = [], [], []
                for m in ms:
                    summ = m["summary"]["subsets"].get(s, {})
                    a, n = summ.get(f"acc@{t}"), summ.get("n_pairs", 0)
                    if a is None or not n:
                        continue
                    accs.append(a)
                    ses.append(100.0 * math.sqrt(a / 100 * (1 - a / 100) / n))
                    xs.append(m["instances"])
                name = f"{label(matcher)} @{t}"
                if ms and ms[0]["kind"] == "baseline":
                    if accs:
                        ax.axhline(accs[0], color=color, ls=styles[t], lw=1, label=name)
                    continue
                if xs:
                    ax.errorbar(xs, accs, yerr=ses, color=color, ls=styles[t], marker="o",
                                ms=3, capsize=2, label=name)  # fmt: skip
        ax.set_title(f"{label_subset(s)}")
        ax.set_xlabel("# training instances")
        ax.set_ylabel("pose accuracy (%, rotation error)")
        ax.set_xticks(results["instances"])
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- entry
def write_report(folder: str | Path) -> list[Path]:
    """Rebuild table.md, categories.md, results.csv and gains.png from ``folder/results.json``.

    Summaries are recomputed from the per-pair outcomes, so the report depends on nothing but
    those outcomes and the recorded config.
    """
    from synth.dataset import atomic_write_bytes

    folder = Path(folder)
    results = load_results(folder)
    for m in results["models"]:
        m["summary"] = json.loads(dump_json(summarise(restore_pairs(m["pairs"]))))
        if m.get("photos"):
            m["photos"]["summary"] = json.loads(
                dump_json(summarise(restore_pairs(m["photos"]["pairs"])))
            )
    written = []
    for name, text in (
        ("table.md", table_markdown(results)),
        ("categories.md", categories_markdown(results)),
        ("results.csv", results_csv(results)),
    ):
        atomic_write_bytes(folder / name, text.encode())
        written.append(folder / name)
    written.append(plot_gains(results, folder / "gains.png"))
    return written
