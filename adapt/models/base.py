"""The interface every matcher implements, and the small pieces the matchers share.

A matcher takes the keypoints and local descriptors of two images and returns a soft assignment
with dustbins plus hard matches::

    data = {
        "keypoints0": B x N x 2,  "keypoints1": B x M x 2,      # pixels (x, y), top-left (0, 0)
        "descriptors0": B x N x D, "descriptors1": B x M x D,
        "image_size0": B x 2, "image_size1": B x 2,            # (W, H) in pixels
        "mask0": B x N bool, "mask1": B x M bool,              # optional, True = real keypoint
        "keypoint_scores0": B x N, "keypoint_scores1": B x M,  # optional
        "dino0": B x N x C, "dino1": B x M x C,                # DINOv2 guidance, where used
    }
    pred = matcher(data)
    pred["log_assignment"]   # B x (N+1) x (M+1), row N / column M are the dustbins
    pred["matches0"]         # B x N, index into image 1 or -1
    losses = matcher.loss(pred, gt)  # gt_matches0/1: B x N index, -1 unmatched, -2 ignored

Padded keypoints (``mask`` False) never match, and their rows/columns of ``log_assignment`` hold
:data:`NEG` (a finite "log 0", so that ``0 * log_assignment`` stays 0 in a loss).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from synth.config import ConfigError, merge

#: Finite stand-in for log(0) in assignment matrices and masked scores (exp(NEG) == 0 in float32).
NEG = -1e6

#: Model sizes shared by omniglue and superglue (``conf["size"]``); explicit dim/n_layers/heads win.
SIZE_PRESETS: dict[str, dict[str, int]] = {
    "paper": {"dim": 256, "n_layers": 9, "heads": 4},
    "cpu-small": {"dim": 128, "n_layers": 4, "heads": 4},
}


def resolve_size(conf: dict[str, Any]) -> tuple[int, int, int]:
    """``(dim, n_layers, heads)`` from ``conf["size"]``; explicit non-None values take over."""
    size = conf["size"]
    if size not in SIZE_PRESETS:
        raise ConfigError(f"unknown size '{size}'. Valid sizes: {', '.join(SIZE_PRESETS)}")
    preset = SIZE_PRESETS[size]
    dim, n_layers, heads = (
        preset[k] if conf[k] is None else int(conf[k]) for k in ("dim", "n_layers", "heads")
    )
    if dim % heads:
        raise ConfigError(f"dim ({dim}) must be divisible by heads ({heads})")
    return dim, n_layers, heads


def check_choice(conf: dict[str, Any], key: str, choices: Sequence[Any]) -> None:
    """Raise a :class:`ConfigError` unless ``conf[key]`` is one of ``choices``."""
    if conf[key] not in choices:
        valid = ", ".join(repr(c) for c in choices)
        raise ConfigError(f"invalid value {conf[key]!r} for '{key}'. Valid values: {valid}")


def normalize_keypoints(kpts: Tensor, size: Tensor) -> Tensor:
    """Centre pixel keypoints on the image and scale them by half the longest side.

    The normalisation of LightGlue (``(k - size / 2) / (max(size) / 2)``), so that the bundled
    LightGlue weights see what they were trained on; the image then spans about [-1, 1].

    Args:
        kpts: B x N x 2 pixel coordinates (x, y).
        size: B x 2 image sizes (W, H) in pixels.

    Returns:
        B x N x 2 float32 normalised coordinates.
    """
    kpts = kpts.float()
    size = size.to(kpts)
    return (kpts - size[:, None] / 2) / (size.max(-1).values[:, None, None] / 2)


#: Hidden-layer activations of :class:`MLP`.
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "gelu": nn.GELU}


class MLP(nn.Sequential):
    """``Linear -> LayerNorm -> activation`` per hidden layer, then a final ``Linear``.

    SuperGlue's MLP (ReLU), with LayerNorm instead of BatchNorm so that a keypoint's output
    depends neither on the other keypoints of the batch nor on padding; with ``"gelu"`` it is
    LightGlue's feed-forward block. The last bias starts at zero.

    Args:
        channels: widths ``[in, hidden..., out]``.
        activation: ``"relu"`` or ``"gelu"``.
    """

    def __init__(self, channels: Sequence[int], activation: str = "relu") -> None:
        if activation not in ACTIVATIONS:
            raise ConfigError(
                f"invalid activation {activation!r}. Valid values: {', '.join(ACTIVATIONS)}"
            )
        layers: list[nn.Module] = []
        for i in range(1, len(channels)):
            layers.append(nn.Linear(channels[i - 1], channels[i]))
            if i < len(channels) - 1:
                layers += [nn.LayerNorm(channels[i]), ACTIVATIONS[activation]()]
        super().__init__(*layers)
        nn.init.zeros_(self[-1].bias)


def filter_matches(
    log_assignment: Tensor,
    threshold: float,
    mask0: Tensor | None = None,
    mask1: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours of the inner assignment whose probability exceeds ``threshold``.

    Args:
        log_assignment: B x (N+1) x (M+1) log assignment with dustbins.
        threshold: minimum matching probability.
        mask0, mask1: B x N / B x M validity; invalid keypoints never match.

    Returns:
        ``matches0`` B x N (index into image 1 or -1), ``matches1`` B x M, ``matching_scores0``
        B x N and ``matching_scores1`` B x M (probability of the mutual match, 0 otherwise).
    """
    scores = log_assignment[:, :-1, :-1]
    b, n, m = scores.shape
    if n == 0 or m == 0:
        z0, z1 = scores.new_zeros(b, n), scores.new_zeros(b, m)
        return z0.long() - 1, z1.long() - 1, z0, z1
    max0, max1 = scores.max(2), scores.max(1)
    m0, m1 = max0.indices, max1.indices
    mutual0 = torch.arange(n, device=m0.device)[None] == m1.gather(1, m0)
    mutual1 = torch.arange(m, device=m1.device)[None] == m0.gather(1, m1)
    zero = max0.values.new_zeros(())
    mscores0 = torch.where(mutual0, max0.values.exp(), zero)
    mscores1 = torch.where(mutual1, mscores0.gather(1, m1), zero)
    valid0 = mutual0 & (mscores0 > threshold)
    if mask0 is not None and mask1 is not None:
        valid0 = valid0 & mask0 & mask1.gather(1, m0)
    valid1 = mutual1 & valid0.gather(1, m1)
    mscores0 = torch.where(valid0, mscores0, zero)
    mscores1 = torch.where(valid1, mscores1, zero)
    return torch.where(valid0, m0, -1), torch.where(valid1, m1, -1), mscores0, mscores1


