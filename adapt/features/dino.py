"""DINOv2 guidance features for OmniGlue: a ViT that loads the official checkpoints, and
bilinear sampling of its patch tokens at keypoints.

The ViT is implemented here (kornia 0.9.2 has a DINOv2 copy only as a private part of DeDoDe,
``kornia.feature.dedode.transformer``, which is not a stable API across the kornia versions we
allow). It reads the official ``dinov2_vit{s,b,l,g}14_pretrain.pth`` key layout exactly:
``cls_token``, ``pos_embed``, ``mask_token``, ``patch_embed.proj``, ``blocks.<i>.{norm1,
attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}`` (ViT-g: ``mlp.w12``,
``mlp.w3``, SwiGLU) and ``norm``. Width, depth and MLP type are read from the checkpoint and
checked against the requested model.
"""

from __future__ import annotations

import re
import socket
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from synth.config import ConfigError, merge

from ..core.weights import (
    DINOV2_FILES,
    WeightsNotFound,
    dinov2_how_to_get,
    dinov2_url,
    find_user_weight,
    hub_checkpoint_dir,
    load_state_dict_file,
)

PATCH = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: patch grid of the 518 x 518 pretraining resolution, the grid ``pos_embed`` is stored for
PRETRAIN_GRID = 37


@dataclass(frozen=True)
class VitSpec:
    """Architecture of one DINOv2 backbone."""

    embed_dim: int
    depth: int
    num_heads: int
    ffn: str  # "mlp" (GELU MLP, fc1/fc2) or "swiglu" (w12/w3)
    hidden_dim: int


#: the four official backbones (``hubconf.py`` of facebookresearch/dinov2)
DINOV2_SPECS = {
    "vits14": VitSpec(384, 12, 6, "mlp", 1536),
    "vitb14": VitSpec(768, 12, 12, "mlp", 3072),
    "vitl14": VitSpec(1024, 24, 16, "mlp", 4096),
    # hidden 4096 = the SwiGLU rounding of 4 * 1536 * 2 / 3 to a multiple of 8
    "vitg14": VitSpec(1536, 40, 24, "swiglu", 4096),
}


class _Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        qkv = (
            self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        )
        x = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, spec: VitSpec) -> None:
        super().__init__()
        d = spec.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = _Attention(d, spec.num_heads)
        self.ls1 = _LayerScale(d)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = _Mlp(d, spec.hidden_dim) if spec.ffn == "mlp" else _SwiGLU(d, spec.hidden_dim)
        self.ls2 = _LayerScale(d)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=PATCH, stride=PATCH)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoViT(nn.Module):
    """The DINOv2 ViT/14 backbone (inference only: no drop path, no masking, no registers).

    Args:
        spec: architecture, e.g. ``DINOV2_SPECS["vitb14"]``.
    """

    def __init__(self, spec: VitSpec) -> None:
        super().__init__()
        d = spec.embed_dim
        self.spec = spec
        self.patch_embed = _PatchEmbed(d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + PRETRAIN_GRID**2, d))
        # only used for masked-image training; kept so the official state dict loads strictly
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList(_Block(spec) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def interpolate_pos_encoding(self, h: int, w: int) -> Tensor:
        """Positional embedding for an ``h x w`` patch grid, ``1 x (1 + h w) x C``.

        Bicubic resampling of the stored 37 x 37 grid exactly as the official code (and the
        copy in the OmniGlue release): ``scale_factor = (h + 0.1) / 37, (w + 0.1) / 37``,
        ``align_corners=False``, no antialiasing; returned unchanged for a 37 x 37 grid.
        """
        pos = self.pos_embed
        m = PRETRAIN_GRID
        if h == m and w == m:
            return pos
        cls_pos, patch_pos = pos[:, :1].float(), pos[:, 1:].float()
        grid = patch_pos.reshape(1, m, m, -1).permute(0, 3, 1, 2)
        # The official code passes a scale factor, not a size; interpolate then maps output
        # pixels with that factor, so it is kept for identical numbers (the +0.1 avoids
        # floor() rounding the output size down).
        grid = F.interpolate(
            grid, scale_factor=((h + 0.1) / m, (w + 0.1) / m), mode="bicubic", align_corners=False
        )
        assert grid.shape[-2:] == (h, w), grid.shape
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([cls_pos, patch_pos], dim=1).to(pos.dtype)

    def forward(self, x: Tensor) -> Tensor:
        """Patch tokens of the last block after the final norm.

        Args:
            x: ``B x 3 x H x W`` ImageNet-normalised, ``H`` and ``W`` multiples of 14.

        Returns:
            ``B x C x H/14 x W/14`` (cls token dropped).
        """
        b, _, hh, ww = x.shape
        h, w = hh // PATCH, ww // PATCH
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], dim=1)
        t = t + self.interpolate_pos_encoding(h, w).to(t.dtype)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)[:, 1:]
        return t.transpose(1, 2).reshape(b, -1, h, w)


