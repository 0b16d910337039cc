"""``adapt eval``: the GSO-table evaluation of one model on held-out objects of a mesh folder.

1. choose the held-out objects: ``eval.test_ids``, or every loadable object under ``--meshes``
   that the checkpoint's card does not list as a training or validation instance;
2. render ``eval.pairs_per_object`` test pairs per object for each baseline (``easy`` 15-45 deg,
   ``hard`` 60-90 deg), cached in ``data.cache_dir/renders`` like the fine-tuning renders, with
   their own seeds (``eval.seed_offset``);
3. match every pair (a checkpoint, a base matcher zero-shot, or a descriptor baseline:
   ``sift+mnn`` / ``aliked+mnn``), estimate the relative pose (essential matrix + robust
   estimator, fixed seed) and score it against the rendered ground truth;
4. print the table and write ``results.json`` (per-pair outcomes, summaries per subset and per
   category, the config, the estimator backend and the background).

Given cached features the numbers are deterministic: a rerun gives an identical ``results.json``
apart from its ``run`` entry (timing).

``results.json`` is strict JSON: non-finite numbers are written as ``null`` (a failed pose has
``rot_err``/``max_err`` ``null``, meaning infinite error; :func:`restore_pairs` turns them back).
"""

from __future__ import annotations

import copy
import datetime
import hashlib
import json
import logging
import math
import time
from collections import defaultdict
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adapt.core.protocol import Protocol, make_protocol, scored_pairs_spec
from adapt.evaluation.evaluate import (
    THRESHOLDS,
    EvalResult,
    MatchFn,
    evaluate_pairs,
    metric_heading,
)
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.recipe import build_config, eval_checks, eval_schema
from adapt.training.checkpoint import to_jsonable
from adapt.training.checkpoint_folder import model_origin
from adapt.training.lock import run_lock
from synth.config import (
    ConfigError,
    check_values,
    merge,
)
from synth.outputs import check_not_owned, check_output_dir

log = logging.getLogger("adapt.eval")

#: Descriptor baselines that need no training: mutual nearest neighbours on local descriptors.
BASELINE_MATCHERS = ("sift+mnn", "aliked+mnn")

RESULTS_FORMAT = "omniglue-adapt-eval"
RESULTS_VERSION = 1


class EvalError(RuntimeError):
    """Bad evaluation input, detected before any long work."""


# ----------------------------------------------------------------------------- config
def build_eval_config(recipe: str | None, overrides: Sequence[str] | None = None) -> dict:
    """The config of ``adapt eval`` / ``adapt sweep``: :func:`adapt.jobs.recipe.build_config`."""
    return build_config(recipe, overrides)


def parse_baselines(spec: str | float | Sequence[Any]) -> list[str]:
    """``"easy,hard"`` / ``["easy", "30,50"]`` / ``"easy,30,50"`` -> baseline specs that
    :func:`synth.cameras.parse_baseline` reads (names stay names, ranges become ``"LO,HI"``);
    a number (YAML's reading of ``--baseline 30``) is read as its text."""
    from synth.cameras import BASELINES, parse_baseline

    if isinstance(spec, (int, float)):  # a YAML / command-line scalar: --baseline 30
        spec = str(spec)
    if not isinstance(spec, (str, list, tuple)):
        raise EvalError(
            f"baseline {spec!r}: expected easy, hard or a LO,HI range in degrees "
            "(e.g. --baseline easy,hard or --baseline easy,30,50)"
        )
    items: list[Any] = list(spec.split(",")) if isinstance(spec, str) else list(spec)
    out: list[str] = []
    i = 0
    while i < len(items):
        item = items[i]
        if isinstance(item, (list, tuple)):
            lo, hi = parse_baseline(list(item))
            out.append(f"{lo:g},{hi:g}")
        elif str(item).strip().lower() in BASELINES:
            out.append(str(item).strip().lower())
        elif isinstance(item, str) and "," in item:
            lo, hi = parse_baseline(item)
            out.append(f"{lo:g},{hi:g}")
        else:
            if i + 1 >= len(items):
                raise EvalError(
                    f"baseline {item!r}: expected easy, hard or a LO,HI range in degrees "
                    "(e.g. --baseline easy,hard or --baseline easy,30,50)"
                )
            lo, hi = parse_baseline(f"{items[i]},{items[i + 1]}")
            out.append(f"{lo:g},{hi:g}")
            i += 1
        i += 1
    if not out:
        raise EvalError("no baseline given; use e.g. --baseline easy,hard")
    if len(set(out)) != len(out):
        raise EvalError(f"baseline listed twice: {out}")
    return out


