"""DISK (kornia's model class) with the bundled ``disk-depth-save.pth``."""

from __future__ import annotations

from typing import Any

import kornia
import kornia.feature as KF
import torch
from torch import Tensor

from ..core.weights import bundled_weight, configured_weight, load_state_dict_file
from .base import LocalFeatures, as_rgb, load_strict, to_fixed_size


class Disk(LocalFeatures):
    """DISK keypoints and 128-d descriptors (:class:`kornia.feature.DISK`, "depth" weights).

    Keypoints are the integer pixels of the heatmap's strict local maxima; the heatmap has the
    image's resolution, so heatmap column ``x`` is pixel ``x`` (our convention, no offset).
    Images whose sides are not multiples of 16 are zero-padded at the bottom/right for the
    U-Net and the maps cropped back, so no keypoint lies in the padding.

    Config:
        max_keypoints: ``N``, the ``N`` strongest maxima per image.
        detection_threshold: minimum heatmap value (a logit); 0 as in the DISK release.
        nms_window_size: side of the non-maximum suppression window in pixels.
        weights: path of a DISK checkpoint (``{"extractor": state_dict}`` as released, or the
            bare state dict); default the bundled ``disk-depth-save.pth``.
    """

    name = "disk"
    default_conf = {
        "max_keypoints": 1024,
        "detection_threshold": 0.0,
        "nms_window_size": 5,
        "weights": None,
    }
    descriptor_dim = 128

    def __init__(self, conf: dict | None = None) -> None:
        super().__init__(conf)
        self.net = KF.DISK(desc_dim=self.descriptor_dim)
        w = self.conf["weights"]
        self.weights_path = (
            configured_weight(w, "features.extractor.weights")
            if w is not None
            else bundled_weight("disk-depth-save.pth")
        )
        sd = load_state_dict_file(self.weights_path)
        # The release nests the model under "extractor" (its training checkpoint also held the
        # optimiser); inside it the keys are kornia's, so nothing is renamed.
        if "extractor" in sd and isinstance(sd["extractor"], dict):
            sd = sd["extractor"]
        load_strict(self.net, sd, self.weights_path)
        self.freeze()

    def _extract(self, image: Tensor) -> dict[str, Tensor]:
        # no threshold inside kornia: the N strongest maxima, then ours (same set, see base)
        feats = self.net(
            as_rgb(image),
            n=self.max_keypoints,
            window_size=int(self.conf["nms_window_size"]),
            score_threshold=-torch.inf,
            pad_if_not_divisible=True,
        )
        return to_fixed_size(
            [f.keypoints for f in feats],
            [f.detection_scores for f in feats],
            [f.descriptors for f in feats],
            self.max_keypoints,
            self.conf["detection_threshold"],
        )

    def _backend_identity(self) -> dict[str, Any]:
        return {"backend": f"kornia {kornia.__version__}"}
