"""One interface for frozen local features: :class:`LocalFeatures` and the :func:`get_extractor`
registry.

Output contract of every extractor, for an image batch ``B x 3 x H x W`` (float RGB in [0, 1]):

- ``keypoints``: ``B x N x 2`` float32, pixels ``(x, y)``, the centre of the top-left pixel at
  ``(0, 0)`` (docs/architecture.md);
- ``keypoint_scores``: ``B x N`` float32, the extractor's own detection score (higher = better);
- ``descriptors``: ``B x N x D`` float32, L2-normalised;
- ``mask``: ``B x N`` bool, True for a real keypoint.

``N == conf["max_keypoints"]`` always. Real keypoints come first, sorted by decreasing score;
the remaining slots are padding: zeros in ``keypoints``, ``keypoint_scores`` and
``descriptors``, False in ``mask``. An image yields fewer than ``N`` real keypoints when it has
fewer detections scoring at least ``conf["detection_threshold"]``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from synth.config import ConfigError, merge

from ..core.weights import sha256_file

#: Bump when a change in this package changes what an extractor returns for the same weights,
#: so that feature caches written before the change are not reused.
FEATURES_VERSION = 1


class LocalFeatures(nn.Module):
    """Base class of the frozen keypoint detectors + descriptors.

    Subclasses set :attr:`name`, :attr:`default_conf`, :attr:`descriptor_dim` and implement
    :meth:`_extract`; :meth:`forward` checks the input, runs it without gradients and checks
    the output contract (module docstring).

    The module is frozen: parameters have ``requires_grad=False`` and :meth:`train` keeps it in
    eval mode, so putting a matcher that owns an extractor into training mode does not switch
    batch norm statistics or dropout of the extractor.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[dict[str, Any]] = {"max_keypoints": 1024, "detection_threshold": 0.0}
    descriptor_dim: int

    def __init__(self, conf: dict | None = None) -> None:
        super().__init__()
        self.conf = merge(self.default_conf, conf, where=f"{self.name}.")
        if int(self.conf["max_keypoints"]) <= 0:
            raise ConfigError(
                f"{self.name}.max_keypoints must be > 0, got {self.conf['max_keypoints']}"
            )
        self.max_keypoints = int(self.conf["max_keypoints"])
        #: the weight file in use (None for SIFT); part of :meth:`identity`
        self.weights_path: Path | None = None

    # -- frozen -------------------------------------------------------------------------------
    def freeze(self) -> LocalFeatures:
        """Disable gradients and switch to eval mode (called at the end of ``__init__``)."""
        self.requires_grad_(False)
        return super().train(False)

    def train(self, mode: bool = True) -> LocalFeatures:
        # Frozen features: training mode would change batch norm (ALIKED) for nothing.
        return super().train(False)

    # -- API ----------------------------------------------------------------------------------
    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """Detect and describe keypoints.

        Args:
            image: ``B x 3 x H x W`` float RGB in [0, 1] (``B x 1 x H x W`` grey is accepted).

        Returns:
            ``keypoints`` ``B x N x 2`` (pixels), ``keypoint_scores`` ``B x N``, ``descriptors``
            ``B x N x D`` (L2-normalised), ``mask`` ``B x N`` bool; ``N = max_keypoints``. See
            the module docstring for the padding.
        """
        if image.ndim != 4 or image.shape[1] not in (1, 3):
            raise ValueError(
                f"{self.name}: expected a B x 3 x H x W image, got {tuple(image.shape)}"
            )
        if not image.is_floating_point():
            raise ValueError(f"{self.name}: expected a float image in [0, 1], got {image.dtype}")
        with torch.no_grad():
            # the networks are float32; a half or double image would fail deep inside kornia
            out = self._extract(image.float())
        b, n, d = image.shape[0], self.max_keypoints, self.descriptor_dim
        assert out["keypoints"].shape == (b, n, 2), out["keypoints"].shape
        assert out["descriptors"].shape == (b, n, d), out["descriptors"].shape
        return out

    def _extract(self, image: Tensor) -> dict[str, Tensor]:
        raise NotImplementedError

    def identity(self) -> dict[str, Any]:
        """What determines the output for a given image: a JSON-able dict for cache keys.

        The weight file is identified by its sha256 (not its path), so a moved copy of the same
        file hits the same cache entries.
        """
        conf = {k: v for k, v in self.conf.items() if k != "weights"}
        ident: dict[str, Any] = {
            "extractor": self.name,
            "conf": conf,
            "features_version": FEATURES_VERSION,
        }
        if self.weights_path is not None:
            ident["weights_sha256"] = sha256_file(self.weights_path)
        ident.update(self._backend_identity())
        return ident

    def _backend_identity(self) -> dict[str, Any]:
        return {}


