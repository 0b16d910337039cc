"""``adapt interpolate``: a trained checkpoint mixed in weight space with its starting weights.

Training on renders moves a matcher towards renders; photos, the users' domain, are not in the
training data, and a model can end up better on renders and worse on photos than its start (the
shipped bases against LightGlue, docs/results/photo_like.md). Weight-space ensembling (WiSE-FT,
Wortsman et al., CVPR 2022: "Robust fine-tuning of zero-shot models") keeps part of the start's
robustness to a shift the training data does not cover:

    w(alpha) = w_start + alpha * (w_trained - w_start)

``alpha = 1`` is the trained checkpoint, ``alpha = 0`` its start. The mix is a plain matcher of
the same type and features, loaded like any checkpoint folder
(:func:`adapt.training.optim.interpolate_weights` mixes the state dicts). Which ``alpha`` to ship
is a measurement (on photos and rendered validation objects, never on the objects reported).

The start a card implies:

* a fine-tune (``kind: finetune``): its ``base``: LightGlue's bundled weights, or the base
  checkpoint (its sha256 must match what the card recorded);
* a pretrained OmniGlue / SuperGlue base (``kind: pretrain``, ``init.source: lightglue``): the
  warm start from LightGlue (:func:`adapt.models.warm_start.warm_start_from_lightglue`), rebuilt
  from the recipe's seed as :class:`adapt.jobs.pretrain.PretrainJob` builds it;
* or any checkpoint of the same matcher and local features passed as ``start``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from safetensors.torch import load_file
from torch import Tensor

from adapt.core.weights import sha256_file
from adapt.training.checkpoint import load_weights, save_weights, write_card
from adapt.training.checkpoint_folder import (
    CheckpointMismatch,
    build_matcher,
    check_base_features,
    checkpoint_card,
    checkpoint_weights,
)
from adapt.training.lock import run_lock
from adapt.training.optim import interpolate_weights
from synth.config import ConfigError
from synth.outputs import check_not_owned, check_output_dir

#: Card entries that describe the trained weights only, so the mix does not inherit them: a
#: threshold chosen on validation for other weights, heads trained for other layers, exports.
NOT_INHERITED = ("operating_point", "confidence_heads", "export")


class InterpolateError(ValueError):
    """A checkpoint that cannot be mixed with the start asked for."""


def implied_start(card: dict[str, Any], ckpt: str | Path) -> tuple[dict[str, Tensor], dict]:
    """The weights ``card``'s training started from and their card entry (see the module doc).

    Raises:
        InterpolateError: the card names no start that can be rebuilt here.
    """
    name = card["matcher"]["name"]
    conf = dict(card["matcher"]["conf"])
    kind = card.get("kind")
    if kind == "finetune":
        base = card.get("base") or {}
        if base.get("kind") == "pretrained" and name == "lightglue":
            from adapt.models import get_matcher

            entry = {"kind": "pretrained", **_checked_base(base, ckpt)}
            model = get_matcher("lightglue", {**conf, "pretrained": True, "weights": base["path"]})
            return model.state_dict(), entry
        if base.get("kind") == "checkpoint":
            entry = {"kind": "checkpoint", **_checked_base(base, ckpt)}
            return _load_state(card, base["path"]), entry
        raise InterpolateError(
            f"{ckpt}: its card's base is {base.get('kind') or 'unrecorded'}; pass --start CKPT"
        )
    init = (card.get("recipe") or {}).get("init") or {}
    if kind == "pretrain" and init.get("source") == "lightglue":
        from adapt.jobs.pretrain import initial_matcher
        from adapt.models.warm_start import lightglue_state, warm_start_from_lightglue

        seed = int(((card.get("recipe") or {}).get("train") or {}).get("seed", 0))
        model = initial_matcher(name, conf, seed)
        feats = card["features"]["extractor"]["name"]
        warm_start_from_lightglue(model, lightglue_state(feats, init.get("weights")))
        entry = {"kind": "warm-start", "from": f"lightglue-{feats}", "seed": seed,
                 "weights": str(init.get("weights") or "bundled")}  # fmt: skip
        return model.state_dict(), entry
    raise InterpolateError(
        f"{ckpt}: a {kind or 'card without kind'} checkpoint with init "
        f"{init.get('source') or 'unrecorded'} has no start to mix with; pass --start CKPT"
    )


def _file_entry(path: str | Path) -> dict[str, str]:
    return {"path": str(path), "sha256": sha256_file(path)}


def _checked_base(base: dict[str, Any], ckpt: str | Path) -> dict[str, str]:
    """The ``path`` / ``sha256`` entry of the card's base, after checking that the file is
    there and is the one the fine-tune started from."""
    path = Path(str(base.get("path")))
    if not path.is_file():
        raise InterpolateError(
            f"{ckpt}: the base it was trained from, {path}, is not here; pass it as --start CKPT"
        )
    entry = _file_entry(path)
    if base.get("sha256") and entry["sha256"] != base["sha256"]:
        raise InterpolateError(
            f"{ckpt}: its base {path} changed since the fine-tune (sha256 differs from the "
            "card's); pass the base it was trained from as --start CKPT"
        )
    return entry


def _load_state(card: dict[str, Any], weights: str | Path) -> dict[str, Tensor]:
    model = build_matcher(card)
    load_weights(weights, model, strict=True)
    return model.state_dict()


def explicit_start(card: dict[str, Any], start: str | Path) -> tuple[dict[str, Tensor], dict]:
    """The weights of the checkpoint ``start``, checked to be of ``card``'s matcher and features."""
    theirs = checkpoint_card(start)
    if theirs["matcher"]["name"] != card["matcher"]["name"]:
        raise CheckpointMismatch(
            f"--start {start} is a checkpoint of {theirs['matcher']['name']}, the checkpoint to "
            f"mix one of {card['matcher']['name']}; pass a start of the same matcher"
        )
    check_base_features(start, theirs, card.get("features") or {})
    weights = checkpoint_weights(start)
    return _load_state(card, weights), {"kind": "checkpoint", **_file_entry(weights)}


