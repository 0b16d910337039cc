"""The Python API: load a checkpoint and match, fine-tune and evaluate from Python.

>>> import adapt
>>> matcher = adapt.load("checkpoints/shoes-10")          # folder, or a safetensors export
>>> out = matcher.match("a.png", "b.png")                 # paths, images or tensors
>>> out["keypoints0"][out["matches"][:, 0]]               # K x 2 matched points in image 0
>>> adapt.finetune(meshes="scans/", out="ckpt", recipe="quick", train={"steps": 600})
>>> adapt.evaluate("ckpt", meshes="scans/", out="report", **{"eval.pairs_per_object": 5})

``finetune`` and ``evaluate`` take the same settings as the ``adapt`` command: a recipe plus
overrides, given as keyword arguments, either whole sections (``train={"steps": 40}``) or dotted
keys (``**{"train.steps": 40}``); unknown keys are an error listing the valid ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from adapt.jobs.finetune import finetune

__all__ = ["Image", "Matcher", "as_rgb", "evaluate", "finetune", "load"]

#: What :func:`load`'s matcher accepts as an image: a path; an ``H x W x 3`` (or ``H x W``,
#: ``H x W x 1``) array or tensor; a ``C x H x W`` tensor or array with C = 1 or 3 (LightGlue's
#: ``load_image`` and torchvision's ``read_image`` layouts), also with a batch dimension of 1.
#: Pixels are uint8 in 0..255 or floats in [0, 1].
Image = str | Path | np.ndarray | Tensor


def as_rgb(image: Image) -> np.ndarray:
    """``image`` as an ``H x W x 3`` uint8 RGB array (see :data:`Image`).

    Raises:
        ValueError: a shape whose channel axis cannot be told (``3 x W x 3``), float pixels
            outside [0, 1] (0..255 floats would be clipped), or another pixel type; the
            message says what to pass.
    """
    from synth.dataset import read_image

    if isinstance(image, (str, Path)):
        return read_image(Path(image))
    arr = image.detach().cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        raise ValueError(f"expected an H x W x 3 or C x H x W image, got shape {arr.shape}")
    first, last = arr.shape[0] in (1, 3), arr.shape[2] in (1, 3)
    if first and last:
        raise ValueError(
            f"image of shape {tuple(arr.shape)}: its channel axis could be the first or the "
            "last; pass an H x W x 3 array (e.g. from cv2 / PIL, RGB) or a path"
        )
    if first:
        arr = np.moveaxis(arr, 0, -1)
    elif not last:
        raise ValueError(
            f"expected 1 or 3 channels (H x W x 3 or C x H x W), got shape {tuple(arr.shape)}; "
            "drop an alpha channel first (image[..., :3])"
        )
    if min(arr.shape[:2]) == 0:
        raise ValueError(f"image of shape {tuple(arr.shape)} has no pixels")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise ValueError(
                f"{int((~np.isfinite(arr)).sum())} float pixels are NaN or infinite; fill them "
                "(e.g. np.nan_to_num) or pass uint8"
            )
        lo, hi = float(arr.min()), float(arr.max())
        if not (0.0 <= lo and hi <= 1.0):
            raise ValueError(
                f"float pixels must lie in [0, 1], got {lo:g}..{hi:g}; divide 0..255 floats "
                "by 255 or pass uint8"
            )
        arr = np.round(arr * 255.0).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise ValueError(
            f"expected uint8 pixels (0..255) or floats in [0, 1], got {arr.dtype}; convert, "
            "e.g. (image / 257).astype(np.uint8) for 16-bit"
        )
    return np.ascontiguousarray(np.repeat(arr, 3, axis=2) if arr.shape[2] == 1 else arr)


@dataclass
class Matcher:
    """A loaded checkpoint: frozen features + matcher
    (:class:`adapt.training.checkpoint_folder.MatchingPipeline`).

    Attributes:
        pipeline: features, matcher, card and device.
        settings: the inference settings applied on top of the card (LightGlue: early exit and
            pruning, see :func:`adapt.jobs.export.lightglue_run_settings`), and why.
    """

    pipeline: Any
    settings: dict[str, Any]

    @property
    def card(self) -> dict[str, Any]:
        return self.pipeline.card

    def extract(self, image: Image) -> dict[str, Tensor]:
        """Frozen features of one image: ``keypoints`` N x 2 (pixels, top-left pixel centre at
        (0, 0)), ``keypoint_scores`` N, ``descriptors`` N x D, ``image_size`` (W, H), and
        ``dino`` N x C when the checkpoint uses DINOv2 guidance."""
        rgb = as_rgb(image)
        feats = self.pipeline.features(rgb)
        keep = feats["mask"].bool()
        out = {k: v[keep] for k, v in feats.items() if k != "mask"}
        out["image_size"] = torch.tensor([rgb.shape[1], rgb.shape[0]], dtype=torch.float32)
        return out

    def match(self, image0: Image, image1: Image) -> dict[str, Tensor]:
        """Match two images (see :data:`Image`).

        Returns ``keypoints0`` N x 2 and ``keypoints1`` M x 2 (pixels), ``matches`` K x 2
        (index into keypoints0, index into keypoints1), ``scores`` K (match confidence in
        [0, 1]), ``matches0`` N (-1 = unmatched) and the matched points ``points0``/``points1``
        K x 2, as tensors on the CPU.
        """
        res = self.pipeline.match(as_rgb(image0), as_rgb(image1))
        n0, n1 = int(res.pop("valid0").sum()), int(res.pop("valid1").sum())
        out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in res.items()}
        for key, n in (("keypoints0", n0), ("matches0", n0), ("scores0", n0), ("keypoints1", n1)):
            out[key] = out[key][:n]  # padding (feature extractors pad to max_keypoints) dropped
        m0 = out["matches0"]
        idx0 = torch.nonzero(m0 >= 0).squeeze(-1)
        out["matches"] = torch.stack([idx0, m0[idx0]], -1)
        out["scores"] = out.pop("scores0")[idx0]
        return out


def load(
    ckpt: str | Path,
    which: str = "best",
    device: str = "auto",
    cache_dir: str | None = "",
    **matcher_conf: Any,
) -> Matcher:
    """Load a checkpoint folder (``card.json`` + weights), a ``safetensors`` export, or a
    matcher name: its shipped weights, zero-shot (``lightglue``: the bundled LightGlue-ALIKED
    at the quick recipe's features and threshold; ``omniglue`` / ``superglue``: our bases).

    Args:
        which: ``best`` | ``last`` weights of a folder.
        cache_dir: feature cache folder; ``""`` (default) caches nothing, None keeps the card's.
        **matcher_conf: matcher settings overriding the card's (e.g. ``filter_threshold=0.1``,
            LightGlue's ``depth_confidence=-1``).

    For a LightGlue checkpoint whose layers were fine-tuned, early exit and point pruning are
    turned off unless ``matcher_conf`` sets them: its confidence heads were not trained
    (:func:`adapt.jobs.export.lightglue_run_settings`).
    """
    from adapt.jobs.export import lightglue_run_settings, read_safetensors_card
    from adapt.models import MATCHERS
    from adapt.training.checkpoint_folder import (
        build_pipeline,
        checkpoint_card,
        checkpoint_weights,
        default_base,
    )

    path = Path(ckpt)
    if not path.exists() and str(ckpt) in MATCHERS:
        if str(ckpt) == "lightglue":
            return Matcher(bundled_lightglue(device, matcher_conf), {})
        path = default_base(str(ckpt))
    card = read_safetensors_card(path) if path.is_file() else None
    if card is not None:
        weights = path
    else:
        card, weights = checkpoint_card(path), checkpoint_weights(path, which)
    pipe = build_pipeline(card, weights, device, cache_dir, matcher_conf)
    settings: dict[str, Any] = {}
    model = pipe.matcher
    chosen = {"depth_confidence", "width_confidence"} & set(matcher_conf)
    if card["matcher"]["name"] == "lightglue" and not chosen:
        run_with, why = lightglue_run_settings(model, card)
        model.set_confidence(run_with["depth_confidence"], run_with["width_confidence"])
        settings = {**run_with, "why": why}
    return Matcher(pipe, settings)


def bundled_lightglue(device: str = "auto", matcher_conf: dict[str, Any] | None = None) -> Any:
    """LightGlue with its bundled ALIKED weights, zero-shot, on the quick recipe's features and
    matcher settings (``matcher_conf`` on top), as a matching pipeline."""
    from adapt.core.device import resolve_device
    from adapt.jobs.recipe import build_config
    from adapt.models import get_matcher
    from adapt.pairs.rendered import FrozenFeatures
    from adapt.training.checkpoint_folder import MatchingPipeline, load_base

    conf = build_config("quick", matcher="lightglue")
    mconf = {k: v for k, v in conf["matcher"].items() if k != "name"}
    model = get_matcher("lightglue", {**mconf, **(matcher_conf or {})})
    base = load_base(model, "lightglue", None)
    features = FrozenFeatures({**conf["features"], "device": device, "cache_dir": ""})
    card = {"kind": "pretrained", "matcher": {"name": "lightglue", "conf": dict(model.conf)},
            "features": conf["features"], "base": base}  # fmt: skip
    dev = resolve_device(device)
    return MatchingPipeline(features, model.to(dev).eval(), card, dev)


def evaluate(
    ckpt: str | Path,
    out: str | Path,
    meshes: str | Path | None = None,
    photos: str | Path | None = None,
    recipe: str | None = "quick",
    progress: bool = True,
    draw: int = 0,
    **overrides: Any,
) -> dict[str, Any]:
    """``adapt eval`` from Python on rendered held-out objects (``meshes``) or on posed photos
    in COLMAP's text format (``photos``); writes ``out/results.json`` and returns it.

    Args:
        ckpt: checkpoint folder, matcher name (zero-shot) or baseline (``sift+mnn``).
        draw: pictures of the first ``draw`` pairs per subset in ``out/matches/``.
        **overrides: recipe keys, as sections (``eval={"pairs_per_object": 5}``) or dotted keys.
    """
    from adapt.jobs.evaluate import run_eval
    from adapt.jobs.recipe import config_with

    if (meshes is None) == (photos is None):
        raise ValueError("pass exactly one of meshes= (rendered test pairs) or photos=")
    conf = config_with(recipe, overrides)
    if photos is not None:
        from adapt.jobs.evaluate_photos import run_photo_eval

        return run_photo_eval(photos, str(ckpt), conf, out, progress, draw)
    return run_eval(meshes, str(ckpt), conf, out, progress, draw)