# ----------------------------------------------------------------------------------------------
# Helpers shared by the extractors
# ----------------------------------------------------------------------------------------------


def to_fixed_size(
    keypoints: list[Tensor],
    scores: list[Tensor],
    descriptors: list[Tensor],
    n: int,
    threshold: float | None = None,
) -> dict[str, Tensor]:
    """Pack per-image detections into the fixed-size padded output of :class:`LocalFeatures`.

    Keeps the detections scoring ``>= threshold`` (all when None), sorts them by decreasing
    score, truncates to ``n`` and pads (zeros, mask False). Descriptors are L2-normalised here.

    Args:
        keypoints: per image ``M_i x 2`` pixels.
        scores: per image ``M_i``.
        descriptors: per image ``M_i x D``.
        n: output size ``N``.
        threshold: minimum score, or None.

    Returns:
        The output dict with ``B x N`` leading dimensions.
    """
    kp_out, sc_out, de_out, ma_out = [], [], [], []
    for kp, sc, de in zip(keypoints, scores, descriptors, strict=True):
        kp, sc, de = kp.float(), sc.float(), de.float()
        if threshold is not None:
            keep = sc >= threshold
            kp, sc, de = kp[keep], sc[keep], de[keep]
        # stable: equal scores keep the extractor's order, so output is deterministic
        order = torch.sort(sc, descending=True, stable=True).indices[:n]
        kp, sc, de = kp[order], sc[order], F.normalize(de[order], p=2, dim=-1)
        m = kp.shape[0]
        pad = n - m
        kp_out.append(F.pad(kp, (0, 0, 0, pad)))
        sc_out.append(F.pad(sc, (0, pad)))
        de_out.append(F.pad(de, (0, 0, 0, pad)))
        mask = torch.zeros(n, dtype=torch.bool, device=kp.device)
        mask[:m] = True
        ma_out.append(mask)
    return {
        "keypoints": torch.stack(kp_out),
        "keypoint_scores": torch.stack(sc_out),
        "descriptors": torch.stack(de_out),
        "mask": torch.stack(ma_out),
    }


def load_strict(module: nn.Module, state_dict: dict[str, Tensor], source: str | Path) -> None:
    """``module.load_state_dict(state_dict, strict=True)`` with an error that names the file."""
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as e:
        raise RuntimeError(f"weights in {source} do not fit {type(module).__name__}: {e}") from e


def as_rgb(image: Tensor) -> Tensor:
    """``B x 1 x H x W`` -> ``B x 3 x H x W``; RGB passes through."""
    return image.expand(-1, 3, -1, -1) if image.shape[1] == 1 else image


def as_grey(image: Tensor) -> Tensor:
    """``B x 3 x H x W`` RGB -> ``B x 1 x H x W`` luma (ITU-R 601, as ``cv2.COLOR_RGB2GRAY``)."""
    if image.shape[1] == 1:
        return image
    w = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (image * w).sum(1, keepdim=True)


# ----------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------

#: name -> "module:Class"; imported on demand so that importing adapt.features is cheap.
_REGISTRY: dict[str, str] = {
    "aliked": "adapt.features.aliked:Aliked",
    "disk": "adapt.features.disk:Disk",
    "superpoint": "adapt.features.superpoint:SuperPoint",
    "sift": "adapt.features.sift:Sift",
}


def extractor_names() -> list[str]:
    """Names accepted by :func:`get_extractor`."""
    return sorted(_REGISTRY)


def extractor_class(name: str) -> type[LocalFeatures]:
    """The :class:`LocalFeatures` subclass registered as ``name``."""
    if name not in _REGISTRY:
        raise ConfigError(
            f"unknown extractor '{name}'. Available extractors: {', '.join(extractor_names())}"
        )
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def get_extractor(name: str, conf: dict | None = None) -> LocalFeatures:
    """Build the frozen extractor ``name`` (``aliked``, ``disk``, ``superpoint``, ``sift``).

    Args:
        name: registry name.
        conf: merged into the extractor's ``default_conf`` (unknown keys are an error).

    Raises:
        ConfigError: unknown name (listing the available ones) or unknown config key.
        WeightsNotFound: the weight file is missing.
    """
    return extractor_class(name)(conf)