# ----------------------------------------------------------------------------- JSON
def dump_json(obj: Any) -> str:
    """Strict, stable JSON text (sorted keys, one-space indent, trailing newline)."""
    return json.dumps(to_jsonable(obj), indent=1, sort_keys=True, allow_nan=False) + "\n"


def write_json(path: str | Path, obj: Any) -> Path:
    """Atomically write :func:`dump_json` of ``obj``."""
    from synth.dataset import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, dump_json(obj).encode())
    return path


def stable_hash(obj: Any, n: int = 12) -> str:
    """Short sha256 of the canonical JSON of ``obj`` (for cache keys and folder names)."""
    return hashlib.sha256(dump_json(obj).encode()).hexdigest()[:n]


def restore_pairs(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-pair rows read from JSON: ``None`` errors back to ``inf`` (failures, never hits)."""
    out = []
    for r in rows:
        r = dict(r)
        for k in ("rot_err", "max_err", "trans_err"):
            if r.get(k) is None:
                r[k] = math.inf
        out.append(r)
    return out


# ----------------------------------------------------------------------------- models
@dataclass
class EvalModel:
    """Something that matches a pair, with the frozen features it reads.

    Attributes:
        name: what the user passed (``sift+mnn``, ``lightglue``, a checkpoint folder).
        kind: ``baseline`` (descriptor MNN), ``base`` (a matcher's base weights, zero-shot) or
            ``checkpoint`` (a fine-tuned or pretrained checkpoint folder).
        matcher: matcher name (``lightglue`` ...), or ``mnn`` for the baselines.
        features: the frozen features (local features + optional DINOv2), cached.
        match: the matching function (:data:`adapt.evaluation.evaluate.MatchFn`).
        card: the checkpoint card (None for baselines and bundled base weights).
        identity: everything that decides the matches (weights hash, features, matcher conf).
        matcher_conf: the matcher's resolved conf (threshold applied), or ``{"mnn_ratio": r}``
            for the baselines: the operating point of :func:`model_protocol`.
        module: the learned matcher itself (None for the baselines), e.g. to choose its
            threshold on validation pairs.
        validated: how its threshold was chosen on validation pairs
            (:func:`adapt.evaluation.operating_point.choose_match_threshold`), or None when it
            is a fixed value (``eval.match_threshold`` or the model's own).
    """

    name: str
    kind: str
    matcher: str
    features: Any
    match: MatchFn
    card: dict[str, Any] | None = None
    identity: dict[str, Any] = field(default_factory=dict)
    matcher_conf: dict[str, Any] = field(default_factory=dict)
    module: Any = None
    validated: dict[str, Any] | None = None

    def set_validated_threshold(self, chosen: dict[str, Any]) -> None:
        """Apply a threshold chosen on validation pairs (and record how it was chosen)."""
        self.module.set_filter_threshold(chosen["match_threshold"])
        self.matcher_conf = dict(self.module.conf)
        self.identity = {**self.identity, "filter_threshold": chosen["match_threshold"]}
        self.validated = dict(chosen)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "matcher": self.matcher,
            "identity": self.identity,
            "guidance": self.features.guidance,
            # what the model is: guidance, local features, where its weights come from
            "origin": model_origin(
                self.card, self.matcher, self.features.conf, self.features.guidance
            ),  # fmt: skip
            "instances": (self.card or {}).get("instances"),
            # the threshold chosen on validation, with the score of every grid value
            "operating_point": self.validated,
        }


def features_cache_dir(conf: dict[str, Any]) -> str:
    """Where frozen features are cached: ``features.cache_dir``, else ``data.cache_dir``/features
    (the rule of :class:`adapt.jobs.finetune.FinetuneJob`)."""
    return conf["features"].get("cache_dir") or str(Path(conf["data"]["cache_dir"]) / "features")


class FeatureBank:
    """One :class:`adapt.pairs.rendered.FrozenFeatures` per distinct features config (models
    share them, so ALIKED or DINOv2 is loaded once per process)."""

    def __init__(self, cache_dir: str, device: str) -> None:
        self.cache_dir, self.device = cache_dir, device
        self._by_conf: dict[str, Any] = {}

    def get(self, fconf: dict[str, Any]) -> Any:
        from adapt.pairs.rendered import FrozenFeatures

        fconf = {k: copy.deepcopy(v) for k, v in fconf.items() if k not in ("cache_dir", "device")}
        fconf["cache_dir"], fconf["device"] = self.cache_dir, self.device
        key = dump_json(fconf)
        if key not in self._by_conf:
            self._by_conf[key] = FrozenFeatures(fconf)
        return self._by_conf[key]


def eval_features(fconf: dict[str, Any], conf: dict[str, Any]) -> dict[str, Any]:
    """``fconf`` (a features config) with ``eval.max_keypoints`` applied when it is set."""
    n = conf["eval"]["max_keypoints"]
    if n is None:
        return fconf
    if int(n) < 1:
        raise EvalError(f"eval.max_keypoints must be >= 1, got {n}")
    return {**fconf, "extractor": {**fconf["extractor"], "max_keypoints": int(n)}}


def _baseline_model(spec: str, conf: dict[str, Any], bank: FeatureBank) -> EvalModel:
    from adapt.evaluation.evaluate import mnn_fn

    ex = dict(eval_features(conf["features"], conf)["extractor"])
    k = int(ex.get("max_keypoints", 512))
    if spec == "sift+mnn":
        ex = {"name": "sift", "max_keypoints": k}
    elif ex.get("name") != "aliked":
        ex = {"name": "aliked", "model": "aliked-n16", "max_keypoints": k}
    features = bank.get({"extractor": ex, "guidance": {"name": "none"}})
    ratio = conf["eval"]["mnn_ratio"]
    ident = {"features": features.identity(), "mnn_ratio": ratio}
    return EvalModel(
        spec, "baseline", "mnn", features, mnn_fn(ratio), None, ident, {"mnn_ratio": ratio}
    )


def _check_lightglue_features(model: Any, features: Any, where: str) -> None:
    ex_name = features.conf["extractor"]["name"]
    lg = model.conf.get("features")
    if lg is not None and lg != ex_name:
        raise ConfigError(
            f"{where}: LightGlue is built for {lg} features but features.extractor.name is "
            f"{ex_name}; set matcher.features={ex_name} or features.extractor.name={lg}"
        )


def _checkpoint_model(
    path: Path, conf: dict[str, Any], bank: FeatureBank, kind: str, name: str
) -> EvalModel:
    from adapt.core.device import resolve_device
    from adapt.core.weights import sha256_file
    from adapt.evaluation.evaluate import matcher_fn
    from adapt.training import load_weights
    from adapt.training.checkpoint_folder import build_matcher, checkpoint_card, checkpoint_weights

    card = checkpoint_card(path)
    if "matcher" not in card or "features" not in card:
        raise EvalError(f"{path}/card.json lacks 'matcher' or 'features': not a matcher checkpoint")
    weights = checkpoint_weights(path, conf["eval"]["which"])
    features = bank.get(eval_features(card["features"], conf))
    model = build_matcher(card)
    load_weights(weights, model, strict=True)
    validated = _apply_match_threshold(model, conf, card["matcher"]["name"], card)
    if card["matcher"]["name"] == "lightglue":
        _check_lightglue_features(model, features, f"checkpoint {path}")
    device = resolve_device(conf["eval"]["device"])
    model = model.to(device).eval()
    ident = {
        "weights": str(weights),
        "weights_sha256": sha256_file(weights),
        "matcher": card["matcher"],
        "features": features.identity(),
        "filter_threshold": model.conf["filter_threshold"],
    }
    return EvalModel(
        name, kind, card["matcher"]["name"], features, matcher_fn(model, device), card, ident,
        dict(model.conf), model, validated,
    )  # fmt: skip


def fixed_match_threshold(conf: dict[str, Any], matcher: str) -> Any:
    """``eval.match_threshold`` for ``matcher``: the one value for every matcher, its entry
    when it is a dict by matcher name (e.g. ``{lightglue: 0.02, superglue: 0.2}``), or None.

    Raises:
        ConfigError: a dict key that names no matcher (a misspelt name would otherwise leave
            that matcher at another threshold without a word).
    """
    from adapt.models import MATCHERS

    threshold = conf["eval"]["match_threshold"]
    if not isinstance(threshold, dict):
        return threshold
    unknown = sorted(str(k) for k in threshold if k not in MATCHERS)
    if unknown:
        raise ConfigError(
            f"eval.match_threshold has unknown matcher name(s) {', '.join(unknown)}; use "
            f"{', '.join(MATCHERS)}, e.g. eval.match_threshold={{lightglue: 0.02}}"
        )
    return threshold.get(matcher)


def _apply_match_threshold(
    model: Any, conf: dict[str, Any], matcher: str, card: dict[str, Any] | None = None
) -> dict[str, Any] | None:
    """Set the test-time threshold: ``eval.match_threshold`` when it names one for this
    matcher, else the one the card chose on its validation objects (``operating_point``), else
    the model's own. Returns the card's choice when that is what applies."""
    threshold = fixed_match_threshold(conf, matcher)
    chosen = (card or {}).get("operating_point")
    validated = None
    if threshold is None and chosen and chosen.get("match_threshold") is not None:
        threshold, validated = chosen["match_threshold"], chosen
    if threshold is not None:
        try:
            model.set_filter_threshold(threshold)
        except ValueError as e:
            raise EvalError(f"eval.match_threshold: {e}") from None
    return validated


def _base_model(
    name: str, conf: dict[str, Any], bank: FeatureBank, base: Path | None = None
) -> EvalModel:
    from adapt.core.device import resolve_device
    from adapt.evaluation.evaluate import matcher_fn
    from adapt.models import get_matcher
    from adapt.training.checkpoint_folder import default_base, load_base

    if base is not None or name != "lightglue":
        # Our pretrained base checkpoints are ordinary checkpoint folders with a card.
        return _checkpoint_model(base or default_base(name), conf, bank, "base", name)
    mconf = dict(conf["matcher"]) if conf["matcher"].get("name") == name else {}
    mconf.pop("name", None)
    model = get_matcher(name, mconf)
    entry = load_base(model, name, None)
    _apply_match_threshold(model, conf, name)
    features = bank.get(eval_features(conf["features"], conf))
    _check_lightglue_features(model, features, "lightglue base")
    device = resolve_device(conf["eval"]["device"])
    model = model.to(device).eval()
    ident = {"base": entry, "matcher": {"name": name, "conf": model.conf}}
    ident["features"] = features.identity()
    return EvalModel(
        name, "base", name, features, matcher_fn(model, device), None, ident, dict(model.conf),
        model,
    )  # fmt: skip


def load_eval_model(
    spec: str, conf: dict[str, Any], bank: FeatureBank | None = None, base: Path | None = None
) -> EvalModel:
    """A model from ``--ckpt``: a descriptor baseline (``sift+mnn``, ``aliked+mnn``), a matcher
    name (its base weights, zero-shot: ``base`` when given, else the shipped ones) or a
    checkpoint folder (with ``card.json``)."""
    from adapt.models import MATCHERS

    bank = bank or FeatureBank(features_cache_dir(conf), conf["eval"]["device"])
    if spec in BASELINE_MATCHERS:
        return _baseline_model(spec, conf, bank)
    if spec in MATCHERS:
        return _base_model(spec, conf, bank, base)
    path = Path(spec)
    if not path.exists():
        raise EvalError(
            f"--ckpt {spec}: no such checkpoint folder, and not one of the names "
            f"{', '.join(BASELINE_MATCHERS + tuple(MATCHERS))}"
        )
    return _checkpoint_model(path, conf, bank, "checkpoint", spec)


def model_protocol(model: EvalModel, conf: dict[str, Any]) -> Protocol:
    """The :class:`adapt.core.protocol.Protocol` under which ``conf`` evaluates ``model``."""
    ev = conf["eval"]
    test = scored_pairs_spec(
        test_render_conf(conf), parse_baselines(ev["baselines"]), int(ev["pairs_per_object"]),
        int(ev["seed_offset"]),
    )  # fmt: skip
    backend = PoseEstimator(ev["pose"]).backend_name
    return make_protocol(
        model.features.conf, model.matcher, model.matcher_conf, ev["pose"], backend,
        conf["labels"], test, model.validated,
    )  # fmt: skip


def validate_threshold(
    model: Any, meshes: str | Path, val_objects: list[Any], conf: dict[str, Any], progress: bool
) -> None:
    """Give a model without a chosen threshold (a base, zero-shot) the one chosen by the
    fine-tunes' rule on ``val_objects`` (:mod:`adapt.evaluation.operating_point`), unless
    ``eval.match_threshold`` fixes one for its matcher or the model's card already holds one;
    so a gain compares two models validated alike."""
    from adapt.core.device import resolve_device
    from adapt.evaluation.operating_point import choose_match_threshold
    from adapt.evaluation.pose import PoseEstimator
    from adapt.jobs.recipe import VAL_SEED_OFFSET, threshold_pairs
    from adapt.pairs.rendered import MatchingPairs, render_sets
    from synth.gt import KeypointLabeler

    fixed = fixed_match_threshold(conf, model.matcher)
    if fixed is not None or model.module is None or model.validated or not val_objects:
        return
    wanted = threshold_pairs(conf["data"])
    sets = render_sets(
        Path(meshes), val_objects, conf["render"], wanted, Path(conf["data"]["cache_dir"]),
        progress, seed_offset=VAL_SEED_OFFSET,
    )  # fmt: skip
    pairs = MatchingPairs(sets, model.features, KeypointLabeler(conf["labels"]))
    pairs.precompute(progress, desc=f"features (validation, {model.name})")
    device = resolve_device(conf["eval"]["device"])
    chosen = choose_match_threshold(
        model.module, pairs, device, PoseEstimator(conf["eval"]["pose"]),
        n_se=conf["eval"]["threshold_se"],
    )  # fmt: skip
    chosen["val_objects"] = sorted(r.mesh_id for r in val_objects)
    chosen["pairs_per_object"] = wanted
    model.set_validated_threshold(chosen)
    print(
        f"  zero-shot threshold {chosen['match_threshold']} "
        f"(chosen on {len(pairs)} validation pairs)"
    )


# ----------------------------------------------------------------------------- objects
def scan_loadable(meshes: str | Path, conf: dict[str, Any]) -> list[Any]:
    """Loadable objects under ``meshes`` sorted by id (unloadable ones are logged, skipped)."""
    from adapt.jobs.finetune import check_loadable
    from synth.meshes import scan_meshes

    meshes = Path(meshes)
    if not meshes.is_dir():
        raise EvalError(f"--meshes {meshes} is not a folder")
    records = scan_meshes(meshes, conf["render"]["categories_csv"])
    if not records:
        raise EvalError(
            f"no meshes (OBJ, GLB/GLTF, PLY) under {meshes}; see docs/dataset-format.md"
        )
    ok, skipped = check_loadable(records)
    for msg in skipped.values():
        log.warning("skipping: %s", msg)
    if not ok:
        raise EvalError(
            "no mesh under --meshes could be loaded:\n  " + "\n  ".join(skipped.values())
        )
    return sorted(ok, key=lambda r: r.mesh_id)


def held_out_objects(
    records: Sequence[Any], test_ids: Sequence[str] | None, card: dict[str, Any] | None
) -> tuple[list[Any], dict[str, Any]]:
    """The test objects and how they were chosen.

    ``test_ids`` (explicit) wins; they must exist and must not be training or validation
    instances of the checkpoint. Otherwise: every object not listed in the card's
    ``instances.train`` / ``instances.val`` (all objects for baselines and bundled weights).
    """
    used = set()
    inst = (card or {}).get("instances") or {}
    for key in ("train", "val"):
        used |= set(inst.get(key) or [])
    by_id = {r.mesh_id: r for r in records}
    if test_ids is not None:
        missing = [i for i in test_ids if i not in by_id]
        if missing:
            raise EvalError(f"eval.test_ids not found under --meshes: {', '.join(missing[:5])}")
        clash = sorted(set(test_ids) & used)
        if clash:
            raise EvalError(
                f"eval.test_ids include objects the checkpoint was trained or validated on: "
                f"{', '.join(clash[:5])}; remove them from eval.test_ids"
            )
        objs = [by_id[i] for i in test_ids]
        how = "eval.test_ids"
    else:
        objs = [r for r in records if r.mesh_id not in used]
        how = "all objects not in the checkpoint card's instances.train/val" if card else "all"
    if not objs:
        raise EvalError(
            "no held-out objects: every object under --meshes was used for training or "
            "validation; pass other meshes or eval.test_ids"
        )
    return objs, {"how": how, "excluded": sorted(used & set(by_id))}


def test_render_conf(conf: dict[str, Any]) -> dict[str, Any]:
    """The render settings of the test pairs: ``conf["render"]`` without its camera effects
    unless ``eval.camera_effects``, without its ground plane unless ``eval.ground`` and
    without its clutter unless ``eval.clutter`` (they augment training and validation renders;
    the test renders stay clean, so tables of recipes with and without them score the same
    pairs)."""
    from synth.clutter import ClutterSampler
    from synth.effects import CameraEffects
    from synth.ground import GroundSampler

    render = conf["render"]
    # render section -> (the eval key that keeps it on the test pairs, its off settings)
    augmentations = {
        "effects": ("camera_effects", CameraEffects.default_conf),
        "ground": ("ground", GroundSampler.default_conf),
        "clutter": ("clutter", ClutterSampler.default_conf),
    }
    cleaned = {
        section: copy.deepcopy(off)
        for section, (keep, off) in augmentations.items()
        if render.get(section, off) != off and not conf["eval"].get(keep)
    }
    return {**render, **cleaned} if cleaned else render


def render_test_sets(
    meshes: str | Path, objects: Sequence[Any], conf: dict[str, Any], progress: bool
) -> list[Any]:
    """Render (or reuse from the cache) the test pairs: one dataset per baseline
    (:func:`test_render_conf`)."""
    from adapt.pairs.rendered import render_sets

    ev = conf["eval"]
    n = int(ev["pairs_per_object"])
    if n < 1:
        raise EvalError(f"--pairs-per-object must be >= 1, got {n}")
    pairs = {b: n for b in parse_baselines(ev["baselines"])}
    sets = render_sets(
        Path(meshes), list(objects), test_render_conf(conf), pairs,
        Path(conf["data"]["cache_dir"]), progress, seed_offset=int(ev["seed_offset"]),
    )  # fmt: skip
    if not sum(len(s) for s in sets):
        raise EvalError("no test pair could be rendered; see the warnings above")
    return sets


# ----------------------------------------------------------------------------- evaluation
def pair_key(subset: str, pair_id: str) -> str:
    """Unique id of a test pair: ``pair_id`` repeats across the per-baseline datasets (each
    holds ``<mesh_id>/<index>``), so the subset is prepended: ``hard:<mesh_id>/<index>``."""
    return f"{subset}:{pair_id}"


def row_key(row: dict[str, Any]) -> str:
    """:func:`pair_key` of a per-pair result row."""
    return pair_key(row["subset"], row["pair_id"])


def record_key(rec: Any) -> str:
    """:func:`pair_key` of a :class:`synth.dataset.PairRecord`."""
    from adapt.evaluation.evaluate import subset_name

    return pair_key(subset_name(rec.baseline), rec.pair_id)


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Summaries of per-pair rows: ``all``, ``subsets`` {subset: summary} and ``categories``
    {subset: {category: summary}} (see :meth:`EvalResult.summary` for the fields)."""
    res = EvalResult(pairs=list(rows))
    by_subset: dict[str, list] = defaultdict(list)
    for r in rows:
        by_subset[r["subset"]].append(r)
    cats: dict[str, dict[str, Any]] = {}
    for s, rs in by_subset.items():
        groups: dict[str, list] = defaultdict(list)
        for r in rs:
            groups[r["category"]].append(r)
        cats[s] = {c: res.summary(g) for c, g in sorted(groups.items())}
    return {
        "all": res.summary(),
        "subsets": {s: res.summary(rs) for s, rs in by_subset.items()},
        "categories": cats,
    }


def evaluate_model(
    model: EvalModel,
    datasets: Sequence[Any],
    conf: dict[str, Any],
    progress: bool = True,
    keep: Sequence[str] = (),
    only: Collection[str] | None = None,
) -> tuple[EvalResult, dict[str, dict[str, Any]]]:
    """Match and score every test pair (or those whose :func:`pair_key` is in ``only``); also
    return the matches of the pairs in ``keep``.

    Returns the :class:`EvalResult` and ``{pair key: {"points0", "points1", "correct",
    "rot_err"}}`` for the kept pairs (keys: :func:`pair_key`): the predicted matches whose GT
    label is not ignored (-2), with ``correct`` from the GT labels (for pictures).
    """
    from adapt.pairs.rendered import MatchingPairs
    from synth.gt import KeypointLabeler

    pairs = MatchingPairs(list(datasets), model.features, KeypointLabeler(conf["labels"]))
    if only is not None:
        wanted = set(only)
        pairs = pairs.select(lambda rec: record_key(rec) in wanted)
    pairs.precompute(progress, desc=f"features ({model.name})")
    keep_set = set(keep)
    want = {i for i, r in enumerate(pairs.records) if record_key(r) in keep_set}
    captured: dict[int, np.ndarray] = {}

    def match(batch):
        m0 = np.asarray(model.match(batch)).astype(np.int64)
        i = int(batch["index"][0])
        if i in want:
            captured[i] = m0
        return m0

    estimator = PoseEstimator(conf["eval"]["pose"])
    result = evaluate_pairs(pairs, match, estimator, progress=progress, desc=f"eval {model.name}")
    viz: dict[str, dict[str, Any]] = {}
    for i, m0 in sorted(captured.items()):
        item = pairs[i]
        gt = item["gt_matches0"].numpy()
        k0, k1 = item["keypoints0"].numpy(), item["keypoints1"].numpy()
        sel = (m0 >= 0) & (gt != -2)
        viz[record_key(pairs.records[i])] = {
            "points0": np.round(k0[sel], 2),
            "points1": np.round(k1[m0[sel]], 2),
            "correct": m0[sel] == gt[sel],
            "rot_err": result.pairs[i]["rot_err"],
        }
    return result, viz


def val_objects(records: list[Any], val_ids: Sequence[str]) -> list[Any]:
    """The records of ``eval.val_ids`` among ``records`` (scanned under ``--meshes``)."""
    by_id = {r.mesh_id: r for r in records}
    missing = [i for i in val_ids if i not in by_id]
    if missing:
        raise EvalError(f"eval.val_ids not found under --meshes: {', '.join(missing[:5])}")
    return [by_id[i] for i in val_ids]


def run_eval(
    meshes: str | Path,
    ckpt: str,
    conf: dict[str, Any],
    out: str | Path,
    progress: bool = True,
    draw: int = 0,
) -> dict[str, Any]:
    """The whole ``adapt eval`` job; writes ``out/results.json`` and returns its content; with
    ``draw > 0`` also ``out/matches/<subset>_<k>.png`` of the first ``draw`` pairs per subset."""
    start = time.time()
    conf = check_values(merge(eval_schema(), conf), eval_checks())
    parse_baselines(conf["eval"]["baselines"])  # fail fast on a bad spec
    check_not_owned(out, "--out")
    out = check_output_dir(out, "--out")
    check_output_dir(conf["data"]["cache_dir"], "data.cache_dir")
    model = load_eval_model(ckpt, conf)
    records = scan_loadable(meshes, conf)
    objects, held = held_out_objects(records, conf["eval"]["test_ids"], model.card)
    if conf["eval"]["val_ids"]:
        val = val_objects(records, conf["eval"]["val_ids"])
        clash = sorted(set(conf["eval"]["val_ids"]) & {r.mesh_id for r in objects})
        if clash and conf["eval"]["test_ids"] is not None:
            raise EvalError(f"eval.val_ids include eval.test_ids: {', '.join(clash[:5])}")
        objects = [r for r in objects if r.mesh_id not in set(conf["eval"]["val_ids"])]
        held["excluded"] = sorted(set(held["excluded"]) | set(conf["eval"]["val_ids"]))
        if not objects:
            raise EvalError("no test object is left once eval.val_ids are taken out")
        validate_threshold(model, meshes, val, conf, progress)
    protocol = model_protocol(model, conf)
    check_eval_out(out, model, protocol.hash())
    with run_lock(out):  # one owner per --out
        datasets = render_test_sets(meshes, objects, conf, progress)
        result, _ = evaluate_model(model, datasets, conf, progress)
        if draw > 0:
            from adapt.evaluation.pictures import draw_rendered_pairs

            draw_rendered_pairs(model, datasets, conf, out / "matches", draw)
        results = {
            "format": RESULTS_FORMAT,
            "version": RESULTS_VERSION,
            "protocol": protocol.to_json(),
            "protocol_hash": protocol.hash(),
            "model": model.describe(),
            "meshes": str(meshes),
            "test_objects": [r.mesh_id for r in objects],
            "held_out": held,
            "estimator": result.estimator,
            "background": conf["render"]["background"],
            "config": conf,
            "summary": summarise(result.pairs),
            "pairs": result.pairs,
            "run": {
                "seconds": round(time.time() - start, 3),
                "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            },
        }
        write_json(out / "results.json", results)
    return json.loads(dump_json(results))


def check_eval_out(out: Path, model: EvalModel, protocol_hash: str) -> None:
    """``--out`` may hold the evaluation of the same model under the same protocol (a rerun
    replaces it), never another one: its ``results.json`` is not overwritten.

    Raises:
        EvalError: ``out/results.json`` is another model's or protocol's evaluation, or
            unreadable; the message names it and what to do.
    """
    path = Path(out) / "results.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
        old_model = (old.get("model") or {}).get("identity")
        old_hash = old.get("protocol_hash")
    except (OSError, ValueError, AttributeError):
        raise EvalError(
            f"--out {out} holds a results.json that cannot be read; choose another --out or "
            "remove it"
        ) from None
    same_model = json.loads(dump_json(old_model)) == json.loads(dump_json(model.identity))
    if not same_model or old_hash != protocol_hash:
        what = "another model" if not same_model else "the same model under another protocol"
        raise EvalError(
            f"--out {out} already holds an evaluation of {what} "
            f"({(old.get('model') or {}).get('name', '?')}); choose another --out or remove "
            f"{path}"
        )


# ----------------------------------------------------------------------------- printing
def _fmt(v: Any, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def subset_order(names: Sequence[str]) -> list[str]:
    """Hard before Easy (the paper's column order), then other ranges sorted."""
    rank = {"hard": 0, "easy": 1}
    return sorted(names, key=lambda s: (rank.get(s, 2), s))


def format_eval_table(results: dict[str, Any]) -> str:
    """The printed table of :func:`run_eval` results: per subset, then per category."""
    cols = [f"{name}@{t}" for name in ("acc", "acc_max", "auc") for t in THRESHOLDS]
    cols += ["precision", "recall", "failures", "near_identity"]
    heads = ["subset", "category", "pairs", *(metric_heading(c) for c in cols)]
    rows = []
    summ = results["summary"]
    for s in subset_order(list(summ["subsets"])):
        rows.append([s, "all", summ["subsets"][s]])
        for c, v in summ["categories"][s].items():
            rows.append(["", c, v])
    rows.append(["all", "all", summ["all"]])
    text = [
        [r[0], r[1], _fmt(r[2].get("n_pairs"))] + [_fmt(r[2].get(c)) for c in cols] for r in rows
    ]
    widths = [max(len(h), *(len(t[i]) for t in text)) for i, h in enumerate(heads)]
    line = "  ".join(
        h.ljust(w) if i < 2 else h.rjust(w) for i, (h, w) in enumerate(zip(heads, widths))
    )
    lines = [line, "-" * len(line)]
    for t in text:
        lines.append(
            "  ".join(
                x.ljust(w) if i < 2 else x.rjust(w) for i, (x, w) in enumerate(zip(t, widths))
            )
        )
    m = results["model"]
    head = [
        f"model: {m['name']} ({m['kind']}, matcher {m['matcher']}, guidance {m['guidance']})",
        f"pose estimator: {results['estimator']}",
        f"protocol: {results.get('protocol_hash', '-')} (operating point "
        f"{json.dumps((results.get('protocol') or {}).get('operating_point'))})",
        f"background: {results['background']['kind']}",
        f"test objects: {len(results['test_objects'])} ({results['held_out']['how']})",
        "rot acc = % of pairs with rotation error < threshold (deg; the paper's GSO metric); "
        "max(R,t) acc / auc = accuracy / AUC on max(rotation, translation-direction error); "
        "precision/recall % vs depth GT; failures = no pose; near_identity = estimated "
        "rotation within 1 deg of identity",
    ]
    return "\n".join(head + [""] + lines)
