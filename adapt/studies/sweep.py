"""``adapt sweep``: the paper's fine-tuning table on our data.

For every matcher in ``sweep.matchers`` and every count in ``sweep.instances``, fine-tune on that
many training objects (0 = the base weights as they are), evaluate every model on the same test
pairs of held-out objects, and write the report (:mod:`adapt.studies.report`).

The split is fixed and shared: test objects are ``sweep.test_ids`` or a ``sweep.test_fraction``
of the loadable objects (by ``sweep.seed``); the rest is the pool. The last
``data.val_instances`` objects of the (seeded) pool order are the validation objects of every
fine-tune; training instances are the first N of the remaining pool order, so the training sets
are nested (the 10 objects are among the 20, which are among the 30).

Layout of the sweep folder (``--out``)::

    runs/<matcher>-n<N>-<recipe hash>/   fine-tuning checkpoint folders (adapt finetune layout)
    evals/<model>.json                   per-model evaluation, keyed by model and test pairs
    evals/<model>.photos.json            the same on posed photos (``--photos DIR``)
    results.json                         every per-pair outcome, summary, gain, split and config
    table.md categories.md results.csv gains.png   rebuilt from results.json (adapt report)
    matches_<matcher>_<subset>_<j>.png   the same test pairs before / after fine-tuning

Reruns reuse cached renders and features, skip a fine-tune whose folder holds a finished
checkpoint of the same recipe (a partial one is resumed) and reuse cached evaluations, so an
interrupted sweep resumes where it stopped.
"""

from __future__ import annotations

import datetime
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.evaluate import (
    BASELINE_MATCHERS,
    FeatureBank,
    dump_json,
    evaluate_model,
    features_cache_dir,
    fixed_match_threshold,
    load_eval_model,
    model_protocol,
    record_key,
    render_test_sets,
    row_key,
    scan_loadable,
    stable_hash,
    subset_order,
    summarise,
    validate_threshold,
    write_json,
)
from adapt.jobs.recipe import (
    RUN_IRRELEVANT,
    drop_legacy_values,
    eval_schema,
    finetune_part,
    recipe_schema,
    retarget,
)
from adapt.pairs.rendered import MatchingPairs
from adapt.training.engine import SELECTION_KEYS
from adapt.training.lock import run_lock
from adapt.training.metrics_log import validation_history
from synth.config import merge
from synth.gt import KeypointLabeler
from synth.outputs import check_output_dir

log = logging.getLogger("adapt.studies.sweep")

RESULTS_FORMAT = "omniglue-adapt-sweep"
RESULTS_VERSION = 1


#: Trainer keys that choose which validated step is ``best`` (the engine's ``SELECTION_KEYS``):
#: with ``train.keep_validated`` they are left out of a fine-tune's identity too, and a change
#: re-chooses among the kept weights.
RESELECTABLE = SELECTION_KEYS


class SweepError(RuntimeError):
    """Bad sweep input or an inconsistent sweep folder, detected before long work."""


# ----------------------------------------------------------------------------- split
@dataclass
class Split:
    """The objects' roles, disjoint by construction: test objects, validation objects (the
    checkpoint and the operating point), tuning objects (recipe choices) and the ordered
    training pool (nested prefixes)."""

    test: list[str]
    val: list[str]
    train_pool: list[str]
    how: str
    tune: list[str] = field(default_factory=list)

    def train_ids(self, n: int) -> list[str]:
        return self.train_pool[:n]

    def to_json(self, instances: list[int]) -> dict[str, Any]:
        return {
            "how": self.how,
            "test": self.test,
            "val": self.val,
            "tune": self.tune,
            "train_pool": self.train_pool,
            "train": {str(n): self.train_ids(n) for n in instances},
        }

    def check_disjoint(self) -> None:
        roles = {"test": self.test, "val": self.val, "tune": self.tune, "pool": self.train_pool}
        seen: dict[str, str] = {}
        for role, ids in roles.items():
            for i in ids:
                if i in seen:
                    raise SweepError(f"object {i} is both a {seen[i]} and a {role} object")
                seen[i] = role