def interpolate_checkpoint(
    ckpt: str | Path,
    out: str | Path,
    alpha: float,
    start: str | Path | None = None,
    which: str = "best",
) -> dict[str, Any]:
    """Write ``out``: the checkpoint folder of ``start + alpha * (ckpt - start)``.

    Args:
        ckpt: a checkpoint folder (``card.json`` + weights).
        out: the new checkpoint folder (must not hold one).
        alpha: the weight of the trained checkpoint, in [0, 1].
        start: a checkpoint to mix with; None: the start ``ckpt``'s card implies.
        which: ``best`` or ``last`` weights of ``ckpt``.

    Returns:
        The card's ``interpolation`` entry (alpha, start, end, how far apart in weight space).
    """
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and 0 <= alpha <= 1):
        raise ConfigError(f"--alpha {alpha}: give the trained weights' share in [0, 1], e.g. 0.5")
    for what, path in (("the checkpoint", ckpt), ("--start", start)):
        if path is None:
            continue
        p = Path(path)
        if not p.exists():
            raise InterpolateError(f"{what} {path} does not exist; pass a checkpoint folder "
                                   "(best.safetensors + card.json)")  # fmt: skip
        if p.is_file() and p.suffix != ".safetensors":
            raise InterpolateError(f"{what} {path} is no weights file; pass its checkpoint "
                                   f"folder ({p.parent})")  # fmt: skip
    card = checkpoint_card(ckpt)
    weights = checkpoint_weights(ckpt, which)
    out = check_output_dir(out, "--out")
    check_not_owned(out, "--out")
    if (out / "card.json").exists():
        raise InterpolateError(f"{out} already holds a checkpoint; choose another --out")
    start_state, start_entry = (
        implied_start(card, ckpt) if start is None else explicit_start(card, start)
    )
    end_state = _load_state(card, weights)
    try:
        mixed = interpolate_weights(start_state, end_state, float(alpha))
    except ValueError as e:  # keys or shapes differ: not the start of these weights
        raise InterpolateError(f"{ckpt} cannot be mixed with its start: {e}") from e
    moved = [k for k, v in end_state.items() if v.is_floating_point()]
    distance = math.sqrt(sum(float(((end_state[k] - start_state[k]) ** 2).sum()) for k in moved))
    entry = {
        "alpha": float(alpha),
        "start": start_entry,
        "end": {"path": str(weights), "sha256": sha256_file(weights), "which": which},
        "distance_l2": distance,  # ||w_trained - w_start||; the mix lies alpha of the way
    }
    model = build_matcher(card)
    model.load_state_dict(mixed, strict=True)
    new_card = copy.deepcopy(card)
    for key in NOT_INHERITED:
        new_card.pop(key, None)
    new_card["interpolation"] = entry
    with run_lock(out):
        if (out / "card.json").exists():
            raise InterpolateError(f"{out} already holds a checkpoint; choose another --out")
        # stored in the trained file's dtypes (the shipped bases are float16)
        stored = {k: v.dtype for k, v in load_file(str(weights)).items()}
        state = {k: v.to(stored.get(k, v.dtype)) for k, v in model.state_dict().items()}
        dtypes = {
            str(v.dtype).removeprefix("torch.") for v in state.values() if v.is_floating_point()
        }
        entry["dtype"] = "/".join(sorted(dtypes))
        save_weights(out / "best.safetensors", state, {"kind": "interpolated"})
        write_card(out, new_card)
    return entry