def match_outputs(
    log_assignment: Tensor, threshold: float, mask0: Tensor, mask1: Tensor
) -> dict[str, Tensor]:
    """The standard prediction dict from a B x (N+1) x (M+1) log assignment and the masks."""
    m0, m1, s0, s1 = filter_matches(log_assignment, threshold, mask0, mask1)
    return {
        "log_assignment": log_assignment,
        "matches0": m0,
        "matches1": m1,
        "matching_scores0": s0,
        "matching_scores1": s1,
        "mask0": mask0,
        "mask1": mask1,
    }


class BaseMatcher(nn.Module):
    """A learned matcher: ``forward(data) -> pred`` and ``loss(pred, gt) -> per-pair losses``.

    Subclasses set :attr:`default_conf` and :attr:`required_inputs` (which may be refined per
    instance in ``__init__``, e.g. ``dino0/1`` only when guidance is on) and implement
    :meth:`_forward`; :meth:`forward` checks the inputs and fills the optional ones.
    """

    default_conf: dict[str, Any] = {}
    required_inputs: list[str] = [
        "keypoints0",
        "keypoints1",
        "descriptors0",
        "descriptors1",
        "image_size0",
        "image_size1",
    ]

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.conf: dict[str, Any] = merge(self.default_conf, conf)
        self.required_inputs = list(type(self).required_inputs)

    def forward(self, data: dict[str, Tensor]) -> dict[str, Any]:
        """Match two sets of keypoints; see the module docstring for the keys and shapes."""
        return self._forward(self.prepare_inputs(data))

    def _forward(self, data: dict[str, Tensor]) -> dict[str, Any]:
        raise NotImplementedError

    def set_filter_threshold(self, threshold: float) -> None:
        """Change the match-score threshold of inference (``conf["filter_threshold"]``).

        The weights are untouched; a learned matcher's best operating point moves when it is
        fine-tuned (its scores sharpen or soften), so evaluation may choose it per model.
        """
        threshold = float(threshold)
        if not 0.0 <= threshold < 1.0:
            raise ValueError(f"filter_threshold must be in [0, 1), got {threshold}")
        self.conf["filter_threshold"] = threshold

    def prepare_inputs(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        """Check the required keys and shapes; add all-True masks where ``mask0/1`` are absent."""
        missing = [k for k in self.required_inputs if k not in data]
        if missing:
            raise KeyError(
                f"{type(self).__name__} needs inputs {missing}; it reads {self.required_inputs}"
                " (plus optional mask0/1, keypoint_scores0/1)"
            )
        data = dict(data)
        for i in "01":
            kpts = data[f"keypoints{i}"]
            if kpts.ndim != 3 or kpts.shape[-1] != 2:
                raise ValueError(f"keypoints{i} must be B x N x 2, got {tuple(kpts.shape)}")
            b, n = kpts.shape[:2]
            desc = data[f"descriptors{i}"]
            if desc.shape[:2] != (b, n):
                raise ValueError(
                    f"descriptors{i} {tuple(desc.shape)} do not fit "
                    f"keypoints{i} {tuple(kpts.shape)}"
                )
            if data[f"image_size{i}"].shape != (b, 2):
                raise ValueError(f"image_size{i} must be B x 2 (W, H)")
            mask = data.get(f"mask{i}")
            if mask is None:
                data[f"mask{i}"] = torch.ones(b, n, dtype=torch.bool, device=kpts.device)
            elif mask.shape != (b, n) or mask.dtype != torch.bool:
                raise ValueError(f"mask{i} must be a B x N bool tensor")
        return data

    def loss(self, pred: dict[str, Any], gt: dict[str, Tensor]) -> dict[str, Tensor]:
        """Per-pair NLL of the assignment (see :func:`adapt.models.losses.nll_loss`).

        Padding masks are read from ``gt`` (the batch) or else from ``pred`` (forward returns
        the masks it used). Returns ``{"total": B, "nll": B, "nll_pos": B, "nll_neg": B,
        "num_pos": B, "num_neg": B}``.
        """
        from adapt.models.losses import nll_loss

        mask0, mask1 = (gt.get(f"mask{i}", pred.get(f"mask{i}")) for i in "01")
        out = nll_loss(
            pred["log_assignment"],
            gt["gt_matches0"],
            gt["gt_matches1"],
            mask0,
            mask1,
            balance=self.conf["loss"]["nll_balancing"],
        )
        out["total"] = out["nll"]
        return out