def split_objects(
    mesh_ids: list[str],
    conf: dict[str, Any],
    categories: dict[str, str] | None = None,
    max_instances: int | None = None,
) -> Split:
    """The fixed split of a sweep (see the module docstring); deterministic by ``sweep.seed``.

    Args:
        mesh_ids: the loadable objects.
        categories: mesh id -> category (needed by ``sweep.train_category``).
        max_instances: the largest fine-tune, which the training pool must cover; the
            tuning objects are taken from what it leaves (``sweep.tune_instances``; None:
            unknown, no tuning objects unless ``sweep.tune_instances`` asks for them).
    """
    sw, data = conf["sweep"], conf["data"]
    ids = sorted(mesh_ids)
    rng = np.random.default_rng(int(sw["seed"]))
    if sw["train_category"] is not None:
        cat = sw["train_category"]
        if sw["test_ids"] is not None:
            raise SweepError("sweep.train_category and sweep.test_ids exclude each other")
        cats = categories or {}
        inside = [i for i in ids if cats.get(i) == cat]
        if not inside:
            found = ", ".join(sorted(set(cats.values()))[:12]) or "none"
            raise SweepError(
                f"sweep.train_category {cat!r}: no loadable object of that category "
                f"(categories: {found})"
            )
        test = [i for i in ids if cats.get(i) != cat]
        if not test:
            raise SweepError(
                f"sweep.train_category {cat!r}: every object is of that category, so no other "
                "category is left to test on"
            )
        rest = [inside[j] for j in rng.permutation(len(inside))]
        how = f"train on category {cat!r} ({len(inside)} objects), test on the other categories"
    elif sw["test_ids"] is not None:
        test = list(sw["test_ids"])
        missing = [i for i in test if i not in set(ids)]
        if missing:
            raise SweepError(f"sweep.test_ids not found under --meshes: {', '.join(missing[:5])}")
        rest = [i for i in ids if i not in set(test)]
        rest = [rest[j] for j in rng.permutation(len(rest))]
        how = "sweep.test_ids"
    else:
        frac = float(sw["test_fraction"])
        if not 0.0 < frac < 1.0:
            raise SweepError(f"sweep.test_fraction must be in (0, 1), got {frac}")
        order = [ids[j] for j in rng.permutation(len(ids))]
        n_test = min(max(1, round(frac * len(ids))), len(ids) - 1)
        if n_test < 1:
            raise SweepError(f"only {len(ids)} loadable object(s): cannot split into test and pool")
        test, rest = sorted(order[:n_test]), order[n_test:]
        how = f"sweep.test_fraction={frac:g} of {len(ids)} objects, seed {sw['seed']}"
    if data["val_ids"] is not None:
        val = list(data["val_ids"])
        # checked before any work: an unknown one would fail later, not naming data.val_ids
        missing = [i for i in val if i not in set(ids)]
        if missing:
            raise SweepError(
                f"data.val_ids not found among the loadable objects under --meshes"
                f"{' of data.category' if data['category'] is not None else ''}: "
                f"{', '.join(map(str, missing[:5]))}; mesh ids are paths under --meshes, "
                f"e.g. {ids[0] if ids else 'box/box_000'}"
            )
        clash = sorted(set(val) & set(test))
        if clash:
            raise SweepError(f"data.val_ids overlap the test objects: {', '.join(clash[:5])}")
        pool = [i for i in rest if i not in set(val)]
    else:
        n_val = int(data["val_instances"])
        n_val = min(n_val, max(0, len(rest) - 1))
        val = rest[len(rest) - n_val :] if n_val else []
        pool = rest[: len(rest) - n_val]
    spare = max(0, len(pool) - (max_instances or 0))
    default = spare if max_instances is not None else 0
    n_tune = default if sw["tune_instances"] is None else int(sw["tune_instances"])
    if not 0 <= n_tune <= spare:
        raise SweepError(
            f"sweep.tune_instances={n_tune}: the pool has {len(pool)} objects and the largest "
            f"fine-tune needs {max_instances or 0}; use at most {spare}"
        )
    tune = pool[len(pool) - n_tune :] if n_tune else []
    pool = pool[: len(pool) - n_tune]
    split = Split(test=test, val=val, train_pool=pool, how=how, tune=tune)
    split.check_disjoint()
    return split


def sweep_matchers(conf: dict[str, Any]) -> list[str]:
    """``sweep.matchers``, or lightglue plus every matcher with a base checkpoint on disk."""
    from adapt.models import MATCHERS
    from adapt.training.checkpoint_folder import BASE_DIR

    names = conf["sweep"]["matchers"]
    if names is None:
        names = ["lightglue"] + [
            m for m in ("omniglue", "superglue") if (BASE_DIR / m / "best.safetensors").is_file()
        ]
    names = [names] if isinstance(names, str) else list(names)
    unknown = [m for m in names if m not in MATCHERS]
    if unknown:
        raise SweepError(f"unknown sweep.matchers {unknown}; one of {', '.join(MATCHERS)}")
    return names


# ----------------------------------------------------------------------------- fine-tunes
def recipe_identity(ft_conf: dict[str, Any]) -> dict[str, Any]:
    """The fine-tune config without the keys of :data:`RUN_IRRELEVANT` (canonical JSON)."""
    out = json.loads(dump_json(ft_conf))
    keep_validated = bool((out.get("train") or {}).get("keep_validated"))
    for section, key in RUN_IRRELEVANT:
        if isinstance(out.get(section), dict):
            out[section].pop(key, None)
    drop_legacy_values(out)
    train = out.get("train")
    if isinstance(train, dict) and keep_validated:
        # with every validated step's weights kept, the rule that picks best among them is
        # applied again on resume, without training (run_state, Trainer._reselect_best)
        for key in RESELECTABLE:
            train.pop(key, None)
    data = out.get("data")
    if isinstance(data, dict) and data.get("train_ids") is not None:
        # with explicit training objects the exclusion list only guards them; it lists the
        # tuning objects, which depend on the largest count of the invocation (a sweep of
        # sweep.instances=[0,10] has more), so it must not make one fine-tune two
        data.pop("exclude_ids", None)
    return out


