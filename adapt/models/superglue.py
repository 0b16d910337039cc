"""SuperGlue (Sarlin et al., CVPR 2020), OmniGlue's baseline, in this toolkit's interface.

Same blocks, sizes and Sinkhorn head as :mod:`adapt.models.omniglue`, but positions are
*entangled* with the descriptors: SuperGlue's keypoint encoder adds ``MLP(x, y, score)`` to the
descriptor once at the input, so positions reach the values of every attention; attention is
full (no guidance) and plain (``q = Wq d``, ``k = Wk d``, ``v = Wv d``).

Deviation from the original: LayerNorm instead of BatchNorm in the MLPs (padding-invariant), and a
linear input projection when the descriptor width differs from ``dim``. ``head: dual_softmax``
(not the paper's) replaces the Sinkhorn head with LightGlue's dual softmax and matchability
(:mod:`adapt.models.dual_softmax`), as OmniGlue's option does.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from adapt.models.attention import GNNBlock
from adapt.models.base import (
    MLP,
    BaseMatcher,
    check_choice,
    match_outputs,
    normalize_keypoints,
    resolve_size,
)
from adapt.models.dual_softmax import DualSoftmaxHead
from adapt.models.sinkhorn import SinkhornHead


class SuperGlue(BaseMatcher):
    """SuperGlue matcher; inputs/outputs as in :mod:`adapt.models.base`.

    ``keypoint_scores0/1`` (B x N) feed the keypoint encoder; where absent they count as 1.
    """

    default_conf: dict[str, Any] = {
        "size": "paper",  # "paper" (9 blocks, 256-d) | "cpu-small" (4 blocks, 128-d)
        "dim": None,
        "n_layers": None,
        "heads": None,
        "input_dim": 128,
        # update-MLP activation: relu (the paper) | gelu (LightGlue's, for a LightGlue warm start)
        "mlp_activation": "relu",
        "head": "sinkhorn",  # "sinkhorn" (the paper: one learnable dustbin) | "dual_softmax"
        "sinkhorn_iters": 100,
        "filter_threshold": 0.2,
        "loss": {"nll_balancing": 0.5},
    }

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        super().__init__(conf)
        check_choice(self.conf, "head", ("sinkhorn", "dual_softmax"))
        dim, n_layers, heads = resolve_size(self.conf)
        in_dim = self.conf["input_dim"]
        self.input_proj = nn.Identity() if in_dim == dim else nn.Linear(in_dim, dim)
        self.kenc = MLP([3, 32, 64, 128, 256, dim])
        self.layers = nn.ModuleList(
            [GNNBlock(dim, heads, self.conf["mlp_activation"]) for _ in range(n_layers)]
        )
        self.head: nn.Module = (
            DualSoftmaxHead(dim) if self.conf["head"] == "dual_softmax"
            else SinkhornHead(dim, self.conf["sinkhorn_iters"])
        )  # fmt: skip

    def _forward(self, data: dict[str, torch.Tensor]) -> dict[str, Any]:
        mask0, mask1 = data["mask0"], data["mask1"]
        desc = []
        for i in "01":
            d = data[f"descriptors{i}"]
            if d.shape[-1] != self.conf["input_dim"]:
                raise ValueError(
                    f"descriptors{i} have width {d.shape[-1]} but conf input_dim is "
                    f"{self.conf['input_dim']}"
                )
            kpts = normalize_keypoints(data[f"keypoints{i}"], data[f"image_size{i}"])
            scores = data.get(f"keypoint_scores{i}")
            scores = kpts.new_ones(kpts.shape[:2]) if scores is None else scores.to(kpts)
            desc.append(self.input_proj(d) + self.kenc(torch.cat([kpts, scores[..., None]], -1)))
        d0, d1 = desc
        none = (None, None)
        for layer in self.layers:
            d0, d1 = layer(d0, d1, mask0, mask1, none, none, none, none, "dense")
        log_assignment = self.head(d0, d1, mask0, mask1)
        return match_outputs(log_assignment, self.conf["filter_threshold"], mask0, mask1)
