"""Matcher checkpoints: a folder with ``best``/``last`` safetensors and a JSON card.

The card says how to rebuild everything that produced the weights: the matcher name and config,
the frozen features (extractor, guidance, weight-file hashes), the base checkpoint, the recipe
and the instances used. :func:`load_pipeline` rebuilds a ready-to-match pipeline from it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from adapt.core.device import resolve_device
from adapt.core.weights import REPO_ROOT, WeightsNotFound, sha256_file
from adapt.models import MATCHERS, BaseMatcher, get_matcher
from adapt.pairs.rendered import FrozenFeatures
from adapt.training.checkpoint import CardError, load_weights, read_card

#: Default base checkpoints of the matchers that we pretrain ourselves (issue: pretraining).
BASE_DIR = REPO_ROOT / "checkpoints" / "base"


class CheckpointMismatch(ValueError):
    """A checkpoint does not fit what it is loaded into (other matcher type, other features)."""


def checkpoint_weights(path: str | Path, which: str = "best") -> Path:
    """``path/which.safetensors`` for a checkpoint folder, or ``path`` itself for a file."""
    p = Path(path)
    if p.is_dir():
        p = p / f"{which}.safetensors"
    if not p.is_file():
        raise WeightsNotFound(f"no checkpoint weights at {p}")
    return p


def checkpoint_card(path: str | Path) -> dict[str, Any]:
    """The card of a checkpoint folder (or of the folder holding a weights file)."""
    p = Path(path)
    if not p.exists():
        raise WeightsNotFound(
            f"checkpoint {path} does not exist; pass a checkpoint folder (best.safetensors + "
            "card.json), a weights file in one, or a matcher name"
        )
    folder = p if p.is_dir() else p.parent
    card = folder / "card.json"
    if not card.is_file():
        where = f"{path}" if p.is_dir() else f"{path} (a file) has no card.json beside it and"
        raise WeightsNotFound(
            f"{where} has no card.json, so its matcher type and features are unknown; pass a "
            "checkpoint folder (best.safetensors + card.json), an `adapt export --format "
            "safetensors` file, or a matcher name"
            if p.is_dir()
            else f"{where} is no `adapt export --format safetensors` file, so its matcher type "
            "and features are unknown; pass its checkpoint folder or a matcher name"
        )
    content = read_card(card)
    matcher = content.get("matcher")
    if not isinstance(matcher, dict) or matcher.get("name") not in MATCHERS:
        got = matcher.get("name") if isinstance(matcher, dict) else matcher
        raise CardError(
            f"{card} names no known matcher (matcher.name: {got!r}; one of "
            f"{', '.join(MATCHERS)}); restore the card or retrain"
        )
    return content


def card_features(card: Mapping[str, Any], where: str | Path = "the card") -> dict[str, Any]:
    """The ``features`` section of a checkpoint card (what the weights were trained on).

    Raises:
        CardError: the card has none.
    """
    features = card.get("features")
    if not isinstance(features, dict):
        raise CardError(f"{where} has no features section; restore the card or retrain")
    return features


def default_base(matcher: str) -> Path | None:
    """Our shipped base checkpoint for ``matcher`` (None for lightglue: bundled weights)."""
    if matcher == "lightglue":
        return None
    folder = BASE_DIR / matcher
    if not (folder / "best.safetensors").is_file():
        raise WeightsNotFound(
            f"no base checkpoint for {matcher} at {folder}. Pretrain one with "
            f"`adapt pretrain --matcher {matcher}` or pass --base CKPT"
        )
    return folder


#: Extractor keys that name the descriptor space a matcher learnt (not how many keypoints)
DESCRIPTOR_KEYS = ("name", "model")


def check_base_features(base: str | Path, card: dict[str, Any], features: dict[str, Any]) -> None:
    """Refuse a base whose card names other local features than the run's ``features`` conf:
    ALIKED and DISK descriptors are both 128-d, so the weights would load and match nonsense."""
    theirs = (card.get("features") or {}).get("extractor") or {}
    ours = features.get("extractor") or {}
    if not theirs:
        return
    differ = [k for k in DESCRIPTOR_KEYS if theirs.get(k) != ours.get(k)]
    if differ:
        want = " ".join(f"features.extractor.{k}={theirs.get(k)}" for k in differ)
        raise CheckpointMismatch(
            f"--base {base} was trained on {theirs.get('name')} ({theirs.get('model')}) "
            f"features, this run extracts {ours.get('name')} ({ours.get('model')}); set {want} "
            "or pass a base trained on these features"
        )


def load_base(
    model: BaseMatcher,
    name: str,
    base: str | Path | None,
    features: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Load ``base`` into ``model`` after checking it is a checkpoint of the same matcher (and,
    given the run's ``features`` conf, of the same local features).

    Returns the ``base`` entry of the new card (path, sha256, its card's matcher/features).
    """
    if base is None:
        if name == "lightglue" and not model.conf["pretrained"]:
            return {"kind": "scratch"}
        if name == "lightglue":
            from adapt.core.weights import bundled_weight
            from adapt.models.lightglue import FEATURES

            path = model.conf["weights"] or bundled_weight(FEATURES[model.conf["features"]]["file"])
            return {"kind": "pretrained", "path": str(path), "sha256": sha256_file(path)}
        base = default_base(name)
    weights = checkpoint_weights(base)
    card = checkpoint_card(base)
    base_name = card.get("matcher", {}).get("name")
    if base_name != name:
        raise CheckpointMismatch(
            f"--base {base} is a {base_name or 'unknown'} checkpoint, not {name}; pass a {name} "
            f"checkpoint or --matcher {base_name}"
        )
    if features is not None:
        check_base_features(base, card, features)
    load_weights(weights, model, strict=True)
    return {
        "kind": "checkpoint",
        "path": str(weights),
        "sha256": sha256_file(weights),
        "matcher": card.get("matcher"),
        "features": card.get("features"),
    }


