"""``adapt finetune``: low-shot adaptation of a matcher to the domain of a folder of meshes.

1. choose N training instances (deterministic by seed, optionally within one category) and
   held-out validation instances;
2. render training and validation pairs with ``synth`` (cached: reruns reuse them);
3. compute the frozen features once (feature cache);
4. fine-tune only the matcher (the extractor and DINOv2 stay frozen, in eval mode);
5. validate on the held-out instances every ``train.val_every`` steps, keep the best (or, with
   ``data.val_photos`` / ``--val-photos``, on posed photos of the target domain);
6. write ``best``/``last`` safetensors and a JSON card into the output folder.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adapt.core.device import resolve_device
from adapt.core.protocol import Protocol, make_protocol, scored_pairs_spec
from adapt.evaluation.evaluate import EvalResult, evaluate_pairs, matcher_fn
from adapt.evaluation.operating_point import (
    DEFAULT_SE,
    THRESHOLD_GRID,
    choose_match_threshold,
    rule_text,
)
from adapt.evaluation.pose import PoseEstimator
from adapt.jobs.recipe import (
    RUN_IRRELEVANT,
    VAL_SEED_OFFSET,
    VAL_THRESHOLD,
    config_with,
    drop_legacy_values,
    recipe_checks,
    recipe_schema,
    threshold_pairs,
)
from adapt.models import MATCHERS, get_matcher
from adapt.pairs.photos import photo_set_spec
from adapt.pairs.rendered import FrozenFeatures, MatchingPairs, collate, render_sets
from adapt.training import Trainer, load_weights, lr_groups, read_card, select_trainable
from adapt.training.checkpoint import atomic_write_text, write_card
from adapt.training.checkpoint_folder import (
    CheckpointMismatch,
    card_core,
    checkpoint_card,
    checkpoint_weights,
    default_base,
    load_base,
)
from adapt.training.engine import SELECTION_KEYS
from adapt.training.lock import run_lock
from synth.config import ConfigError, check_values, merge
from synth.gt import KeypointLabeler
from synth.meshes import MeshError, MeshRecord, load_mesh, scan_meshes
from synth.outputs import check_output_dir

log = logging.getLogger("adapt.finetune")


class FinetuneError(RuntimeError):
    """Bad input detected before any long work."""


# ----------------------------------------------------------------------------- instances
def select_instances(
    records: list[MeshRecord], data: dict[str, Any]
) -> tuple[list[MeshRecord], list[MeshRecord]]:
    """Training and validation objects, deterministic by ``data.seed``."""
    by_id = {r.mesh_id: r for r in records}
    exclude = set(data["exclude_ids"] or [])
    pool = [r for r in records if r.mesh_id not in exclude]
    if data["category"] is not None:
        pool = [r for r in pool if r.category == data["category"]]
        if not pool:
            cats = sorted({r.category for r in records})
            raise FinetuneError(
                f"no meshes of category {data['category']!r}; categories found: "
                f"{', '.join(cats[:20])}"
            )

    def pick(ids: list[str], what: str) -> list[MeshRecord]:
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise FinetuneError(f"{what} not found under --meshes: {', '.join(missing[:5])}")
        # explicit ids obey the same guards as drawn ones: exclude_ids often lists test objects
        excluded = [i for i in ids if i in exclude]
        if excluded:
            raise FinetuneError(
                f"data.{what} names objects that data.exclude_ids excludes (held out, e.g. test "
                f"objects): {', '.join(excluded[:5])}; drop them from one of the two lists"
            )
        category = data["category"]
        other = [i for i in ids if category is not None and by_id[i].category != category]
        if other:
            raise FinetuneError(
                f"data.{what} names objects outside data.category={category!r}: "
                f"{', '.join(f'{i} ({by_id[i].category})' for i in other[:5])}; drop them or "
                "set data.category=null"
            )
        return [by_id[i] for i in ids]

    order = np.random.default_rng(data["seed"]).permutation(len(pool))
    shuffled = [pool[i] for i in order]
    if data["train_ids"] is not None:
        train = pick(list(data["train_ids"]), "train_ids")
    else:
        n = int(data["instances"])
        if n < 1:
            raise FinetuneError(f"--instances must be >= 1, got {n}")
        if n > len(shuffled):
            raise FinetuneError(
                f"data.instances={n} (--instances) but only {len(shuffled)} loadable meshes are "
                "available under --meshes"
                + (f" in category {data['category']!r}" if data["category"] else "")
            )
        train = shuffled[:n]
    train_set = {r.mesh_id for r in train}
    if data["val_ids"] is not None:
        val = pick(list(data["val_ids"]), "val_ids")
        clash = train_set & {r.mesh_id for r in val}
        if clash:
            raise FinetuneError(f"validation ids overlap the training ids: {sorted(clash)[:5]}")
    else:
        rest = [r for r in shuffled if r.mesh_id not in train_set]
        wanted = int(data["val_instances"])
        val = rest[:wanted]
        if wanted and not val:
            raise FinetuneError(
                f"data.instances={len(train)} uses all {len(shuffled)} available meshes, so none "
                f"is left for validation (data.val_instances={wanted}). Lower data.instances "
                "(--instances), add meshes, or set data.val_instances=0 to train without "
                "validation"
            )
        if len(val) < wanted:
            log.warning("only %d of data.val_instances=%d validation objects are left after "
                        "the %d training objects", len(val), wanted, len(train))  # fmt: skip
    if data.get("val_photos"):
        return train, []  # validated on photos: no rendered validation object
    if not val:
        log.warning("no validation objects (data.val_instances=0): the 'best' checkpoint is "
                    "chosen by training loss")  # fmt: skip
    return train, val


def check_loadable(records: list[MeshRecord]) -> tuple[list[MeshRecord], dict[str, str]]:
    """Load each object once; return the loadable ones and the errors of the others."""
    ok, errors = [], {}
    for r in records:
        try:
            load_mesh(r)
            ok.append(r)
        except MeshError as e:
            errors[r.mesh_id] = str(e)
    return ok, errors


# ----------------------------------------------------------------------------- rendering
# ----------------------------------------------------------------------------- validation
def pose_validation(
    pairs: MatchingPairs,
    estimator: PoseEstimator,
    device,
    progress: bool,
    threshold: str = VAL_THRESHOLD,
    n_se: float = DEFAULT_SE,
):
    """``validate(model)`` for the trainer: pose accuracy on the validation pairs.

    ``threshold``: ``"grid"`` scores each checkpoint at its own operating point (the threshold
    :func:`choose_match_threshold` picks on these pairs at ``n_se`` standard errors, logged as
    ``threshold``), so the best checkpoint is chosen by the same rule as its final threshold;
    ``"model"`` at the matcher's ``filter_threshold``.
    """

    def validate(model) -> dict[str, float]:
        if threshold == "grid":
            chosen = choose_match_threshold(model, pairs, device, estimator, n_se=n_se)
            s = dict(chosen["summary"])
            s["threshold"] = chosen["match_threshold"]
        else:
            result: EvalResult = evaluate_pairs(
                pairs, matcher_fn(model, device), estimator, progress=progress, desc="validate"
            )
            s = result.summary()
        s["acc_mean"] = float(np.mean([s["acc@5"], s["acc@10"], s["acc@20"]]))
        return {k: float(v) for k, v in s.items()}

    return validate


def focus_counts(rows: Sequence[Mapping[str, Any]], focus: Mapping[str, Any]) -> list[int]:
    """Times each training pair appears per epoch under ``data.focus``.

    Args:
        rows: the base's outcome per training pair, in training-set order: ``subset`` and
            ``rot_err`` (deg; inf where no pose was found).
        focus: ``factor``, ``min_err_deg`` and ``subsets`` (None: every subset).

    Returns:
        ``factor`` for a pair of a focused subset whose rotation error is at least
        ``min_err_deg`` (or not finite), 1 for every other pair.
    """
    subsets, factor = focus.get("subsets"), int(focus["factor"])
    return [
        factor
        if (subsets is None or r["subset"] in subsets)
        and not float(r["rot_err"]) < float(focus["min_err_deg"])
        else 1
        for r in rows
    ]


def photo_model_hashes(photos: str | Path) -> dict[str, str]:
    """``{object: sha256}`` of the COLMAP models under ``photos`` (``data.val_photos``).

    Raises:
        FinetuneError: no such folder or no model in it, with what to pass instead.
    """
    from adapt.pairs.colmap import ColmapError
    from adapt.pairs.photos import PhotoPairs

    if not Path(photos).is_dir():
        raise FinetuneError(
            f"--val-photos {photos} (data.val_photos) is not a folder; pass a folder of COLMAP "
            "text models, one per object (see README, Real photos)"
        )
    try:
        return PhotoPairs.hashes_of(photos)
    except ColmapError as e:
        raise FinetuneError(f"--val-photos {photos} (data.val_photos): {e}") from e


def photo_validation_pairs(conf: Mapping[str, Any], features: FrozenFeatures) -> Any:
    """The :class:`adapt.jobs.evaluate_photos.PhotoPairs` of ``data.val_photos``: per object and
    baseline of ``data.val_photo_pairs`` up to that many pairs, drawn by ``photos.seed``.

    Raises:
        FinetuneError: no photo pair of any object lies in those baselines.
    """
    from adapt.pairs.photos import PhotoPairs

    data = conf["data"]
    wanted = {k: int(v) for k, v in data["val_photo_pairs"].items() if int(v) > 0}
    pairs = PhotoPairs(data["val_photos"], features, list(wanted), wanted,
                       conf["photos"]["max_size"], conf["photos"]["seed"])  # fmt: skip
    if not len(pairs):
        raise FinetuneError(
            f"no photo pair under --val-photos {data['val_photos']} has a relative rotation in "
            f"the baselines of data.val_photo_pairs ({', '.join(wanted) or 'none'}); photograph "
            "the objects from more directions or set data.val_photo_pairs"
        )
    return pairs


#: What a resumed run may change (and records): how long it trains and how it validates,
#: logs, loads and where it caches, and the rule that picks ``best`` among kept weights; every
#: other key (objects, pairs, renders, features, matcher, the optimisation) is the run's.
RESUMABLE_CHANGES = (
    *RUN_IRRELEVANT,
    ("train", "steps"),
    ("train", "val_every"),
    ("train", "checkpoint_every"),
    *(("train", k) for k in SELECTION_KEYS),
)


def _flat(conf: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in conf.items():
        if isinstance(v, Mapping) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def resume_changes(stored: Mapping[str, Any], conf: Mapping[str, Any]) -> dict[str, list[Any]]:
    """The dotted keys whose values differ between a run's stored recipe and ``conf``, as
    ``{key: [stored, new]}`` (legacy values count as absent, :func:`drop_legacy_values`)."""
    a = _flat(drop_legacy_values(json.loads(json.dumps(dict(stored), default=str))))
    b = _flat(drop_legacy_values(json.loads(json.dumps(dict(conf), default=str))))
    return {k: [a.get(k), b.get(k)] for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


#: Recipe keys that hold a path: a resume resolves them against the folder the run started in.
PATH_KEYS: tuple[tuple[str, ...], ...] = (
    ("data", "cache_dir"),
    ("data", "val_photos"),
    ("features", "cache_dir"),
    ("render", "background", "image_dir"),
    ("render", "ground", "texture", "image_dir"),
    ("render", "clutter", "texture", "image_dir"),
)
#: Values of :data:`PATH_KEYS` that are names, not paths.
PATH_NAMES = ("debian",)


def resolve_paths(conf: Mapping[str, Any], cwd: str | Path | None) -> dict[str, Any]:
    """A copy of ``conf`` whose relative :data:`PATH_KEYS` are absolute, resolved against
    ``cwd`` (the folder a run started in; None: left as they are)."""
    out = copy.deepcopy(dict(conf))
    if cwd is None:
        return out
    for key in PATH_KEYS:
        parent = out
        for k in key[:-1]:
            parent = parent.get(k) if isinstance(parent, dict) else None
        value = parent.get(key[-1]) if isinstance(parent, dict) else None
        if isinstance(value, str) and value and value not in PATH_NAMES:
            path = Path(value).expanduser()
            parent[key[-1]] = str(path if path.is_absolute() else Path(cwd) / path)
    return out


def check_resume(card: Mapping[str, Any], conf: Mapping[str, Any], out: Path) -> dict[str, list]:
    """The changes a ``--resume`` of the run whose card is ``card`` makes (only those of
    :data:`RESUMABLE_CHANGES`, returned to be recorded).

    Raises:
        FinetuneError: another key differs; the message names each with both values.
    """
    allowed = {".".join(k) for k in RESUMABLE_CHANGES}
    # paths compare as resolved where each was given (a resume from another folder)
    stored = resolve_paths(card.get("recipe") or {}, card.get("cwd"))
    changes = resume_changes(stored, resolve_paths(conf, os.getcwd()))
    if (conf.get("data") or {}).get("train_ids") is not None:
        # explicit training objects: the exclusion list only guards them (a sweep's lists
        # the tuning objects, which depend on its largest instance count)
        allowed.add("data.exclude_ids")
    refused = {k: v for k, v in changes.items() if not any(k == a or k.startswith(a + ".")
                                                            for a in allowed)}  # fmt: skip
    if refused:
        listed = "; ".join(f"{k}: {v[0]!r} -> {v[1]!r}" for k, v in list(refused.items())[:8])
        more = f" (and {len(refused) - 8} more)" if len(refused) > 8 else ""
        raise FinetuneError(
            f"--resume continues the run in {out} as it was configured, but these settings "
            f"differ from its card: {listed}{more}. Drop them (the run's own values are used "
            "when no override is given) or start a new --out"
        )
    return {k: v for k, v in changes.items() if k not in refused}


def resume_config(out: str | Path, overrides: Sequence[str] = ()) -> dict[str, Any] | None:
    """The configuration of ``adapt finetune --resume`` into ``out``: the run's stored recipe
    (from its card) with ``overrides`` (``key=value``) on top, so a resume needs no repeated
    overrides; its relative paths resolved against the folder the run started in (the card's
    ``cwd``), so a resume from another folder reads the same caches and photos. None when
    ``out`` holds no card yet."""
    from synth.config import deep_update, parse_overrides

    path = Path(out) / "card.json"
    if not path.is_file():
        return None
    card = read_card(out)
    if card.get("kind", "finetune") != "finetune":
        raise FinetuneError(
            f"--out {out} holds an `adapt {card['kind']}` checkpoint, not a fine-tune to resume; "
            f"choose a new --out (to start from it: --base {out})"
        )
    if "recipe" not in card:
        raise FinetuneError(f"{path} holds no recipe to resume from; start a new --out")
    stored = resolve_paths(card["recipe"], card.get("cwd"))
    return deep_update(stored, parse_overrides(list(overrides)))


# ----------------------------------------------------------------------------- main entry
class FinetuneJob:
    """One fine-tuning run, in three stages so that bad input fails before any long work.

    ``FinetuneJob(...)`` checks the inputs and builds the matcher and the frozen features;
    :meth:`prepare` renders and extracts (both cached); :meth:`fit` trains and writes the
    checkpoint folder. :func:`run_finetune` does all three.
    """

    def __init__(
        self,
        meshes: str | Path,
        conf: dict[str, Any],
        out: str | Path,
        base: str | Path | None = None,
        resume: bool = False,
        progress: bool = True,
    ):
        self.conf = conf = check_values(merge(recipe_schema(), conf), recipe_checks())
        self.meshes, self.out = Path(meshes), Path(out)
        self.resume, self.progress = resume, progress
        data = conf["data"]
        if not any(int(v) for v in dict(data["pairs"]).values()):  # before any render
            raise FinetuneError(
                f"data.pairs={dict(data['pairs'])} asks for no training pairs; give at least one "
                "subset a count, e.g. data.pairs.easy=12"
            )
        matcher_conf = dict(conf["matcher"])
        self.name = name = matcher_conf.pop("name")
        if name not in MATCHERS:
            raise ConfigError(f"unknown matcher {name!r}; one of {', '.join(MATCHERS)}")

        if not self.meshes.is_dir():
            raise FinetuneError(f"--meshes {self.meshes} is not a folder")
        records = scan_meshes(self.meshes, conf["render"]["categories_csv"])
        if not records:
            raise FinetuneError(
                f"no meshes (OBJ, GLB/GLTF, PLY) under {self.meshes}; see docs/dataset-format.md"
            )
        if base is not None:
            base_name = checkpoint_card(base).get("matcher", {}).get("name")
            if base_name != name:
                raise CheckpointMismatch(
                    f"--base {base} is a {base_name or 'unknown'} checkpoint, not {name}; pass "
                    f"a {name} checkpoint or --matcher {base_name}"
                )
        # Checked, not created: a run that fails a later check leaves no empty --out behind.
        check_output_dir(self.out, "--out")
        check_output_dir(data["cache_dir"], "data.cache_dir")
        if not resume and (self.out / "checkpoint.json").exists():
            raise FinetuneError(
                f"{self.out} already holds a run; pass --resume or choose another --out"
            )
        #: the changes this resume makes to the run's settings (recorded in the card)
        self.resumes: list[dict[str, Any]] = []
        if resume and (self.out / "card.json").is_file():
            old = read_card(self.out)
            changed = check_resume(old, conf, self.out)
            self.resumes = list(old.get("resumes") or [])
            if changed:
                self.resumes.append({"changed": changed})

        loadable, self.skipped = check_loadable(records)
        if not loadable:
            raise FinetuneError(
                "no mesh under --meshes could be loaded:\n  " + "\n  ".join(self.skipped.values())
            )
        for msg in self.skipped.values():
            log.warning("skipping: %s", msg)
        self.train_objs, self.val_objs = select_instances(loadable, data)
        if resume and (self.out / "card.json").is_file():
            split = read_card(self.out).get("instances") or {}
            now = {"train": [r.mesh_id for r in self.train_objs],
                   "val": [r.mesh_id for r in self.val_objs]}  # fmt: skip
            if split and split != now:
                raise FinetuneError(
                    f"--resume: --meshes {self.meshes} gives other training / validation "
                    f"objects than the run in {self.out} was trained on ({now['train'][:3]}... "
                    f"against {split.get('train', [])[:3]}...); pass the mesh folder it was "
                    "trained on"
                )
        #: data.val_photos: the photo models that validate (checked before any work)
        self.val_photos: dict[str, str] | None = None
        if data["val_photos"]:
            self.val_photos = photo_model_hashes(data["val_photos"])
        threshold_pairs(data)  # a misspelt baseline fails here, not after training
        focused = data["focus"]["subsets"]
        if focused is not None and (
            isinstance(focused, str) or not set(focused) <= set(data["pairs"])
        ):
            raise ConfigError(
                f"data.focus.subsets={focused!r}: expected a list of the training subsets "
                f"(keys of data.pairs: {', '.join(data['pairs'])}), e.g. "
                "data.focus.subsets=[easy], or null for all"
            )

        if name != "lightglue":
            # Build the architecture the base was trained with (size, guidance, input width);
            # the recipe's matcher keys still win.
            base_card = checkpoint_card(base if base is not None else default_base(name))
            matcher_conf = {**base_card["matcher"]["conf"], **matcher_conf}
        self.model = get_matcher(name, matcher_conf)
        self.base_entry = load_base(self.model, name, base, conf["features"])
        # train_params and train.lr_factors name this model's parameters: a misspelt pattern
        # fails here, before the renders (the trainer selects the same ones again)
        train = conf["train"]
        lr_groups(select_trainable(self.model, train["train_params"]), train["lr_factors"])
        fconf = dict(conf["features"])
        fconf["cache_dir"] = fconf.get("cache_dir") or str(Path(data["cache_dir"]) / "features")
        self.features = FrozenFeatures(fconf)
        if "dino0" in self.model.required_inputs and self.features.dino is None:
            raise ConfigError(
                f"matcher {name} is configured with DINOv2 guidance but "
                "features.guidance.name is none; set features.guidance.name=dinov2"
            )
        self.device = resolve_device(conf["train"]["device"])
        self.train_pairs: MatchingPairs | None = None
        self.val_pairs: MatchingPairs | None = None
        #: what the trainer samples: the training pairs, focused pairs repeated (data.focus)
        self.train_set: MatchingPairs | None = None
        self.focus: dict[str, Any] | None = None

    def prepare(self) -> None:
        """Render training and validation pairs and compute their frozen features (cached)."""
        conf, data = self.conf, self.conf["data"]
        cache = Path(data["cache_dir"])
        train_sets = render_sets(
            self.meshes, self.train_objs, conf["render"], data["pairs"], cache, self.progress
        )
        val_sets = []
        if self.val_photos is not None:
            self.val_pairs = photo_validation_pairs(conf, self.features)
        elif self.val_objs:
            # Other seeds than training, so validation never sees a training view.
            val_sets = render_sets(
                self.meshes, self.val_objs, conf["render"], data["val_pairs"], cache,
                self.progress, seed_offset=VAL_SEED_OFFSET,
            )  # fmt: skip
        labeler = KeypointLabeler(conf["labels"])
        self.train_pairs = MatchingPairs(
            train_sets, self.features, labeler, max_keypoints=data["train_keypoints"]
        )
        if len(self.train_pairs) == 0:
            raise FinetuneError("no training pairs could be rendered; see the warnings above")
        if self.val_photos is None:
            self.val_pairs = MatchingPairs(val_sets, self.features, labeler)
        assert self.val_pairs is not None
        self.train_pairs.precompute(self.progress, desc="features (train)")
        if len(self.val_pairs):
            self.val_pairs.precompute(self.progress, desc="features (val)")
        self.train_set = self.train_pairs
        if int(data["focus"]["factor"]) > 1:
            rows, threshold = self.base_outcome()
            counts = focus_counts(rows, data["focus"])
            self.train_set = self.train_pairs.repeat(counts)
            focused = [r["subset"] for r, c in zip(rows, counts) if c > 1]
            self.focus = {
                **data["focus"],
                "base_threshold": threshold,
                "focused_pairs": {k: focused.count(k) for k in data["pairs"]},
                "samples_per_epoch": len(self.train_set),
            }
            log.info("data.focus: %s of %d training pairs repeated %dx (%d samples per epoch)",
                     self.focus["focused_pairs"], len(rows), data["focus"]["factor"],
                     len(self.train_set))  # fmt: skip

    def base_outcome(self) -> tuple[list[dict[str, Any]], float]:
        """The base's rotation error on each training pair, as it trains on them, and the match
        threshold it was scored at (cached).

        Scored at the threshold the fine-tunes' rule picks for the base on the validation pairs
        (its step-0 operating point; the matcher's own threshold without validation pairs).
        The cache in ``data.cache_dir/focus`` is keyed by the base weights, the protocol and the
        training pairs, so a resumed run focuses on the same pairs.
        """
        conf = self.conf
        pairs = self.train_pairs
        assert pairs is not None and self.val_pairs is not None
        key = json.dumps(
            {
                "base": self.base_entry["sha256"],
                "protocol": self.validation_protocol().hash(16),
                "pairs": [[str(root.name), rec.pair_id] for root, rec in pairs.items],
                "train_keypoints": pairs.max_keypoints,
            },
            sort_keys=True,
        )
        path = Path(conf["data"]["cache_dir"]) / "focus" / (
            hashlib.sha256(key.encode()).hexdigest()[:16] + ".json"
        )  # fmt: skip
        if path.is_file():
            cached = json.loads(path.read_text())
            return cached["pairs"], cached["threshold"]
        estimator = PoseEstimator(conf["eval"]["pose"])
        old = float(self.model.conf["filter_threshold"])
        threshold = old
        if len(self.val_pairs) and conf["eval"]["val_threshold"] == "grid":
            threshold = choose_match_threshold(
                self.model, self.val_pairs, self.device, estimator,
                n_se=conf["eval"]["threshold_se"],
            )["match_threshold"]  # fmt: skip
        self.model.set_filter_threshold(threshold)
        try:
            result = evaluate_pairs(
                pairs, matcher_fn(self.model.to(self.device), self.device), estimator,
                progress=self.progress, desc="base on training pairs (data.focus)",
            )  # fmt: skip
        finally:
            self.model.set_filter_threshold(old)
        rows = [{k: r[k] for k in ("pair_id", "subset", "rot_err")} for r in result.pairs]
        path.parent.mkdir(parents=True, exist_ok=True)
        # json, not the strict atomic_write_json: a pair without a pose has rot_err inf
        atomic_write_text(
            path, json.dumps({"key": json.loads(key), "threshold": threshold, "pairs": rows})
        )
        return rows, threshold

    def card(self) -> dict[str, Any]:
        return {
            "kind": "finetune",
            **card_core(self.name, self.model, self.features, self.base_entry),
            "recipe": self.conf,
            # where the recipe's relative paths resolve (a resume from elsewhere uses it)
            "cwd": os.getcwd(),
            "meshes": str(self.meshes),
            "instances": {
                "train": [r.mesh_id for r in self.train_objs],
                "val": [r.mesh_id for r in self.val_objs],
            },
            "pairs": {"train": len(self.train_pairs or []), "val": len(self.val_pairs or [])},
            "validation": self.validation_source(),
            **({"focus": self.focus} if self.focus else {}),
            **({"resumes": self.resumes} if self.resumes else {}),
            "skipped_meshes": self.skipped,
            "protocol": self.validation_protocol().to_json(),
        }

    def validation_source(self) -> dict[str, Any]:
        """What chooses ``best`` and the operating point, for the card: rendered validation
        objects, or the posed photos of ``data.val_photos`` (their models' hashes)."""
        data = self.conf["data"]
        if self.val_photos is None:
            return {"source": "renders", "objects": [r.mesh_id for r in self.val_objs]}
        return {
            "source": "photos",
            "photos": str(data["val_photos"]),
            "objects": sorted(self.val_photos),
            "models_sha256": self.val_photos,
            "pairs_per_object": dict(data["val_photo_pairs"]),
            "photos_conf": dict(self.conf["photos"]),
        }

    def validation_objects(self) -> list[str]:
        """The objects that validate: rendered mesh ids or photo models."""
        if self.val_photos is not None:
            return sorted(self.val_photos)
        return sorted(r.mesh_id for r in self.val_objs)

    def validation_protocol(self) -> Protocol:
        """The protocol (:mod:`adapt.core.protocol`) of the validation that picks ``best``."""
        conf = self.conf
        pose = conf["eval"]["pose"]
        if self.val_photos is not None:
            val_set = photo_set_spec(
                self.val_photos, list(conf["data"]["val_photo_pairs"]),
                dict(conf["data"]["val_photo_pairs"]), conf["photos"],
            )  # fmt: skip
        else:
            val_set = scored_pairs_spec(
                conf["render"], list(conf["data"]["val_pairs"]), dict(conf["data"]["val_pairs"]),
                VAL_SEED_OFFSET,
            )  # fmt: skip
        validated = None
        if conf["eval"]["val_threshold"] == "grid":
            validated = {
                "rule": f"{rule_text(conf['eval']['threshold_se'])}, for every validated "
                "checkpoint",
                "grid": [float(t) for t in THRESHOLD_GRID],
                "val_objects": self.validation_objects(),
            }
        return make_protocol(
            self.features.conf, self.name, self.model.conf, pose,
            PoseEstimator(pose).backend_name, conf["labels"], val_set, validated,
        )  # fmt: skip

    def fit(self) -> dict[str, Any]:
        if self.train_pairs is None:
            self.prepare()
        validate = None
        if self.val_pairs is not None and len(self.val_pairs):
            estimator = PoseEstimator(self.conf["eval"]["pose"])
            ev = self.conf["eval"]
            validate = pose_validation(
                self.val_pairs, estimator, self.device, False, ev["val_threshold"],
                ev["threshold_se"],
            )  # fmt: skip
        train_conf = dict(self.conf["train"])
        if not self.progress:
            train_conf["progress"] = False
        if validate is None:
            train_conf["best_metric"], train_conf["best_mode"] = "loss", "min"
        trainer = Trainer(
            train_conf, self.model, self.train_set, collate, self.out, validate, self.card()
        )
        summary = trainer.fit(resume=self.resume)
        summary["operating_point"] = self.choose_operating_point()
        return summary

    def choose_operating_point(self) -> dict[str, Any] | None:
        """Choose the best checkpoint's match threshold on the validation objects
        (:func:`adapt.evaluation.operating_point.choose_match_threshold`, on
        ``data.threshold_pairs`` pairs per object and baseline) and write it into the card as
        ``operating_point``, which ``adapt eval`` then uses. None without validation."""
        if self.val_pairs is None or not len(self.val_pairs):
            return None
        conf = self.conf
        wanted = threshold_pairs(conf["data"])
        pairs = self.val_pairs
        if self.val_photos is not None:
            wanted = dict(conf["data"]["val_photo_pairs"])  # all the photo pairs there are
        elif wanted != threshold_pairs({"val_pairs": conf["data"]["val_pairs"]}):
            sets = render_sets(
                self.meshes, self.val_objs, conf["render"], wanted, Path(conf["data"]["cache_dir"]),
                self.progress, seed_offset=VAL_SEED_OFFSET,
            )  # fmt: skip
            pairs = MatchingPairs(sets, self.features, KeypointLabeler(conf["labels"]))
            pairs.precompute(self.progress, desc="features (operating point)")
        load_weights(checkpoint_weights(self.out, "best"), self.model, strict=True)
        chosen = choose_match_threshold(
            self.model, pairs, self.device, PoseEstimator(conf["eval"]["pose"]),
            n_se=conf["eval"]["threshold_se"],
        )  # fmt: skip
        chosen["val_objects"] = self.validation_objects()
        chosen["pairs_per_object"] = wanted
        chosen["source"] = self.validation_source()["source"]
        card = read_card(self.out)
        card["operating_point"] = chosen
        write_card(self.out, card)
        return chosen


def run_finetune(
    meshes: str | Path,
    conf: dict[str, Any],
    out: str | Path,
    base: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """The whole fine-tuning job; returns the trainer's summary plus the output folder."""
    start = time.time()
    job = FinetuneJob(meshes, conf, out, base=base, resume=resume, progress=progress)
    with run_lock(out):  # one owner per run folder
        job.prepare()
        summary = job.fit()
    summary["out"] = str(out)
    summary["seconds"] = time.time() - start
    return summary


def finetune(
    meshes: str | Path,
    out: str | Path,
    recipe: str | None = "quick",
    matcher: str | None = None,
    base: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """``adapt finetune`` from Python (re-exported as ``adapt.finetune``); returns the training
    summary (``out``, ``best``, ...).

    Args:
        meshes: folder of target-domain meshes; out: checkpoint folder to write.
        recipe: recipe name or path (the CLI's default, ``quick``); matcher: retarget the
            recipe to another matcher (``--matcher``); base: checkpoint to start from.
        **overrides: recipe keys, as sections (``data={"instances": 10}``) or dotted keys
            (``**{"data.instances": 10}``), as :func:`adapt.jobs.recipe.config_with` reads them.
    """
    conf = config_with(recipe, overrides, matcher=matcher)
    return run_finetune(meshes, conf, out, base=base, resume=resume, progress=progress)
