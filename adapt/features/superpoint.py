"""SuperPoint (MagicLeap release architecture and weight layout), implemented here.

The weights ``superpoint_v1.pth`` cannot be shipped; see
:data:`adapt.core.weights.SUPERPOINT_HOW_TO_GET` for where to get them and where to put them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from synth.config import ConfigError

from ..core.weights import (
    SUPERPOINT_FILE,
    SUPERPOINT_HOW_TO_GET,
    find_user_weight,
    load_state_dict_file,
)
from .base import LocalFeatures, as_grey, load_strict, to_fixed_size

CELL = 8
#: descriptor sampling conventions, see :func:`sample_descriptors`
SAMPLING = ("centre", "superglue", "magicleap")


class SuperPointNet(nn.Module):
    """The SuperPoint network with the key layout of the released ``superpoint_v1.pth``.

    Shared VGG-style encoder ``conv1a .. conv4b`` (3x3 convs, ReLU, 2x2 max-pool after blocks
    1-3), detector head ``convPa`` (3x3, 256) + ``convPb`` (1x1, 65 = 64 cell positions + a
    "no keypoint" dustbin), descriptor head ``convDa`` (3x3, 256) + ``convDb`` (1x1, 256).
    """

    def __init__(self) -> None:
        super().__init__()
        c1, c2, c3, c4, c5, d1 = 64, 64, 128, 128, 256, 256

        def conv(cin: int, cout: int, k: int = 3) -> nn.Conv2d:
            return nn.Conv2d(cin, cout, kernel_size=k, stride=1, padding=k // 2)

        self.conv1a, self.conv1b = conv(1, c1), conv(c1, c1)
        self.conv2a, self.conv2b = conv(c1, c2), conv(c2, c2)
        self.conv3a, self.conv3b = conv(c2, c3), conv(c3, c3)
        self.conv4a, self.conv4b = conv(c3, c4), conv(c4, c4)
        self.convPa, self.convPb = conv(c4, c5), conv(c5, CELL * CELL + 1, 1)
        self.convDa, self.convDb = conv(c4, c5), conv(c5, d1, 1)

    def forward(self, grey: Tensor) -> tuple[Tensor, Tensor]:
        """Run the network.

        Args:
            grey: ``B x 1 x H x W`` in [0, 1], ``H`` and ``W`` multiples of 8.

        Returns:
            ``semi`` ``B x 65 x H/8 x W/8`` detector logits and ``desc``
            ``B x 256 x H/8 x W/8`` L2-normalised dense descriptors.
        """
        x = F.relu(self.conv1b(F.relu(self.conv1a(grey))))
        x = F.max_pool2d(x, 2)
        x = F.relu(self.conv2b(F.relu(self.conv2a(x))))
        x = F.max_pool2d(x, 2)
        x = F.relu(self.conv3b(F.relu(self.conv3a(x))))
        x = F.max_pool2d(x, 2)
        x = F.relu(self.conv4b(F.relu(self.conv4a(x))))
        semi = self.convPb(F.relu(self.convPa(x)))
        desc = F.normalize(self.convDb(F.relu(self.convDa(x))), p=2, dim=1)
        return semi, desc


def semi_to_heatmap(semi: Tensor) -> Tensor:
    """Detector logits to a full-resolution keypoint probability map.

    Softmax over the 65 channels, drop the dustbin, then channel ``k = 8 r + c`` of cell
    ``(i, j)`` becomes pixel ``(row 8 i + r, col 8 j + c)``, as in the release.

    Args:
        semi: ``B x 65 x Hc x Wc``.

    Returns:
        ``B x 8 Hc x 8 Wc`` probabilities.
    """
    b, _, hc, wc = semi.shape
    prob = semi.softmax(1)[:, :-1]
    prob = prob.reshape(b, CELL, CELL, hc, wc).permute(0, 3, 1, 4, 2)
    return prob.reshape(b, hc * CELL, wc * CELL)


def greedy_nms(scores: Tensor, candidates: Tensor, radius: int) -> Tensor:
    """Greedy non-maximum suppression with a square window, as SuperPoint's ``nms_fast``.

    The release visits candidates by decreasing score and keeps one unless an already kept
    point lies within ``radius`` pixels (Chebyshev distance), then suppresses its
    ``(2 radius + 1)^2`` window. This computes the same set in parallel: a candidate that is
    the maximum of the undecided candidates in its window has no kept point of higher score
    near it (those would have suppressed it), so the greedy pass keeps it; keeping those and
    suppressing their windows, repeated until no candidate is undecided, decides every point
    exactly as the sequential pass. Ties are broken by raster index (earlier wins), which
    the release leaves to ``np.argsort``.

    Args:
        scores: ``B x H x W``.
        candidates: ``B x H x W`` bool, the points taking part (score above threshold).
        radius: suppression radius in pixels.

    Returns:
        ``B x H x W`` bool, the kept points.
    """
    b, h, w = scores.shape
    k = 2 * radius + 1
    # Unique ranks make "the maximum in the window" unambiguous; float32 holds integers
    # exactly up to 2^24, beyond that float64.
    dtype = torch.float32 if h * w < 2**24 else torch.float64
    flat = scores.reshape(b, -1)
    order = torch.sort(flat, dim=1, descending=True, stable=True).indices
    rank = torch.empty_like(flat, dtype=dtype)
    ar = torch.arange(h * w, 0, -1, device=scores.device, dtype=dtype).expand(b, -1)
    rank.scatter_(1, order, ar)
    rank = rank.view(b, 1, h, w)
    undecided = candidates.view(b, 1, h, w).clone()
    kept = torch.zeros_like(undecided)
    while bool(undecided.any()):
        r = torch.where(undecided, rank, torch.zeros_like(rank))
        local = undecided & (F.max_pool2d(r, k, stride=1, padding=radius) == r)
        kept |= local
        suppressed = F.max_pool2d(local.to(dtype), k, stride=1, padding=radius) > 0
        undecided &= ~suppressed
    return kept.view(b, h, w)


def sample_descriptors(desc: Tensor, keypoints: Tensor, mode: str = "centre") -> Tensor:
    """Bilinearly sample a stride-8 descriptor map at pixel keypoints.

    Args:
        desc: ``B x D x Hc x Wc``, cell ``(i, j)`` covering pixels ``8 i .. 8 i + 7``.
        keypoints: ``B x N x 2`` pixels (our convention).
        mode: where a cell's descriptor is taken to sit:

            - ``"centre"``: at its centre pixel ``8 j + 3.5`` (exact in our convention);
            - ``"superglue"``: SuperGluePretrainedNetwork's ``sample_descriptors``: pixel
              ``3.5`` is cell 0 but pixel ``8 Wc - 1`` is the last cell (up to 0.44 cell off
              ``"centre"`` at the far border);
            - ``"magicleap"``: the release demo's ``x / (W / 2) - 1`` with
              ``align_corners=True``: pixel 0 is cell 0 and pixel ``8 Wc`` the last cell.

    Returns:
        ``B x N x D``, L2-normalised.
    """
    _, _, hc, wc = desc.shape
    cells = keypoints.new_tensor([wc, hc])
    if mode == "centre":
        # cell coordinate (x - 3.5) / 8, to [-1, 1] with align_corners=True
        grid = (keypoints - (CELL / 2 - 0.5)) / (CELL * (cells - 1).clamp(min=1)) * 2 - 1
    elif mode == "superglue":
        grid = (keypoints - (CELL / 2 - 0.5)) / (cells * CELL - CELL / 2 - 0.5) * 2 - 1
    elif mode == "magicleap":
        grid = keypoints / (cells * CELL / 2) - 1
    else:
        raise ConfigError(f"superpoint.descriptor_sampling '{mode}': one of {', '.join(SAMPLING)}")
    out = F.grid_sample(desc, grid[:, None].to(desc.dtype), mode="bilinear", align_corners=True)
    return F.normalize(out[:, :, 0].transpose(1, 2), p=2, dim=-1)


class SuperPoint(LocalFeatures):
    """SuperPoint keypoints (integer pixels) and 256-d descriptors.

    Pipeline of the MagicLeap release (``SuperPointFrontend``): grey image, network, softmax
    heatmap, candidates scoring ``>= detection_threshold``, greedy NMS (:func:`greedy_nms`),
    removal of points within ``remove_borders`` pixels of the border (after NMS, as in the
    release), sort by score, top ``max_keypoints``, descriptors sampled bilinearly
    (:func:`sample_descriptors`) and L2-normalised. Images whose sides are not multiples of 8
    are replicate-padded at the bottom/right and the heatmap cropped back.

    Config:
        max_keypoints: ``N``.
        detection_threshold: minimum heatmap probability (release demo 0.015; 0.005 as in
            SuperGlue, which the default follows).
        nms_radius: greedy NMS radius in pixels (release 4).
        remove_borders: border width in pixels without keypoints (release 4).
        descriptor_sampling: ``"centre"`` (default), ``"superglue"`` or ``"magicleap"``, see
            :func:`sample_descriptors`.
        weights: path of ``superpoint_v1.pth``; default
            ``torch.hub.get_dir()/checkpoints/superpoint_v1.pth``.
    """

    name = "superpoint"
    default_conf = {
        "max_keypoints": 1024,
        "detection_threshold": 0.005,
        "nms_radius": 4,
        "remove_borders": 4,
        "descriptor_sampling": "centre",
        "weights": None,
    }
    descriptor_dim = 256

    def __init__(self, conf: dict | None = None) -> None:
        super().__init__(conf)
        if self.conf["descriptor_sampling"] not in SAMPLING:
            raise ConfigError(
                f"superpoint.descriptor_sampling '{self.conf['descriptor_sampling']}': "
                f"one of {', '.join(SAMPLING)}"
            )
        self.net = SuperPointNet()
        self.weights_path = find_user_weight(
            SUPERPOINT_FILE, self.conf["weights"], SUPERPOINT_HOW_TO_GET,
            key="features.extractor.weights",
        )  # fmt: skip
        load_strict(self.net, load_state_dict_file(self.weights_path), self.weights_path)
        self.freeze()

    def detect(self, heatmap: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """Keypoints from a heatmap: threshold, NMS, border removal.

        Args:
            heatmap: ``B x H x W`` probabilities, pixel ``(row y, col x)`` = keypoint ``(x, y)``.

        Returns:
            Per image ``M x 2`` pixel keypoints (float, integer-valued) and ``M`` scores, in
            raster order (sorting and top-k happen in :func:`to_fixed_size`).
        """
        _, h, w = heatmap.shape
        cand = heatmap >= self.conf["detection_threshold"]
        kept = greedy_nms(heatmap, cand, int(self.conf["nms_radius"]))
        bord = int(self.conf["remove_borders"])
        if bord > 0:
            inside = torch.zeros_like(kept)
            inside[:, bord : h - bord, bord : w - bord] = True
            kept &= inside
        kps, scores = [], []
        for hm, k in zip(heatmap, kept):
            yx = k.nonzero()
            kps.append(yx.flip(1).to(heatmap.dtype))
            scores.append(hm[yx[:, 0], yx[:, 1]])
        return kps, scores

    def _extract(self, image: Tensor) -> dict[str, Tensor]:
        grey = as_grey(image)
        h, w = grey.shape[-2:]
        ph, pw = (-h) % CELL, (-w) % CELL
        if ph or pw:
            grey = F.pad(grey, (0, pw, 0, ph), mode="replicate")
        semi, desc = self.net(grey)
        heatmap = semi_to_heatmap(semi)[:, :h, :w]
        kps, scores = self.detect(heatmap)
        # keep only the top N before sampling descriptors (sampling is per keypoint)
        top = [
            torch.sort(s, descending=True, stable=True).indices[: self.max_keypoints]
            for s in scores
        ]
        kps = [k[t] for k, t in zip(kps, top)]
        scores = [s[t] for s, t in zip(scores, top)]
        descs = [
            sample_descriptors(d[None], k[None], self.conf["descriptor_sampling"])[0]
            for d, k in zip(desc, kps)
        ]
        return to_fixed_size(kps, scores, descs, self.max_keypoints)