def finetune_conf(conf: dict[str, Any], matcher: str, n: int, split: Split) -> dict[str, Any]:
    """The :class:`adapt.jobs.finetune.FinetuneJob` config of one fine-tune of the sweep.

    A matcher other than the recipe's takes its architecture and frozen features from its base
    checkpoint's card (:func:`sweep_base`), so that its base weights load.
    """
    from adapt.training.checkpoint_folder import checkpoint_card

    ft = finetune_part(conf)
    if matcher != conf["matcher"].get("name"):
        ft = retarget(ft, matcher)
        base = sweep_base(conf, matcher)
        if base is None:  # lightglue: bundled weights, default architecture
            ft["matcher"] = {"name": matcher}
        else:
            card = checkpoint_card(base)
            ft["matcher"] = {"name": matcher, **card["matcher"]["conf"]}
            ft["features"] = {
                k: v for k, v in card["features"].items() if k not in ("cache_dir", "device")
            }
            if conf["sweep"]["same_keypoints"]:
                ex = ft["features"]["extractor"]
                ex["max_keypoints"] = conf["features"]["extractor"].get("max_keypoints")
    ft["data"].update(
        {
            "instances": n,
            "train_ids": split.train_ids(n),
            "val_ids": list(split.val),
            "exclude_ids": list(split.test) + list(split.tune),
            "category": None,
        }
    )
    ft["features"].setdefault("cache_dir", features_cache_dir(conf))
    return merge(recipe_schema(), ft)


def card_identity(card: dict[str, Any]) -> dict[str, Any]:
    """:func:`recipe_identity` of the recipe a fine-tune's card records."""
    return recipe_identity(card.get("recipe", {}))


def run_state(folder: Path, ft_conf: dict[str, Any], base: Path | None = None) -> str:
    """``finished``, ``partial`` (resumable) or ``empty`` for a fine-tune folder. A run whose
    steps are done but whose card has no validated ``operating_point`` yet, or whose ``best``
    was chosen by another rule (:data:`RESELECTABLE`), is ``partial``: resuming it only
    chooses the threshold, or best and then the threshold. ``base`` is the checkpoint folder
    the run starts from where it is not the matcher's shipped base.

    Raises:
        SweepError: the folder holds a run of another recipe.
    """
    card_path, pointer = folder / "card.json", folder / "checkpoint.json"
    if not pointer.is_file():
        return "empty"
    if card_path.is_file():
        card = json.loads(card_path.read_text())
        if card_identity(card) != recipe_identity(ft_conf):
            raise SweepError(
                f"{folder} holds a fine-tune of another recipe; delete that folder or choose "
                "another --out"
            )
        started = (card.get("base") or {}).get("sha256")
        current = base_sha256(ft_conf["matcher"]["name"], base) if started else None
        if current and started != current:
            # the recipe names its base by matcher, not by content: a replaced shipped base
            # would otherwise reuse fine-tunes of the old one
            raise SweepError(
                f"{folder} was fine-tuned from another {ft_conf['matcher']['name']} base "
                f"(sha256 {started[:12]}, now {current[:12]}); delete that folder or choose "
                "another --out"
            )
        done = int(card.get("steps", 0)) >= int(ft_conf["train"]["steps"])
        # a run stopped between its last step and choosing its threshold on validation would
        # otherwise be scored at the recipe's threshold, under another protocol than its row
        validated = int((card.get("pairs") or {}).get("val", 0)) > 0
        chosen = operating_point_current(card, ft_conf) or not validated
        ran = card.get("trainer_conf") or {}
        # resuming with another selection rule chooses best again (no training); without
        # validation the trainer picks by training loss, whatever the recipe says
        same_rule = (
            not validated
            or not ran
            or all(ran.get(k) == ft_conf["train"].get(k, ran.get(k)) for k in RESELECTABLE)
        )
        if done and chosen and same_rule and (folder / "best.safetensors").is_file():
            return "finished"
    return "partial"


def operating_point_current(card: dict[str, Any], ft_conf: dict[str, Any]) -> bool:
    """Whether a fine-tune card's ``operating_point`` was chosen by today's rule on the pairs
    ``ft_conf`` asks for (``data.threshold_pairs``); a card written before that key chose on
    its ``data.val_pairs``. A stale one is re-chosen on resume, without training."""
    from adapt.evaluation.operating_point import rule_text
    from adapt.jobs.recipe import threshold_pairs

    op = card.get("operating_point")
    if not op:
        return False
    used = op.get("pairs_per_object") or threshold_pairs(
        {"val_pairs": card.get("recipe", {}).get("data", {}).get("val_pairs", {})}
    )
    rule = rule_text(ft_conf["eval"]["threshold_se"])
    return op.get("rule") == rule and dict(used) == threshold_pairs(ft_conf["data"])


def given_base(conf: dict[str, Any], matcher: str) -> Path | None:
    """The checkpoint folder ``sweep.bases`` gives ``matcher`` (None: it names none)."""
    given = ((conf.get("sweep") or {}).get("bases") or {}).get(matcher)
    return Path(given) if given is not None else None


def sweep_base(conf: dict[str, Any], matcher: str) -> Path | None:
    """The base checkpoint folder of ``matcher`` in this sweep: ``sweep.bases`` names it, else
    the shipped base (None for lightglue: its bundled weights)."""
    from adapt.training.checkpoint_folder import default_base

    return given_base(conf, matcher) or default_base(matcher)


