"""Paired comparison of evaluation results: ``adapt compare REF RUN [RUN ...]``.

Every source is an ``adapt eval`` output (its folder or its ``results.json``) or an
``adapt sweep`` folder (each of its models becomes one run, named by its key, e.g.
``lightglue-n10``); ``NAME=PATH`` names a run. The first run is the reference unless ``--ref``
names another. Each run is compared with the reference on the test pairs both hold:

- accuracy @5/10/20 deg per subset (Easy, Hard, all) on the rotation error (``adapt eval``'s
  ``acc@T``, the paper's metric; the gains are of this one) and on max(rotation,
  translation-direction error) (``acc_max@T``);
- the paired gain in points with its pair standard error (:func:`paired_difference`), and for
  the mean over the thresholds also the object-clustered SE and how many objects got better or
  worse (:func:`clustered_difference`): pairs of one object are not independent;
- failures and match precision.

Runs must have been evaluated under the same protocol (:mod:`adapt.core.protocol`: features and
keypoint count, operating point, pose estimator and backend, labels, test-set render spec) and
on the same pairs (by subset and pair id). Otherwise the comparison stops and names the fields
that differ (``--allow FIELD`` accepts a difference knowingly); ``--common`` compares on the
shared pairs when only the pair *sets* differ (e.g. one run evaluated more pairs per object).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adapt.core.protocol import protocol_differences, recorded_protocol
from adapt.evaluation.evaluate import THRESHOLDS
from adapt.evaluation.metrics import clustered_difference, paired_difference
from adapt.jobs.evaluate import RESULTS_FORMAT as EVAL_FORMAT
from adapt.jobs.evaluate import restore_pairs, row_key, subset_order
from adapt.studies.report import paired_gain, success_by_pair
from adapt.studies.sweep import RESULTS_FORMAT as SWEEP_FORMAT
from synth.dataset import json_file, read_json


class CompareError(ValueError):
    """The runs cannot be compared (missing file, other format, other test set)."""


@dataclass
class EvalRun:
    """The per-pair results of one model on one test set.

    Attributes:
        name: label in the table.
        source: the results.json it came from.
        pairs: per-pair rows (``subset``, ``pair_id``, ``mesh_id``, ``rot_err``, ...).
        protocol: how it was scored (:func:`adapt.core.protocol.recorded_protocol`), compared
            between runs.
    """

    name: str
    source: Path
    pairs: list[dict[str, Any]]
    protocol: dict[str, Any]


def load_runs(spec: str) -> list[EvalRun]:
    """The runs of one source: ``[NAME=]PATH``, PATH an eval folder, its results.json, or a
    sweep folder.

    Raises:
        CompareError: no results.json there, or not an eval / sweep result.
    """
    name, sep, raw = spec.partition("=")
    if not sep:
        name, raw = "", spec
    if not raw:
        raise CompareError(f"{spec!r}: no path after '='; give NAME=PATH, e.g. zero=report/zero")
    path = Path(raw)
    file = json_file(path / "results.json" if path.is_dir() else path)
    if file is None:
        raise CompareError(
            f"{raw}: no results.json; give an `adapt eval --out` folder, its results.json, or "
            "an `adapt sweep --out` folder"
        )
    try:
        results = read_json(file)
    except (json.JSONDecodeError, OSError, EOFError) as e:
        raise CompareError(f"{file}: not JSON ({e})") from e
    fmt = results.get("format")
    if fmt == EVAL_FORMAT:
        label = name or (str(path) if path.is_dir() else str(path.parent))
        return [EvalRun(label, file, results["pairs"], recorded_protocol(results))]
    if fmt == SWEEP_FORMAT:
        prefix = f"{name}:" if name else ""
        return [
            EvalRun(prefix + m["key"], file, m["pairs"], recorded_protocol(results, m))
            for m in results["models"]
        ]
    raise CompareError(f"{file}: format {fmt!r} is neither {EVAL_FORMAT!r} nor {SWEEP_FORMAT!r}")


#: Protocol fields that only size the pair set: with ``--common`` the shared pairs are compared
#: (pair k of an object is the same render for any count), so they may differ.
PAIR_COUNT_FIELDS = ("test_set.pairs_per_object",)


def _check_comparable(ref: EvalRun, run: EvalRun, common: bool, allow: Sequence[str] = ()) -> None:
    allow = list(allow) + (list(PAIR_COUNT_FIELDS) if common else [])
    diffs = protocol_differences(ref.protocol, run.protocol, allow)
    if diffs:
        shown = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
        raise CompareError(
            f"{run.name} and {ref.name} were evaluated under different protocols ({shown}); "
            "rerun `adapt eval` with the same recipe and eval settings (e.g. the same "
            "eval.match_threshold), or pass --allow FIELD to compare across that field"
        )
    a, b = {row_key(p) for p in ref.pairs}, {row_key(p) for p in run.pairs}
    if a != b and not common:
        raise CompareError(
            f"{run.name} has {len(b)} test pairs and {ref.name} {len(a)}, {len(a & b)} shared; "
            "evaluate both on the same objects and pairs per object, or pass --common to "
            "compare on the shared pairs"
        )
    if not a & b:
        raise CompareError(f"{run.name} and {ref.name} share no test pair")


def _subset_rows(pairs: list[dict[str, Any]], subset: str, keys: set[str]) -> list[dict]:
    return [p for p in pairs if subset in ("all", p["subset"]) and row_key(p) in keys]


def _accuracy(rows: list[dict[str, Any]], th: float, error: str = "rot_err") -> float:
    """% of ``rows`` whose ``error`` (``rot_err`` or ``max_err``, deg) is below ``th`` deg."""
    return 100.0 * float(np.mean([p[error] < th for p in rows])) if rows else math.nan


def _failures_precision(rows: list[dict[str, Any]]) -> tuple[int, float]:
    failures = sum(bool(p.get("failed")) for p in rows)
    pred = sum(int(p.get("n_predicted") or 0) for p in rows)
    corr = sum(int(p.get("n_correct") or 0) for p in rows)
    return failures, (100.0 * corr / pred if pred else math.nan)


def precision_by_object(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Pooled match precision (%) of each object's pairs (correct / predicted matches against the
    depth labels); objects without a labelled prediction are left out (photos have no labels)."""
    pred: dict[str, int] = {}
    corr: dict[str, int] = {}
    for p in rows:
        if p.get("n_correct") is None:
            continue
        obj = p.get("mesh_id", p["pair_id"])
        pred[obj] = pred.get(obj, 0) + int(p.get("n_predicted") or 0)
        corr[obj] = corr.get(obj, 0) + int(p["n_correct"])
    return {o: 100.0 * corr[o] / pred[o] for o in pred if pred[o]}