def card_core(name: str, model: BaseMatcher, features: FrozenFeatures, base: dict) -> dict:
    """The card fields every trained checkpoint has: what to rebuild and where it started."""
    return {
        "matcher": {"name": name, "conf": model.conf},
        "features": {k: v for k, v in features.conf.items() if k != "device"},
        "features_identity": features.identity(),
        "guidance": features.guidance,
        "base": base,
    }


def model_origin(card: Mapping[str, Any] | None, matcher: str, features: Mapping[str, Any],
                 guidance: str) -> dict[str, str]:  # fmt: skip
    """What a model is, in words for tables and listings: ``guidance`` (``DINOv2 <model>`` or
    ``no DINOv2``), ``features`` (the local extractor, e.g. ``ALIKED-n16``) and ``init``
    (where its weights come from: LightGlue's bundled ones, a pretraining warm-started from
    LightGlue or from scratch, or a fine-tune of a named base); ``positions`` too where an
    OmniGlue encodes them as LightGlue does (``pos_embed: rotary``), and ``head`` where an
    OmniGlue or SuperGlue has LightGlue's head (``head: dual_softmax``)."""
    ex = features.get("extractor") or {}
    local = str(ex.get("model") or ex.get("name") or "?")
    local = local.upper() if local.lower() in ("sift", "disk") else local
    local = local.replace("aliked", "ALIKED").replace("superpoint", "SuperPoint")
    words = "no DINOv2" if guidance in (None, "none") else f"DINOv2 {guidance}"
    card = card or {}
    if card.get("kind") == "finetune":
        base = card.get("base") or {}
        start = Path(str(base.get("path") or "")).parent.name or base.get("kind") or "?"
        init = f"fine-tuned from {start if base.get('kind') == 'checkpoint' else 'LightGlue'}"
    elif card.get("kind") == "pretrain" or card.get("stages"):
        source = ((card.get("recipe") or {}).get("init") or {}).get("source")
        stages = card.get("stages") or card.get("history") or []
        steps = " + ".join(f"{s.get('preset') or s.get('source')} {s.get('steps')}"
                           for s in stages if s.get("steps"))  # fmt: skip
        start = "LightGlue-ALIKED" if source == "lightglue" else "scratch"
        init = f"pretrained from {start}" + (f" ({steps} steps)" if steps else "")
    elif matcher == "lightglue":
        init = "LightGlue's bundled weights"
    else:
        init = "untrained" if matcher in ("omniglue", "superglue") else "no training"
    mix = card.get("interpolation")
    if mix:  # adapt interpolate: the weights lie alpha of the way from the start to these
        init += f"; weights {float(mix['alpha']):g} of the way from its start"
    origin = {"guidance": words, "features": local, "init": init}
    matcher_conf = (card.get("matcher") or {}).get("conf") or {}
    if matcher_conf.get("pos_embed") == "rotary":
        origin["positions"] = "rotary positions"  # not the paper's position MLP
    if matcher in ("omniglue", "superglue") and matcher_conf.get("head") == "dual_softmax":
        origin["head"] = "LightGlue's head"  # not the paper's Sinkhorn
    return origin