def check_sweep_bases(conf: dict[str, Any], matchers: list[str]) -> None:
    """Before any rendering: every ``sweep.bases`` entry names a swept matcher and a checkpoint
    of it, and every matcher starts from a base trained on the recipe's local features (the
    keypoint count may differ: ``sweep.same_keypoints``)."""
    from adapt.training.checkpoint_folder import (
        check_base_features,
        checkpoint_card,
        checkpoint_weights,
    )

    given = conf["sweep"].get("bases") or {}
    if not isinstance(given, dict):
        raise SweepError(
            f"sweep.bases must map matcher names to checkpoint folders, got {given!r}; e.g. "
            "sweep.bases={omniglue: runs/pretrain/omniglue-superpoint}"
        )
    unknown = [m for m in given if m not in matchers]
    if unknown:
        raise SweepError(
            f"sweep.bases names {', '.join(map(str, unknown))}, not among the swept matchers "
            f"({', '.join(matchers)})"
        )
    for m in matchers:
        base = sweep_base(conf, m)
        if base is None:  # lightglue's bundled weights: for the extractors they were trained on
            from adapt.models.lightglue import FEATURES

            name = conf["features"]["extractor"].get("name")
            if name not in FEATURES:
                raise SweepError(
                    f"LightGlue's bundled weights are for {' / '.join(FEATURES)} features, the "
                    f"recipe extracts {name}: leave lightglue out of sweep.matchers or set "
                    "sweep.bases.lightglue=DIR to a LightGlue checkpoint of these features"
                )
            continue
        checkpoint_weights(base)
        card = checkpoint_card(base)
        if card.get("matcher", {}).get("name") != m:
            raise SweepError(
                f"sweep.bases.{m}={base} is a {card.get('matcher', {}).get('name')} checkpoint; "
                f"pass a {m} checkpoint"
            )
        # every row on the recipe's features (the report compares matchers on identical inputs)
        try:
            check_base_features(base, card, conf["features"])
        except ValueError as e:
            where = "sweep.bases" if m in given else "the shipped one; set sweep.bases"
            raise SweepError(
                f"{e} (the sweep's {m} base: {where}.{m}=DIR to a {m} base of the recipe's "
                f"features, or leave {m} out of sweep.matchers)"
            ) from None


def base_sha256(matcher: str, base: Path | None = None) -> str | None:
    """sha256 of the base weights a fine-tune of ``matcher`` starts from: the checkpoint
    folder ``base``, else the shipped base (None for lightglue, whose bundled weights come with
    the installed wheel)."""
    from adapt.training.checkpoint_folder import checkpoint_weights, default_base, sha256_file

    base = base if base is not None else default_base(matcher)
    return None if base is None else sha256_file(checkpoint_weights(base))


def ensure_finetune(
    meshes: Path, ft_conf: dict[str, Any], folder: Path, progress: bool, base: Path | None = None
) -> dict[str, Any]:
    """Fine-tune into ``folder`` unless it already holds the finished run; returns its status.
    ``base``: the checkpoint folder it starts from where it is not the matcher's shipped base."""
    from adapt.jobs.finetune import FinetuneJob

    with run_lock(folder, "the fine-tune folder"):  # checked under the lock: another sweep
        # may have finished it
        state = run_state(folder, ft_conf, base)
        if state == "finished":
            print(f"  reusing finished fine-tune {folder}")
            return {"reused": True, "seconds": 0.0}
        print(f"  fine-tuning into {folder}" + (" (resuming)" if state == "partial" else ""))
        start = time.time()
        job = FinetuneJob(
            meshes, ft_conf, folder, base=base, resume=state == "partial", progress=progress
        )
        job.prepare()
        job.fit()
    if run_state(folder, ft_conf, base) != "finished":
        raise SweepError(f"the fine-tune in {folder} did not finish; rerun the sweep to resume")
    return {"reused": False, "seconds": round(time.time() - start, 3)}


# ----------------------------------------------------------------------------- models
def model_key(matcher: str, n: int | None) -> str:
    """File-safe model key: ``lightglue-n10``, ``sift-mnn``."""
    return matcher.replace("+", "-") if n is None else f"{matcher}-n{n}"