def precision_gain(before: list[dict[str, Any]], after: list[dict[str, Any]]) -> dict[str, Any]:
    """The change of match precision, object by object: ``gain`` (mean over the objects both
    runs have, in points), ``se`` (its SE across objects, each object one draw; None for fewer
    than two), ``objects``, ``better``, ``worse``."""
    a, b = precision_by_object(before), precision_by_object(after)
    common = sorted(set(a) & set(b))
    d = np.array([b[o] - a[o] for o in common], dtype=np.float64)
    if d.size == 0:
        return {"gain": None, "se": None, "objects": 0, "better": 0, "worse": 0}
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else None
    return {"gain": float(d.mean()), "se": se, "objects": int(d.size),
            "better": int((d > 0).sum()), "worse": int((d < 0).sum())}  # fmt: skip


def compare_runs(
    runs: list[EvalRun], ref: str | None = None, common: bool = False, allow: Sequence[str] = ()
) -> dict[str, Any]:
    """Compare every run with the reference run.

    Args:
        runs: at least two runs.
        ref: the reference's name (default: the first run).
        common: compare on the shared pairs when the pair sets differ.
        allow: protocol fields (dotted prefixes, e.g. ``operating_point``) that may differ.

    Returns:
        ``{"reference": name, "thresholds": [...], "rows": [...]}``; one row per run and subset
        (the subsets of the reference, then ``all``) with ``n``, ``acc`` (list over thresholds,
        rotation error) and ``acc_max`` (the same on max(rotation, translation-direction error)),
        ``gain`` / ``se`` (lists, points; ``None`` for the reference), ``mean_gain`` with
        ``mean_se`` (pair SE of the mean over thresholds), ``object_se``, ``objects_better``,
        ``objects_worse``, ``failures`` and ``precision`` (%).

    Raises:
        CompareError: fewer than two runs, an unknown or ambiguous ``ref``, or runs on
            different test sets.
    """
    if len(runs) < 2:
        raise CompareError("give at least two runs to compare (the first is the reference)")
    names = [r.name for r in runs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise CompareError(f"runs named twice: {dupes}; name them with NAME=PATH")
    if ref is None:
        reference = runs[0]
    else:
        matching = [r for r in runs if r.name == ref]
        if not matching:
            raise CompareError(f"--ref {ref!r} is none of the runs: {names}")
        reference = matching[0]
    for run in runs:
        if run is not reference:
            _check_comparable(reference, run, common, allow)
    keys = {row_key(p) for p in reference.pairs}
    for run in runs:
        keys &= {row_key(p) for p in run.pairs}
    subsets = [*subset_order(sorted({p["subset"] for p in reference.pairs})), "all"]

    rows = []
    for run in [reference, *[r for r in runs if r is not reference]]:
        for subset in subsets:
            mine = restore_pairs(_subset_rows(run.pairs, subset, keys))
            theirs = restore_pairs(_subset_rows(reference.pairs, subset, keys))
            failures, precision = _failures_precision(mine)
            row: dict[str, Any] = {
                "run": run.name,
                "subset": subset,
                "n": len(mine),
                "acc": [_accuracy(mine, th) for th in THRESHOLDS],
                "acc_max": [_accuracy(mine, th, "max_err") for th in THRESHOLDS],
                "failures": failures,
                "precision": precision,
            }
            if run is not reference:
                gains = [paired_gain(theirs, mine, th) for th in THRESHOLDS]
                row["gain"] = [g["gain"] for g in gains]
                row["se"] = [g["se"] for g in gains]
                # per pair: the share of the thresholds it meets, for the mean over thresholds
                objects = {row_key(p): p.get("mesh_id", p["pair_id"]) for p in mine}
                ids = sorted(objects)
                b = [success_by_pair(mine, th) for th in THRESHOLDS]
                a = [success_by_pair(theirs, th) for th in THRESHOLDS]
                mean_b = [float(np.mean([s[i] for s in b])) for i in ids]
                mean_a = [float(np.mean([s[i] for s in a])) for i in ids]
                c = clustered_difference(mean_a, mean_b, [objects[i] for i in ids])
                se = paired_difference(mean_a, mean_b)["se"]
                row["mean_gain"] = 100.0 * c["mean"]
                row["mean_se"] = 100.0 * se if math.isfinite(se) else None
                row["object_se"] = 100.0 * c["se"] if math.isfinite(c["se"]) else None
                row["objects_better"], row["objects_worse"] = c["better"], c["worse"]
                row["objects"] = c["clusters"]
                row["precision_gain"] = precision_gain(theirs, mine)
            rows.append(row)
    return {
        "reference": reference.name,
        "thresholds": list(THRESHOLDS),
        "rows": rows,
        "allowed": list(allow),
    }


def _num(v: float | None, sign: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:+.1f}" if sign else f"{v:.1f}"


def compare_markdown(result: dict[str, Any]) -> str:
    """The comparison as a Markdown table (one row per run and subset)."""
    ths = "/".join(str(t) for t in result["thresholds"])
    lines = [
        f"Reference: **{result['reference']}**. rot acc = % of pairs with rotation error below "
        f"{ths} deg (the paper's metric), max(R,t) acc = the same on max(rotation, translation-"
        "direction error); gains (of rot acc) are paired (same pairs), in points, with the pair "
        "standard error; "
        "the mean over the thresholds also gives the object-clustered SE and the objects that "
        "got better / worse; precision = pooled match precision against the depth labels, "
        "its gain the mean over objects with the SE across them."
        + (
            f" Protocol fields allowed to differ: {', '.join(result['allowed'])}."
            if result.get("allowed")
            else ""
        ),
        "",
        f"| run | subset | pairs | rot acc@{ths} | max(R,t) acc@{ths} | rot gain @{ths} (SE) "
        "| mean gain (pair SE, object SE) | objects +/- | failures | precision (gain, SE) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        acc = " / ".join(_num(a) for a in r["acc"])
        acc_max = " / ".join(_num(a) for a in r["acc_max"])
        if "gain" in r:
            gain = " / ".join(f"{_num(g, True)} ({_num(s)})" for g, s in zip(r["gain"], r["se"]))
            mean = f"{_num(r['mean_gain'], True)} ({_num(r['mean_se'])}, {_num(r['object_se'])})"
            objects = f"{r['objects_better']} / {r['objects_worse']} of {r['objects']}"
        else:
            gain, mean, objects = "reference", "", ""
        precision = _num(r["precision"])
        pg = r.get("precision_gain") or {}
        if pg.get("gain") is not None:
            precision += f" ({_num(pg['gain'], True)}, {_num(pg['se'])})"
        lines.append(
            f"| {r['run']} | {r['subset']} | {r['n']} | {acc} | {acc_max} | {gain} | {mean} | "
            f"{objects} | {r['failures']} | {precision} |"
        )
    return "\n".join(lines) + "\n"