#: How a matcher or baseline is named in tables and listings.
LABELS = {
    "lightglue": "LightGlue",
    "omniglue": "OmniGlue",
    "superglue": "SuperGlue",
    "sift+mnn": "SIFT+MNN",
    "aliked+mnn": "ALIKED+MNN",
}


def label(matcher: str) -> str:
    return LABELS.get(matcher, matcher)


def card_title(card: Mapping[str, Any]) -> str:
    """What the model of a checkpoint card is, e.g. ``OmniGlue (no DINOv2, ALIKED-n16,
    pretrained from LightGlue-ALIKED (sh100 200 + scenes 600 + scenes 800 steps))``."""
    matcher = str((card.get("matcher") or {}).get("name") or "?")
    features = card.get("features") or {}
    guidance = (features.get("guidance") or {}).get("name") or "none"
    return model_title(label(matcher), model_origin(card, matcher, features, guidance))


def model_title(matcher_label: str, origin: Mapping[str, str] | None) -> str:
    """``OmniGlue (no DINOv2, ALIKED-n16, pretrained from LightGlue-ALIKED)``."""
    if not origin:
        return matcher_label
    variant = "".join(f"{origin[k]}, " for k in ("positions", "head") if origin.get(k))
    return (f"{matcher_label} ({origin['guidance']}, {variant}{origin['features']}, "
            f"{origin['init']})")  # fmt: skip


@dataclass
class MatchingPipeline:
    """Frozen features + a matcher, as a checkpoint describes them."""

    features: FrozenFeatures
    matcher: BaseMatcher
    card: dict[str, Any]
    device: torch.device

    def match(
        self, image0: np.ndarray, image1: np.ndarray, long_side: int | None = None
    ) -> dict[str, np.ndarray]:
        """Match two ``H x W x 3`` uint8 RGB images.

        ``long_side`` (px): an image whose longer side exceeds it is matched at that size (as
        LightGlue's ``resize``), which bounds the memory of the features (ALIKED on a 4000 x
        3000 photo needs >22 GB); keypoints are returned in the original pixels all the same.

        Returns ``keypoints0`` (N x 2), ``keypoints1`` (M x 2), ``matches0`` (N, -1 = none),
        ``scores0`` (N), the matched point arrays ``points0``/``points1`` (K x 2) and
        ``valid0``/``valid1`` (N / M bool: real keypoints, which precede any padding).
        """
        from adapt.pairs.rendered import _view_tensors, collate

        item: dict[str, torch.Tensor] = {}
        scales = []
        for i, image in enumerate((image0, image1)):
            img, scale = resize_long_side(image, long_side)
            scales.append(scale)
            feats = self.features(img)
            item.update(_view_tensors(feats, i, (img.shape[1], img.shape[0])))
        batch = {k: v.to(self.device) for k, v in collate([item]).items()}
        self.matcher.eval()
        with torch.no_grad():
            pred = self.matcher(batch)
        m0 = pred["matches0"][0].cpu().numpy()
        k0 = to_original_pixels(item["keypoints0"].numpy(), scales[0])
        k1 = to_original_pixels(item["keypoints1"].numpy(), scales[1])
        valid = m0 >= 0
        return {
            "keypoints0": k0,
            "keypoints1": k1,
            "matches0": m0,
            "scores0": pred["matching_scores0"][0].cpu().numpy(),
            "points0": k0[valid],
            "points1": k1[m0[valid]],
            "valid0": item["mask0"].numpy(),
            "valid1": item["mask1"].numpy(),
        }


