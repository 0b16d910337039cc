"""The recipe schema: every section a recipe may hold, with its defaults and value checks.

A recipe is one YAML file with a section per stage (``data``, ``render``, ``features``,
``labels``, ``matcher``, ``train``, ``eval``, ``sweep``, ``photos``). Commands merge the whole
recipe against this schema, so a typo in any section is reported with the valid keys, whichever
command reads the file, and every value is checked (type, range, choices) before any work
starts.

This module assembles the schema from the ``default_conf`` of the components it configures
(renderer, features, labels, trainer, pose estimator) and holds the defaults of the sections
that belong to no single component (``data``, ``eval``, ``sweep``, ``photos``), so that
``finetune``, ``evaluation.run`` and ``sweep`` all import it and it imports none of them.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping, Sequence
from typing import Any

from adapt.evaluation.operating_point import DEFAULT_SE
from adapt.evaluation.pose import PoseEstimator
from adapt.pairs.rendered import FrozenFeatures
from adapt.training import Trainer
from synth.config import (
    Check,
    ConfigError,
    check_values,
    deep_update,
    load_recipe,
    merge,
    parse_overrides,
    prefixed,
)
from synth.gt import KeypointLabeler
from synth.pipeline import DEFAULT_RENDER_CONF, RENDER_CHECKS, drop_legacy_render_values

log = logging.getLogger("adapt.jobs.recipe")

#: The matcher of a recipe that names none (the bundled LightGlue-ALIKED weights).
DEFAULT_MATCHER = "lightglue"

#: Render seed offset of validation pairs (training 0, test ``eval.seed_offset`` 2000).
VAL_SEED_OFFSET = 1000

DATA_DEFAULTS: dict[str, Any] = {
    "instances": 10,  # training instances (objects) drawn from --meshes
    "category": None,  # only objects of this category (train and validation)
    "train_ids": None,  # explicit training mesh ids (overrides instances/seed)
    "val_instances": 5,  # held-out validation objects drawn from the rest
    "val_ids": None,  # explicit validation mesh ids
    "exclude_ids": None,  # never used (e.g. the test objects of an evaluation)
    "seed": 0,  # instance selection
    "pairs": {"easy": 10, "hard": 10},  # training pairs per instance, per baseline
    "val_pairs": {"easy": 3, "hard": 3},  # validation pairs per instance, per baseline
    # Validation pairs per instance and baseline on which the final match threshold (the
    # operating point, adapt.evaluation.operating_point) is chosen; None: the val_pairs. It is
    # rendered once per run, so it can be larger than val_pairs, which every validation during
    # training pays for.
    "threshold_pairs": None,
    "cache_dir": "cache",  # renders/ and features/ live here
    "train_keypoints": None,  # train on the top-k of the extracted keypoints (None: all)
    # Hard-example focus: every training pair of the listed subsets (None: all) that the base
    # matcher gets wrong (rotation error of at least min_err_deg, or no pose) appears factor
    # times per epoch. The base is scored once, before training, on the training pairs as it
    # trains on them, at the threshold the fine-tunes' rule picks for it on the validation
    # pairs. factor 1: off.
    "focus": {"factor": 1, "min_err_deg": 20.0, "subsets": None},
    # Posed photos of the target domain (a folder of COLMAP text models, `--val-photos`): the
    # kept checkpoint and the match threshold are chosen on them instead of on rendered
    # validation objects (none is rendered then). val_photo_pairs: pairs per photo object and
    # baseline (fewer where an object has fewer), drawn by photos.seed.
    "val_photos": None,
    "val_photo_pairs": {"easy": 30, "hard": 30},
}


#: Keys added to the recipe after runs were made without them, with the value that gives the
#: behaviour of those runs (``eval.val_threshold: model`` = validation at the matcher's
#: threshold, as before the key existed). At that value a key is left out wherever configs are
#: compared, so older runs keep their identity (adapt.studies.sweep) and older sweeps still merge
#: with newer ones (adapt.studies.report).
LEGACY_VALUES: dict[tuple[str, str], Any] = {
    ("eval", "val_threshold"): "model",
    # the rule picks each run's best checkpoint, so it is part of a run; runs of sweeps v5 / v6
    # (before the key, at one SE) keep their folders under eval.threshold_se=1
    ("eval", "threshold_se"): 1.0,
    # no hard-example focus, as before the key existed
    ("data", "focus"): DATA_DEFAULTS["focus"],
    # one lr for every trained parameter, as before the key existed
    ("train", "lr_factors"): {},
    # the shipped bases, as before the key existed (a fine-tune's config holds the sweep
    # section at its defaults; the base a sweep gives enters its run identity by sha256)
    ("sweep", "bases"): {},
    # validation on rendered objects, as before photo validation existed
    ("data", "val_photos"): None,
    ("data", "val_photo_pairs"): DATA_DEFAULTS["val_photo_pairs"],
    # photo evaluations drew eval.pairs_per_object pairs before the key; no fine-tune reads it
    ("photos", "pairs_per_object"): 30,
    # test renders without the recipe's ground plane, as before the key existed
    ("eval", "ground"): False,
    # likewise without its clutter
    ("eval", "clutter"): False,
}


#: Config keys that do not change the weights a fine-tune produces (left out of its identity).
RUN_IRRELEVANT = (
    ("data", "cache_dir"),
    # the operating point is chosen after training; run_state re-chooses a stale one
    ("data", "threshold_pairs"),
    ("features", "cache_dir"),
    ("features", "device"),
    ("train", "num_workers"),
    ("train", "progress"),
    ("train", "device"),
    ("train", "log_every"),
    # which weights stay on disk, not which are trained or kept as best
    ("train", "keep_validated"),
)


def drop_legacy_values(conf: dict[str, Any]) -> dict[str, Any]:
    """``conf`` (changed in place and returned) without the keys of :data:`LEGACY_VALUES`
    that hold their legacy value, nor those of the render section's own
    (:data:`synth.pipeline.LEGACY_RENDER_VALUES`)."""
    for (section, key), value in LEGACY_VALUES.items():
        if isinstance(conf.get(section), dict) and conf[section].get(key, value) == value:
            conf[section].pop(key, None)  # absent counts as the legacy value
    if isinstance(conf.get("render"), dict):
        conf["render"] = drop_legacy_render_values(conf["render"])
    return conf


#: Value checks of the data section (:func:`synth.config.check_values`).
DATA_CHECKS = {
    "instances": Check("int", low=1),
    "val_instances": Check("int", low=0),
    "seed": Check("int", low=0),
    "pairs.easy": Check("int", low=0),
    "pairs.hard": Check("int", low=0),
    "val_pairs.easy": Check("int", low=0),
    "val_pairs.hard": Check("int", low=0),
    "threshold_pairs.easy": Check("int", low=1),
    "threshold_pairs.hard": Check("int", low=1),
    "cache_dir": Check("str"),
    "train_keypoints": Check("int", low=1, optional=True),
    "focus.factor": Check("int", low=1),
    "focus.min_err_deg": Check("float", above=0),
    "val_photos": Check("str", optional=True),
    "val_photo_pairs.easy": Check("int", low=0),
    "val_photo_pairs.hard": Check("int", low=0),
}


def threshold_pairs(data: Mapping[str, Any]) -> dict[str, int]:
    """Validation pairs per object and baseline on which the operating point is chosen:
    ``data.threshold_pairs``, else ``data.val_pairs``.

    Raises:
        ConfigError: ``data.threshold_pairs`` names another baseline than ``data.val_pairs``.
    """
    chosen = data.get("threshold_pairs")
    if chosen is None:
        return {k: int(v) for k, v in data["val_pairs"].items()}
    unknown = sorted(set(chosen) - set(data["val_pairs"]))
    if unknown:
        raise ConfigError(
            f"data.threshold_pairs has unknown baseline(s) {', '.join(unknown)}; use the keys of "
            f"data.val_pairs ({', '.join(data['val_pairs'])}), e.g. "
            "data.threshold_pairs={easy: 16, hard: 16}"
        )
    return {k: int(v) for k, v in chosen.items()}


#: Default of ``eval.val_threshold`` (see :data:`EVAL_DEFAULTS`).
VAL_THRESHOLD = "grid"

EVAL_DEFAULTS: dict[str, Any] = {
    "test_ids": None,  # explicit held-out mesh ids (else: all objects not in the card)
    "baselines": ["easy", "hard"],  # subsets: easy (15-45 deg), hard (60-90 deg) or "LO,HI"
    "pairs_per_object": 10,  # test pairs per object and baseline
    "seed_offset": 2000,  # render seed offset: test views differ from train (0) and val (1000)
    # Camera effects (render.effects) on the rendered test pairs too. Off: they are training
    # augmentation, and test renders stay the clean renders every table so far was measured
    # on (as GSO scans are rendered in the paper); photos (--photos) test the real thing.
    "camera_effects": False,
    # The ground plane (render.ground) under the rendered test objects too; off for the same
    # reason: a recipe with a ground is scored on the pairs one without it is scored on.
    "ground": False,
    # Clutter (render.clutter) in the rendered test pairs too; off for the same reason.
    "clutter": False,
    "mnn_ratio": None,  # Lowe ratio for the +mnn baselines (e.g. 0.8), None = off
    "which": "best",  # checkpoint weights: best | last
    # Match-score threshold at test time for every learned matcher (None = each model's own
    # matcher.filter_threshold), or per matcher name ({lightglue: 0.02}); one value for the
    # zero-shot and the fine-tuned model of a matcher keeps their comparison fair.
    "match_threshold": None,
    # Keypoints per image for every model (None = each checkpoint's own, from its card); one
    # value for all rows compares matchers on the same keypoints.
    "max_keypoints": None,
    "device": "auto",  # auto | cpu | cuda
    # Validation objects on which a model without a chosen threshold (a base, zero-shot) gets
    # one by the fine-tunes' rule (adapt.evaluation.operating_point); e.g. a fine-tune card's
    # instances.val, so that both rows of a gain are validated alike. None: no such choice.
    "val_ids": None,
    # How a fine-tune validates each checkpoint: "grid" at the checkpoint's own operating point
    # (the threshold that adapt.evaluation.operating_point chooses on the validation pairs, as
    # the card's final one is), "model" at the matcher's filter_threshold. A fine-tune moves its
    # best threshold (OmniGlue on YCB: 0.2 -> 0.1), so "model" can rank checkpoints by how
    # well they suit the base's threshold rather than by how well they match.
    "val_threshold": VAL_THRESHOLD,
    # The operating-point rule: the lowest grid threshold within this many paired standard
    # errors of the best one's score on the validation pairs (for every validated checkpoint,
    # the card's final threshold and a zero-shot row's). 1 reproduces sweeps v5 / v6.
    "threshold_se": DEFAULT_SE,
    "pose": PoseEstimator.default_conf,
}

#: Value checks of the eval section (:func:`synth.config.check_values`).
EVAL_CHECKS = {
    "pairs_per_object": Check("int", low=1),
    "seed_offset": Check("int", low=0),
    "camera_effects": Check("bool"),
    "ground": Check("bool"),
    "clutter": Check("bool"),
    "mnn_ratio": Check("float", above=0, high=1, optional=True),
    "which": Check("str", choices=("best", "last")),
    "val_threshold": Check("str", choices=("grid", "model")),
    "threshold_se": Check("float", low=0),
    "max_keypoints": Check("int", low=1, optional=True),
}


#: ``adapt eval --photos`` (:mod:`adapt.jobs.evaluate_photos`).
PHOTO_DEFAULTS: dict[str, Any] = {
    "max_size": 1024,  # longer image side (px) for feature extraction; larger photos shrink
    "seed": 0,  # seed of the pair draw per object and subset
    # photo pairs per object and subset (fewer where an object has fewer): `adapt eval
    # --photos` (its --pairs-per-object) and `adapt sweep --photos`
    "pairs_per_object": 30,
}

PHOTO_CHECKS = {
    "max_size": Check("int", low=1, optional=True),
    "seed": Check("int", low=0),
    "pairs_per_object": Check("int", low=1),
}

SWEEP_DEFAULTS: dict[str, Any] = {
    "instances": [0, 10, 20, 30],  # training instances per fine-tune (0 = base, zero-shot)
    # None: lightglue, plus omniglue / superglue where checkpoints/base/<name> exists
    "matchers": None,
    "baselines": [],  # reference rows on the same test pairs: sift+mnn, aliked+mnn
    "test_ids": None,  # explicit test objects (else a seeded test_fraction of the objects)
    "test_fraction": 0.3,
    # The paper's split: train (and validate, tune) on objects of this category, test on every
    # object of the other categories. None: one pool of all categories (data.category filters
    # the whole folder first).
    "train_category": None,
    # Tuning objects, for recipe choices (bench/recipe_ablations.py), disjoint from the test,
    # validation and training objects by construction: this many from the end of the pool
    # order; None = every pool object that the largest fine-tune does not use.
    "tune_instances": None,
    # Base checkpoint folder per matcher name, e.g. {omniglue: runs/pretrain/og-superpoint}:
    # its zero-shot row and the start of its fine-tunes (a matcher absent here: its shipped
    # base, checkpoints/base/<name>; lightglue: its bundled weights).
    "bases": {},
    "seed": 0,  # split and picture selection
    "viz_pairs": 2,  # test pairs per subset drawn in matches_*.png
    # Every matcher on the recipe's number of keypoints (features.extractor.max_keypoints),
    # also bases pretrained with another count, so that the rows differ only in the matcher.
    "same_keypoints": True,
}


def finetune_schema() -> dict[str, Any]:
    return {
        "data": DATA_DEFAULTS,
        "render": DEFAULT_RENDER_CONF,
        # cache_dir None: features go to data.cache_dir/features with the renders.
        "features": {
            **FrozenFeatures.default_conf,
            # open: each extractor / guidance model checks its own keys when it is built
            "extractor": {"__open__": True, **FrozenFeatures.default_conf["extractor"]},
            "guidance": {"__open__": True, **FrozenFeatures.default_conf["guidance"]},
            "cache_dir": None,
        },
        "labels": KeypointLabeler.default_conf,
        "matcher": {"__open__": True, "name": DEFAULT_MATCHER},
        "train": {**Trainer.default_conf, "best_metric": "acc_mean", "best_mode": "max"},
        "eval": {
            "pose": PoseEstimator.default_conf,
            "val_threshold": VAL_THRESHOLD,
            "threshold_se": DEFAULT_SE,
        },
    }


def finetune_checks() -> dict[str, Check]:
    """Value checks of the sections of :func:`finetune_schema` (dotted keys)."""
    return {
        **prefixed("data.", DATA_CHECKS),
        **prefixed("render.", RENDER_CHECKS),
        "features.extractor.max_keypoints": Check("int", low=1, optional=True),
        "labels.pos_th": Check("float", above=0),
        "labels.neg_th": Check("float", above=0),
        **prefixed("train.", Trainer.conf_checks),
        "eval.val_threshold": EVAL_CHECKS["val_threshold"],
        "eval.threshold_se": EVAL_CHECKS["threshold_se"],
    }


def eval_schema() -> dict[str, Any]:
    """The recipe schema of ``adapt eval`` / ``adapt sweep``: the fine-tuning sections
    (:func:`finetune_schema`) with the full ``eval`` section, ``sweep`` and ``photos``."""
    schema = finetune_schema()
    schema["eval"] = copy.deepcopy(EVAL_DEFAULTS)
    schema["sweep"] = copy.deepcopy(SWEEP_DEFAULTS)
    schema["photos"] = copy.deepcopy(PHOTO_DEFAULTS)
    return schema


def eval_checks() -> dict[str, Check]:
    """Value checks of :func:`eval_schema`: the fine-tuning sections' and ``eval``'s."""
    return {
        **finetune_checks(),
        **prefixed("eval.", EVAL_CHECKS),
        **prefixed("photos.", PHOTO_CHECKS),
    }


def recipe_schema() -> dict:
    """All sections (:func:`eval_schema`): what every command's config is merged against."""
    return eval_schema()