def spec_from_state_dict(sd: dict[str, Tensor]) -> VitSpec:
    """Read width, depth and MLP type of a DINOv2 state dict (heads: 64 channels each)."""
    if "cls_token" not in sd or "pos_embed" not in sd:
        raise ValueError("not a DINOv2 state dict: no cls_token / pos_embed")
    d = sd["cls_token"].shape[-1]
    depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k)))
    if "blocks.0.mlp.fc1.weight" in sd:
        ffn, hidden = "mlp", sd["blocks.0.mlp.fc1.weight"].shape[0]
    elif "blocks.0.mlp.w3.weight" in sd:
        ffn, hidden = "swiglu", sd["blocks.0.mlp.w3.weight"].shape[1]
    else:
        raise ValueError("DINOv2 state dict: no blocks.0.mlp.fc1 or blocks.0.mlp.w3")
    return VitSpec(d, depth, d // 64, ffn, hidden)


def _network_allows(url: str, timeout: float = 3.0) -> bool:
    """Whether the host of ``url`` accepts a TCP connection within ``timeout`` seconds."""
    host = urllib.parse.urlparse(url).hostname
    try:
        with socket.create_connection((host, 443), timeout=timeout):
            return True
    except OSError:
        return False


def find_dinov2_weights(model: str, explicit: str | None = None, download: bool = True) -> Path:
    """Locate ``dinov2_<model>_pretrain.pth``.

    Order: ``explicit`` path (only that one when given); the torch hub checkpoint folder
    (:func:`adapt.core.weights.hub_checkpoint_dir`); a download of the official URL into that folder
    when ``download`` is set and the host answers within 3 s.

    Raises:
        WeightsNotFound: naming the file, the places searched and the official URL.
    """
    filename = DINOV2_FILES[model]
    try:
        return find_user_weight(
            filename, explicit, dinov2_how_to_get(model), key="features.guidance.weights"
        )
    except WeightsNotFound as missing:
        if explicit is not None or not download:
            raise
        url = dinov2_url(model)
        if not _network_allows(url):
            raise WeightsNotFound(f"{missing} (Download of {url} failed: no network.)") from None
        folder = hub_checkpoint_dir()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            # the file only: loading it here would hold a whole state dict (ViT-g: 4.4 GB) in
            # memory just to drop it; the model loads it memory-mapped
            torch.hub.download_url_to_file(url, str(folder / filename), progress=True)
        except Exception as e:  # any network / disk failure ends as the same message
            raise WeightsNotFound(f"{missing} (Download of {url} failed: {e}.)") from e
        return find_user_weight(filename, None, dinov2_how_to_get(model))


class DinoV2(nn.Module):
    """Frozen DINOv2 features sampled at keypoints, preprocessed as in the OmniGlue release.

    Preprocessing: if the long side exceeds ``long_side`` the image is resized (bilinear,
    ``align_corners=False``, as ``cv2.INTER_LINEAR``) so that it equals ``long_side``, the other
    side ``int(long_side * short / long)``; images at most ``long_side`` keep their size (as the
    release; ``upscale: true`` enlarges them too). Both sides are then floored to multiples of
    14 by the same resize (a slight anisotropic squeeze, not a crop): 640 x 480 ->
    630 x 462, a 45 x 33 patch grid. ImageNet normalisation; tokens of the last block after the
    final norm, cls token dropped.

    Keypoint convention (``grid: "centre"``, default): the token of patch ``(i, j)`` sits at the
    centre of its 14 x 14 pixels in the resized image, which in the original image of width
    ``W`` with ``w`` patch columns is pixel ``x = (j + 0.5) W / w - 0.5`` (pixel centres at
    integers, our convention); likewise for ``y``. Keypoints are sampled bilinearly between
    those positions and clamped to the outer patch centres beyond them (border padding).
    ``grid: "omniglue"`` reproduces the release instead: patch ``j`` at ``x = j W / w``
    (its top-left corner), clamped at the last patch.

    Config:
        model: ``vits14`` | ``vitb14`` | ``vitl14`` | ``vitg14`` (384 / 768 / 1024 / 1536 channels).
        weights: path of the official checkpoint (``.pth`` or ``.safetensors``); default the
            torch hub checkpoint folder, see :func:`find_dinov2_weights`.
        long_side: maximum long side in pixels before patching (630 in OmniGlue).
        upscale: also enlarge images whose long side is smaller than ``long_side``.
        grid: ``"centre"`` or ``"omniglue"``, see above.
        download: try the official URL when the file is not found (never when ``weights`` is
            given).
    """

    default_conf = {
        "model": "vitb14",
        "weights": None,
        "long_side": 630,
        "upscale": False,
        "grid": "centre",
        "download": True,
    }

    def __init__(self, conf: dict | None = None) -> None:
        super().__init__()
        self.conf = merge(self.default_conf, conf, where="dino.")
        model = self.conf["model"]
        if model not in DINOV2_SPECS:
            raise ConfigError(f"dino.model '{model}' unknown; one of {', '.join(DINOV2_SPECS)}")
        if self.conf["grid"] not in ("centre", "omniglue"):
            raise ConfigError(f"dino.grid '{self.conf['grid']}': use 'centre' or 'omniglue'")
        self.weights_path = find_dinov2_weights(
            model, self.conf["weights"], bool(self.conf["download"])
        )
        sd = load_state_dict_file(self.weights_path)
        try:
            got = spec_from_state_dict(sd)
        except ValueError as e:
            raise ValueError(f"{self.weights_path}: {e}") from e
        want = DINOV2_SPECS[model]
        if (got.embed_dim, got.depth, got.ffn, got.hidden_dim) != (
            want.embed_dim,
            want.depth,
            want.ffn,
            want.hidden_dim,
        ):
            raise ValueError(
                f"{self.weights_path} holds a ViT of width {got.embed_dim}, depth {got.depth}, "
                f"{got.ffn} MLP {got.hidden_dim}; dino.model '{model}' needs width "
                f"{want.embed_dim}, depth {want.depth}, {want.ffn} MLP {want.hidden_dim}"
            )
        # Built on the meta device and filled by assignment: no random init and no second copy
        # of the weights (ViT-g has 1.1 B parameters).
        with torch.device("meta"):
            self.vit = DinoViT(want)
        try:
            self.vit.load_state_dict(sd, strict=True, assign=True)
        except RuntimeError as e:
            raise RuntimeError(
                f"weights in {self.weights_path} do not fit DINOv2 {model}: {e}"
            ) from e
        self.vit.float()  # assignment keeps the file's dtype; a half-precision copy would fail
        self.feature_dim = want.embed_dim
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> DinoV2:
        # frozen backbone: stays in eval mode whatever the owning matcher does
        return super().train(False)

    def resized_size(self, h: int, w: int) -> tuple[int, int]:
        """Network input size ``(H', W')`` for an ``h x w`` image, multiples of 14."""
        long = self.conf["long_side"]
        if max(h, w) > long or (self.conf["upscale"] and max(h, w) < long):
            if h > w:
                h, w = long, int(long * w / h)
            else:
                h, w = int(long * h / w), long
        hh, ww = (h // PATCH) * PATCH, (w // PATCH) * PATCH
        if hh == 0 or ww == 0:
            raise ValueError(f"image of {h} x {w} pixels is smaller than one 14 x 14 patch")
        return hh, ww

    def patch_features(self, image: Tensor) -> Tensor:
        """Dense patch tokens.

        Args:
            image: ``B x 3 x H x W`` RGB in [0, 1].

        Returns:
            ``B x C x h x w``, ``h = H'/14``, ``w = W'/14`` (:meth:`resized_size`).
        """
        hh, ww = self.resized_size(*image.shape[-2:])
        x = image.float()
        if (hh, ww) != tuple(image.shape[-2:]):
            x = F.interpolate(x, size=(hh, ww), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        with torch.no_grad():
            return self.vit(x)

    def sample(self, features: Tensor, keypoints: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Sample patch tokens at pixel keypoints of the original image.

        Args:
            features: ``B x C x h x w`` from :meth:`patch_features`.
            keypoints: ``B x N x 2`` pixels ``(x, y)`` of the ``H x W`` image.
            image_size: ``(H, W)`` of the original image.

        Returns:
            ``B x N x C``.
        """
        h_img, w_img = image_size
        h, w = features.shape[-2:]
        kp = keypoints.to(features.dtype)
        img_wh = kp.new_tensor([w_img, h_img])
        grid_wh = kp.new_tensor([w, h])
        if self.conf["grid"] == "centre":
            # patch centres at (j + 0.5) W / w - 0.5: exactly align_corners=False
            norm = (kp + 0.5) / img_wh * 2 - 1
            align = False
        else:
            # the release: g = x w / W in patch units, patch j at g = j
            g = kp / img_wh * grid_wh
            norm = g / (grid_wh - 1).clamp(min=1) * 2 - 1
            align = True
        out = F.grid_sample(
            features, norm[:, None], mode="bilinear", padding_mode="border", align_corners=align
        )
        return out[:, :, 0].transpose(1, 2)

    def forward(self, image: Tensor, keypoints: Tensor) -> Tensor:
        """DINOv2 features at keypoints.

        Args:
            image: ``B x 3 x H x W`` RGB in [0, 1].
            keypoints: ``B x N x 2`` pixels of that image (our convention, see class docstring).

        Returns:
            ``B x N x C`` un-normalised features (the matcher normalises them).
        """
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"dino: expected a B x 3 x H x W image, got {tuple(image.shape)}")
        feats = self.patch_features(image)
        return self.sample(feats, keypoints, tuple(image.shape[-2:]))


__all__ = [
    "DINOV2_SPECS",
    "DinoV2",
    "DinoViT",
    "VitSpec",
    "find_dinov2_weights",
    "spec_from_state_dict",
]