def _evaluate_cached(
    model: Any,
    key: str,
    meshes: Path,
    datasets: list[Any],
    conf: dict[str, Any],
    test_key: dict[str, Any],
    viz_ids: list[str],
    out: Path,
    progress: bool,
) -> tuple[list[dict[str, Any]], dict[str, Any], str]:
    """Per-pair rows and kept matches of one model, from ``out/evals`` when already computed.

    A pair's outcome depends on the model, the pair and the scoring alone (one pair per batch,
    a fixed RANSAC seed), and pair ``k`` of an object is the same for any number of pairs per
    object; so when the test set grows (more ``eval.pairs_per_object``) only the pairs not
    evaluated yet are matched.
    """
    ident = {
        # The weights by hash, not by path: a moved sweep folder keeps its cache.
        "model": {k: v for k, v in model.identity.items() if k != "weights"},
        "pose": conf["eval"]["pose"],
        "labels": conf["labels"],
    }
    h = stable_hash({**ident, "test": test_key, "viz": viz_ids}, 16)
    # what a pair key stands for: the meshes and each subset's render settings but the count
    renders = [
        {k: v for k, v in d.info["render"].items() if k != "pairs_per_mesh"} for d in datasets
    ]
    source = {"meshes": str(meshes.resolve()), "renders": renders}
    model_hash = stable_hash({**ident, "pairs_from": source}, 16)
    path = out / "evals" / f"{key}.json"
    cached = json.loads(path.read_text()) if path.is_file() else {}
    # The keys name the pose backend by its config ("opencv"), not by the version that ran;
    # the file records that one, so rows of another version (an OpenCV upgrade, poselib found
    # by "auto") are scored again instead of being reported under the new one. Kept out of the
    # keys so that every cache of the running version stays valid.
    backend = PoseEstimator(conf["eval"]["pose"]).backend_name
    if cached and cached.get("estimator") != backend:
        print(
            f"  {path} was scored with {cached.get('estimator') or 'an unrecorded estimator'}, "
            f"now {backend}: evaluating again"
        )
        cached = {}
    if cached.get("key") == h:
        print(f"  reusing evaluation {path}")
        if cached.get("scoring") != model_hash:  # written before per-pair reuse existed
            write_json(path, {**cached, "scoring": model_hash})
        return cached["pairs"], cached["viz"], cached["estimator"]
    order = [record_key(r) for d in datasets for r in d.records]
    rows: dict[str, dict[str, Any]] = {}
    viz: dict[str, Any] = {}
    if cached.get("scoring") == model_hash:
        rows = {row_key(r): r for r in cached["pairs"]}
        viz = cached["viz"]
    todo = [k for k in order if k not in rows or (k in viz_ids and k not in viz)]
    estimator = cached.get("estimator", "")
    if rows:
        print(f"  reusing {len(order) - len(todo)} of {len(order)} pairs of {path}")
    if todo:
        result, new_viz = evaluate_model(
            model, datasets, conf, progress, keep=viz_ids, only=todo if rows else None
        )
        fresh = json.loads(dump_json({"pairs": result.pairs, "viz": new_viz}))
        rows.update((row_key(r), r) for r in fresh["pairs"])
        viz = {**viz, **fresh["viz"]}
        estimator = result.estimator
    write_json(
        path,
        {
            "key": h,
            "scoring": model_hash,
            "pairs": [rows[k] for k in order],
            "viz": {k: viz[k] for k in order if k in viz_ids},
            "estimator": estimator,
        },
    )
    cached = json.loads(path.read_text())
    return cached["pairs"], cached["viz"], cached["estimator"]