def recipe_checks() -> dict[str, Check]:
    """The value checks of every section (:func:`eval_checks`)."""
    return eval_checks()


def retarget(conf: Mapping[str, Any], matcher: str) -> dict[str, Any]:
    """``conf`` (a recipe, merged or as read from its file) retargeted to matcher ``matcher``.

    The matcher section becomes that matcher's own defaults and ``train.train_params`` trains
    all of its parameters: both name the recipe's own matcher (its options, its layers), which
    another matcher may not have. Returns ``conf`` unchanged when it already names ``matcher``.
    Command-line overrides are merged after this (:func:`config_with`), so an explicit
    ``matcher.*`` or ``train.train_params`` for the new matcher is kept.
    """
    section = conf.get("matcher") or {}
    if matcher == section.get("name", DEFAULT_MATCHER):
        return dict(conf)
    out = {**conf, "matcher": {"name": matcher}}
    if (conf.get("train") or {}).get("train_params", "all") != "all":
        log.warning("matcher %s: the recipe's train.train_params (for its own matcher, %s) "
                    "reset to 'all'", matcher, section.get("name"))  # fmt: skip
        out["train"] = {**conf["train"], "train_params": "all"}
    return out


def build_config(
    recipe: str | None, overrides: Sequence[str] | None = None, matcher: str | None = None
) -> dict:
    """Defaults < recipe file (retargeted to ``matcher``, :func:`retarget`) < ``key=value``
    overrides, checked against :func:`recipe_schema` (keys) and :func:`recipe_checks` (values)."""
    return config_with(recipe, parse_overrides(list(overrides or [])), matcher=matcher)


def config_with(
    recipe: str | None, overrides: Mapping[str, Any], matcher: str | None = None
) -> dict:
    """:func:`build_config` with Python keyword overrides: whole sections
    (``{"train": {"steps": 40}}``) or dotted keys (``{"train.steps": 40}``), values as given."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        for p in reversed(parts[1:]):
            value = {p: value}
        nested = deep_update(nested, {parts[0]: value})
    conf = load_recipe(recipe) if recipe else {}
    if matcher is not None:
        conf = retarget(conf, matcher)
    return check_values(merge(recipe_schema(), deep_update(conf, nested)), recipe_checks())


def finetune_part(conf: dict[str, Any]) -> dict[str, Any]:
    """The sections of a full config that :class:`adapt.jobs.finetune.FinetuneJob` accepts."""
    out = {k: copy.deepcopy(conf[k]) for k in finetune_schema() if k in conf}
    out["eval"] = {
        "pose": copy.deepcopy(conf["eval"]["pose"]),
        "val_threshold": conf["eval"].get("val_threshold", VAL_THRESHOLD),
        "threshold_se": conf["eval"].get("threshold_se", DEFAULT_SE),
    }
    return out