def resize_long_side(
    image: np.ndarray, long_side: int | None
) -> tuple[np.ndarray, tuple[float, float]]:
    """``image`` (H x W x C) shrunk so that its longer side is at most ``long_side`` px (None or
    0: unchanged; never enlarged), and the ``(sx, sy)`` factors new size / old size."""
    h, w = image.shape[:2]
    if not long_side or max(h, w) <= long_side:
        return image, (1.0, 1.0)
    f = long_side / max(h, w)
    nw, nh = max(1, round(w * f)), max(1, round(h * f))
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (nw / w, nh / h)


def to_original_pixels(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """``N x 2`` points of an image resized by ``scale`` = (sx, sy) back to the original
    pixels; with pixel centres at integers, ``x = (x' + 0.5) / sx - 0.5``."""
    if scale == (1.0, 1.0):
        return points
    s = np.asarray(scale, dtype=np.float64)
    return ((points.astype(np.float64) + 0.5) / s - 0.5).astype(points.dtype)


def build_matcher(card: dict[str, Any]) -> BaseMatcher:
    conf = dict(card["matcher"]["conf"])
    if card["matcher"]["name"] == "lightglue":
        conf["pretrained"] = False  # the checkpoint's weights replace the bundled ones
    return get_matcher(card["matcher"]["name"], conf)


def apply_operating_point(matcher: BaseMatcher, card: dict[str, Any]) -> None:
    """Run ``matcher`` at the threshold its card chose on validation (``operating_point``), if
    the card has one."""
    chosen = (card.get("operating_point") or {}).get("match_threshold")
    if chosen is not None:
        matcher.set_filter_threshold(chosen)


def load_pipeline(
    ckpt: str | Path, which: str = "best", device: str = "auto", cache_dir: str | None = None
) -> MatchingPipeline:
    """Rebuild the features and matcher of a checkpoint folder and load its weights; the
    matcher runs at the threshold its card chose on validation (``operating_point``), if any."""
    return build_pipeline(checkpoint_card(ckpt), checkpoint_weights(ckpt, which), device, cache_dir)


def build_pipeline(
    card: dict[str, Any],
    weights: str | Path,
    device: str = "auto",
    cache_dir: str | None = None,
    matcher_conf: dict[str, Any] | None = None,
) -> MatchingPipeline:
    """The features and matcher that ``card`` describes, with ``weights`` loaded strictly and
    the card's validated threshold applied (:func:`apply_operating_point`); ``matcher_conf``
    overrides entries of the card's matcher config (its ``filter_threshold`` wins over both)."""
    fconf = dict(card_features(card))
    fconf["device"] = device
    if cache_dir is not None:
        fconf["cache_dir"] = cache_dir
    features = FrozenFeatures(fconf)
    if matcher_conf:
        card = {**card, "matcher": {**card["matcher"]}}
        card["matcher"]["conf"] = {**card["matcher"]["conf"], **matcher_conf}
    matcher = build_matcher(card)
    load_weights(weights, matcher, strict=True)
    if "filter_threshold" not in (matcher_conf or {}):
        apply_operating_point(matcher, card)
    dev = resolve_device(device)
    return MatchingPipeline(features, matcher.to(dev).eval(), card, dev)