def _evaluate_photos_cached(
    model: Any, key: str, pairs: Any, conf: dict[str, Any], out: Path, progress: bool
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-pair rows and protocol of one model on the photo test pairs (``--photos``), from
    ``out/evals/<key>.photos.json`` when that holds the same model, photos and scoring."""
    from adapt.evaluation.evaluate import evaluate_pairs
    from adapt.jobs.evaluate_photos import photo_protocol

    protocol = photo_protocol(model, conf, pairs).to_json()
    backend = PoseEstimator(conf["eval"]["pose"]).backend_name
    ident = {
        "model": {k: v for k, v in model.identity.items() if k != "weights"},
        "protocol": protocol,
        "pairs": [r.pair_id for r in pairs.records],
    }
    h = stable_hash(ident, 16)
    path = out / "evals" / f"{key}.photos.json"
    cached = json.loads(path.read_text()) if path.is_file() else {}
    if cached.get("key") == h and cached.get("estimator") == backend:
        print(f"  reusing photo evaluation {path}")
        return cached["pairs"], protocol
    pairs.precompute(progress, desc=f"features (photos, {key})")
    result = evaluate_pairs(pairs, model.match, PoseEstimator(conf["eval"]["pose"]),
                            progress=progress, desc=f"photos {key}")  # fmt: skip
    write_json(path, {"key": h, "estimator": result.estimator, "pairs": result.pairs})
    return json.loads(path.read_text())["pairs"], protocol


def _check_instances(conf: dict[str, Any]) -> list[int]:
    raw = conf["sweep"]["instances"]
    try:
        inst = sorted({int(n) for n in raw})
    except (TypeError, ValueError) as e:
        raise SweepError(f"sweep.instances must be a list of integers, got {raw!r}") from e
    if not inst or inst[0] < 0:
        raise SweepError(f"sweep.instances must be non-negative integers, got {raw!r}")
    return inst


def _pick_viz(pair_rows: list[Any], k: int, seed: int) -> list[str]:
    """``k`` test pairs per subset (seeded), for the before/after pictures."""
    from adapt.evaluation.evaluate import subset_name

    by: dict[str, list[str]] = {}
    for rec in pair_rows:
        by.setdefault(subset_name(rec.baseline), []).append(record_key(rec))
    rng = np.random.default_rng(seed)
    out = []
    for s in subset_order(list(by)):
        ids = sorted(by[s])
        if k > 0:
            pick = rng.choice(len(ids), size=min(k, len(ids)), replace=False)
            out += [ids[j] for j in sorted(pick)]
    return out


def _draw_matches(
    models: list[dict[str, Any]],
    viz: dict[str, dict[str, Any]],
    viz_ids: list[str],
    datasets: list[Any],
    out: Path,
) -> dict[str, dict[str, Any]]:
    """``matches_<matcher>_<subset>_<j>.png``: one row per model of that matcher (by #inst.)."""
    from adapt.evaluation.evaluate import subset_name
    from adapt.evaluation.viz import match_canvas, stack_rows
    from synth.dataset import atomic_write_bytes, encode_png, read_image

    where = {record_key(r): (d.root, r) for d in datasets for r in d.records}
    files: dict[str, dict[str, Any]] = {}
    matchers = list(dict.fromkeys(m["matcher"] for m in models if m["kind"] != "baseline"))
    for matcher in matchers:
        rows_of = sorted(
            (m for m in models if m["matcher"] == matcher and m["kind"] != "baseline"),
            key=lambda m: m["instances"],
        )
        count: dict[str, int] = {}
        for pk in viz_ids:
            root, rec = where[pk]
            subset = subset_name(rec.baseline)
            j = count[subset] = count.get(subset, -1) + 1
            img0 = read_image(root / rec.files["image0"])
            img1 = read_image(root / rec.files["image1"])
            rows = []
            for m in rows_of:
                v = viz[m["key"]][pk]
                p0 = np.asarray(v["points0"], dtype=np.float64).reshape(-1, 2)
                p1 = np.asarray(v["points1"], dtype=np.float64).reshape(-1, 2)
                ok = np.asarray(v["correct"], dtype=bool)
                err = v["rot_err"]
                pose = "no pose" if err is None else f"rot err {err:.1f} deg"
                title = (
                    f"{matcher}, {m['instances']} inst.: {int(ok.sum())}/{len(ok)} correct, {pose}"
                )
                rows.append(match_canvas(img0, img1, p0, p1, ok, title))
            name = f"matches_{matcher}_{subset.replace(',', '-')}_{j}.png"
            atomic_write_bytes(out / name, encode_png(stack_rows(rows)))
            files[name] = {"matcher": matcher, "pair_id": rec.pair_id, "subset": subset}
    return files


# ----------------------------------------------------------------------------- main entry
@dataclass
class SweepPlan:
    """What a sweep will run: the merged config, the split and the fine-tune configs."""

    conf: dict[str, Any]
    instances: list[int]
    matchers: list[str]
    baselines: list[str]
    split: Split
    by_id: dict[str, Any]
    ft_confs: dict[tuple[str, int], dict[str, Any]]

    def base(self, matcher: str) -> Path | None:
        """The checkpoint folder ``matcher`` starts from when ``sweep.bases`` names one (None:
        its shipped base or bundled weights)."""
        return given_base(self.conf, matcher)

    def run_identity(self, matcher: str, n: int) -> dict[str, Any]:
        """What names a fine-tune's folder: its recipe identity, plus the base weights' sha256
        where ``sweep.bases`` gives the base (the shipped bases leave it out, as before)."""
        ident = recipe_identity(self.ft_confs[(matcher, n)])
        base = self.base(matcher)
        return ident if base is None else {**ident, "base_sha256": base_sha256(matcher, base)}

    @property
    def test_objects(self) -> list[Any]:
        return [self.by_id[i] for i in self.split.test]

    @property
    def val_objects(self) -> list[Any]:
        return [self.by_id[i] for i in self.split.val]

    def run_folder(self, out: Path, matcher: str, n: int) -> Path:
        """``out/runs/<model key>-<recipe hash>``, or a folder of that model whose card holds
        the same recipe identity under an older hash (runs named before
        :func:`recipe_identity` dropped a key keep being reused)."""
        key, ident = model_key(matcher, n), self.run_identity(matcher, n)
        folder = out / "runs" / f"{key}-{stable_hash(ident, 8)}"
        if folder.exists() or self.base(matcher) is not None:
            return folder
        for other in sorted((out / "runs").glob(f"{key}-*")):
            card = other / "card.json"
            if card.is_file() and card_identity(json.loads(card.read_text())) == ident:
                return other
        return folder


def plan_sweep(meshes: Path, conf: dict[str, Any]) -> SweepPlan:
    """Check the config, split the objects and build every fine-tune config (no rendering)."""
    conf = merge(eval_schema(), conf)
    if conf["sweep"]["same_keypoints"] and conf["eval"]["max_keypoints"] is None:
        conf["eval"]["max_keypoints"] = conf["features"]["extractor"].get("max_keypoints")
    instances = _check_instances(conf)
    matchers = sweep_matchers(conf)
    for m in matchers:  # a misspelt eval.match_threshold key fails now, not after fine-tunes
        fixed_match_threshold(conf, m)
    baselines = list(conf["sweep"]["baselines"] or [])
    bad = [b for b in baselines if b not in BASELINE_MATCHERS]
    if bad:
        raise SweepError(f"unknown sweep.baselines {bad}; valid: {', '.join(BASELINE_MATCHERS)}")
    records = scan_loadable(meshes, conf)
    train_cat, data_cat = conf["sweep"]["train_category"], conf["data"]["category"]
    if train_cat is not None and data_cat not in (None, train_cat):
        raise SweepError(
            f"data.category {data_cat!r} and sweep.train_category {train_cat!r} disagree; "
            "the sweep trains on sweep.train_category and tests on the other categories"
        )
    if data_cat is not None and train_cat is None:
        records = [r for r in records if r.category == conf["data"]["category"]]
        if not records:
            raise SweepError(f"no loadable meshes of category {conf['data']['category']!r}")
    categories = {r.mesh_id: r.category for r in records}
    split = split_objects([r.mesh_id for r in records], conf, categories, instances[-1])
    if instances[-1] > len(split.train_pool):
        raise SweepError(
            f"sweep.instances goes up to {instances[-1]} but the training pool has only "
            f"{len(split.train_pool)} objects ({len(records)} loadable, {len(split.test)} test, "
            f"{len(split.val)} validation); lower sweep.instances, sweep.test_fraction or "
            "data.val_instances, or add meshes"
        )
    # Base checkpoints and fine-tune configs first: a missing base fails before any rendering.
    check_sweep_bases(conf, matchers)
    ft_confs = {(m, n): finetune_conf(conf, m, n, split) for m in matchers for n in instances if n}
    print(
        f"sweep: {len(split.test)} test objects, {len(split.train_pool)} training pool, "
        f"{len(split.val)} validation, {len(split.tune)} tuning; matchers "
        f"{', '.join(matchers)}; instances {instances}"
    )
    return SweepPlan(
        conf, instances, matchers, baselines, split, {r.mesh_id: r for r in records}, ft_confs
    )


def prepare_sweep(
    meshes: str | Path, conf: dict[str, Any], out: str | Path, progress: bool = True
) -> SweepPlan:
    """Render and extract everything the sweep will read, then stop (``adapt sweep --prepare``).

    Test pairs with every matcher's features, the validation pairs of the zero-shot operating
    points, and the training and validation pairs of each matcher's largest fine-tune (the
    smaller ones are nested in it). Afterwards the cache is only read, so sweeps of disjoint
    ``sweep.matchers`` may run side by side on the same ``--out``; a last run with all matchers
    then writes the joint report from their cached fine-tunes and evaluations.
    """
    from adapt.jobs.finetune import FinetuneJob

    meshes, out = Path(meshes), Path(out)
    check_output_dir(out, "--out")
    check_output_dir(conf["data"]["cache_dir"], "data.cache_dir")
    plan = plan_sweep(meshes, conf)
    datasets = render_test_sets(meshes, plan.test_objects, plan.conf, progress)
    bank = FeatureBank(features_cache_dir(plan.conf), plan.conf["eval"]["device"])
    labeler = KeypointLabeler(plan.conf["labels"])
    for m in plan.baselines + plan.matchers:
        model = load_eval_model(m, plan.conf, bank, base=plan.base(m))
        MatchingPairs(list(datasets), model.features, labeler).precompute(
            progress, desc=f"features (test, {m})"
        )
    largest = plan.instances[-1]
    for m in plan.matchers:
        if largest:
            folder = plan.run_folder(out, m, largest)
            FinetuneJob(meshes, plan.ft_confs[(m, largest)], folder, base=plan.base(m),
                        resume=True, progress=progress).prepare()  # fmt: skip
    return plan


def run_sweep(
    meshes: str | Path,
    conf: dict[str, Any],
    out: str | Path,
    progress: bool = True,
    photos: str | Path | None = None,
) -> dict[str, Any]:
    """The whole sweep; writes ``out/results.json`` and the report, returns the results.

    ``photos``: a folder of posed photos (COLMAP text models, one per object) on which every
    row is scored too, beside the rendered test objects (``photos.pairs_per_object`` pairs per
    object and subset); each model's ``photos`` entry holds those rows and the report a second
    table. The photos choose nothing: thresholds and kept steps come from the validation
    objects as without them.
    """
    from adapt.jobs.evaluate_photos import photo_test_pairs
    from adapt.studies.report import write_report

    start = time.time()
    meshes, out = Path(meshes), Path(out)
    check_output_dir(out, "--out")
    check_output_dir(conf["data"]["cache_dir"], "data.cache_dir")
    if photos is not None:
        from adapt.pairs.colmap import ColmapError, find_models

        try:
            find_models(photos)  # before any fine-tune
        except ColmapError as e:
            raise SweepError(f"--photos: {e}") from e
    plan = plan_sweep(meshes, conf)
    conf, instances, matchers, baselines = plan.conf, plan.instances, plan.matchers, plan.baselines
    split, ft_confs = plan.split, plan.ft_confs
    out.mkdir(parents=True, exist_ok=True)
    test_objs = plan.test_objects
    datasets = render_test_sets(meshes, test_objs, conf, progress)
    test_records = [r for d in datasets for r in d.records]
    test_key = {
        "pairs": sorted(record_key(r) for r in test_records),
        "renders": [str(d.root.name) for d in datasets],
    }
    viz_ids = _pick_viz(test_records, int(conf["sweep"]["viz_pairs"]), int(conf["sweep"]["seed"]))
    bank = FeatureBank(features_cache_dir(conf), conf["eval"]["device"])

    todo: list[tuple[str, int | None]] = [(b, None) for b in baselines]
    todo += [(m, n) for m in matchers for n in instances]
    models: list[dict[str, Any]] = []
    viz: dict[str, dict[str, Any]] = {}
    estimator = ""
    photo_sets: dict[int, Any] = {}  # one set of photo pairs (and their features) per extractor
    for matcher, n in todo:
        key = model_key(matcher, n)
        print(f"[{key}]")
        ft_info = None
        spec = matcher
        if n:
            ft = ft_confs[(matcher, n)]
            folder = plan.run_folder(out, matcher, n)
            status = ensure_finetune(meshes, ft, folder, progress, plan.base(matcher))
            card = json.loads((folder / "card.json").read_text())
            ft_info = {
                "folder": str(folder.relative_to(out)),
                "recipe_hash": stable_hash(recipe_identity(ft), 8),
                "steps": card.get("steps"),
                "best": card.get("best"),
                "train_ids": card["instances"]["train"],
                "val_ids": card["instances"]["val"],
                "train_pairs": (card.get("pairs") or {}).get("train"),
                "elapsed_s": (card.get("time") or {}).get("elapsed_s"),
                # what `best` was chosen from: each validated step's score and threshold
                "validation": [
                    {k: v.get(k) for k in ("step", "acc_mean", "threshold")}
                    for v in validation_history(folder)
                ],
                **status,
            }
            spec = str(folder)
        model = load_eval_model(spec, conf, bank, base=plan.base(matcher) if n == 0 else None)
        if n == 0:
            validate_threshold(model, meshes, plan.val_objects, conf, progress)
        rows, kept, estimator = _evaluate_cached(
            model, key, meshes, datasets, conf, test_key, viz_ids, out, progress
        )
        viz[key] = kept
        kind = "baseline" if n is None else ("zero-shot" if n == 0 else "fine-tuned")
        entry = {
            "key": key,
            "matcher": matcher,
            "instances": n,
            "kind": kind,
            "model": model.describe(),
            "protocol": model_protocol(model, conf).to_json(),
            "finetune": ft_info,
            "summary": summarise_rows(rows),
            "pairs": rows,
        }
        if photos is not None:
            pairs = photo_sets.get(id(model.features))
            if pairs is None:
                pairs = photo_sets[id(model.features)] = photo_test_pairs(
                    photos, model.features, conf
                )
            photo_rows, photo_proto = _evaluate_photos_cached(model, key, pairs, conf, out,
                                                              progress)  # fmt: skip
            entry["photos"] = {
                "summary": summarise_rows(photo_rows),
                "protocol": photo_proto,
                "pairs": photo_rows,
            }
        models.append(entry)
    ids = {m["key"]: sorted(row_key(p) for p in m["pairs"]) for m in models}
    if len({json.dumps(v) for v in ids.values()}) > 1:
        raise SweepError("models were evaluated on different test pairs; delete evals/ and rerun")
    files = _draw_matches(models, viz, viz_ids, datasets, out)

    from adapt.studies.report import compute_gains, resolution

    results: dict[str, Any] = {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "meshes": str(meshes),
        "config": conf,
        "matchers": matchers,
        "instances": instances,
        "baselines": baselines,
        "split": split.to_json(instances),
        "estimator": estimator,
        "background": conf["render"]["background"],
        "test_pairs": {
            "n": len(test_records),
            "objects": len(split.test),
            "by_subset": _count_subsets(models[0]["pairs"]) if models else {},
        },
        "models": models,
        **({"photos": {"path": str(photos), **_photo_info(photo_sets)}} if photos else {}),
        "viz": {"pairs": viz_ids, "files": files},
        "run": {
            "seconds": round(time.time() - start, 3),
            "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        },
    }
    results = json.loads(dump_json(results))
    results["gains"] = compute_gains(results)
    results["resolution"] = resolution(results, results["gains"])
    write_json(out / "results.json", results)
    written = write_report(out)
    print(f"pose estimator: {estimator}; background: {conf['render']['background']['kind']}")
    print(f"report: {', '.join(str(p) for p in written)}")
    return json.loads((out / "results.json").read_text())


def _photo_info(photo_sets: dict[int, Any]) -> dict[str, Any]:
    """What a sweep's photo table was scored on: the photo models and pairs per subset."""
    pairs = next(iter(photo_sets.values()), None)
    if pairs is None:
        return {}
    from adapt.evaluation.evaluate import subset_name

    counts: dict[str, int] = {}
    for r in pairs.records:
        counts[subset_name(r.baseline)] = counts.get(subset_name(r.baseline), 0) + 1
    return {"objects": pairs.objects, "models_sha256": pairs.model_hashes(), "n": len(pairs),
            "by_subset": counts}  # fmt: skip


def summarise_rows(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """:func:`adapt.jobs.evaluate.summarise` of rows read back from JSON."""
    from adapt.jobs.evaluate import restore_pairs

    return summarise(restore_pairs(rows))


def _count_subsets(rows: list[dict[str, Any]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["subset"]] = counts.get(r["subset"], 0) + 1
    return {s: counts[s] for s in subset_order(list(counts))}
