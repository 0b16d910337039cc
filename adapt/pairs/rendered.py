"""Rendered pairs as matcher inputs: frozen features (computed once, cached) plus GT labels.

The frozen part of a pipeline (local features, and DINOv2 when guidance is on) runs once per
image through the feature cache, in the main process, before training. The training set then
only reads cached arrays and depth maps and labels keypoints, which is cheap enough for
DataLoader worker processes.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from adapt.core.device import resolve_device
from adapt.core.weights import sha256_file
from adapt.features import DinoV2, FeatureCache, extract_cached, get_extractor
from synth.cameras import parse_baseline
from synth.config import ConfigError, merge
from synth.dataset import DATASET_INFO, PairDataset, PairRecord, read_depth, read_image
from synth.gt import KeypointLabeler
from synth.meshes import MeshRecord
from synth.pipeline import DEFAULT_RENDER_CONF, render_identity, run_render

log = logging.getLogger("adapt.pairs.rendered")


class FrozenFeatures:
    """Local features plus optional DINOv2 guidance for single images, through a cache.

    Config:
        extractor: ``name`` (aliked | disk | superpoint | sift) plus that extractor's settings.
        guidance: ``name`` none | dinov2, plus :class:`adapt.features.DinoV2` settings.
        cache_dir: feature cache folder (None: no cache).
        device: auto | cpu | cuda.
    """

    default_conf: dict[str, Any] = {
        "extractor": {"name": "aliked", "model": "aliked-n16", "max_keypoints": 512},
        "guidance": {"name": "none"},
        "cache_dir": "cache/features",
        "device": "auto",
    }

    #: Sub-configs replaced as a whole (a new extractor name brings its own defaults) and
    #: checked by the extractor and DinoV2 themselves.
    replaced_whole = ("extractor", "guidance")

    def __init__(self, conf: dict | None = None):
        conf = dict(conf or {})
        subs = {k: dict(conf.pop(k, None) or self.default_conf[k]) for k in self.replaced_whole}
        base = {k: v for k, v in self.default_conf.items() if k not in self.replaced_whole}
        merged = {**merge(base, conf, where="features."), **subs}
        self.conf = merged
        ex = dict(merged["extractor"])
        self.extractor = get_extractor(ex.pop("name"), ex)
        g = dict(merged["guidance"])
        gname = g.pop("name", "none")
        if gname not in ("none", "dinov2"):
            raise ConfigError(f"features.guidance.name must be none or dinov2, got {gname!r}")
        self.dino = DinoV2(g) if gname == "dinov2" else None
        self.device = resolve_device(merged["device"])
        self.cache = FeatureCache(merged["cache_dir"]) if merged["cache_dir"] else None

    @property
    def guidance(self) -> str:
        return "dinov2" if self.dino is not None else "none"

    def identity(self) -> dict[str, Any]:
        """What decides the features of an image: for cache keys and checkpoint cards."""
        ident: dict[str, Any] = {"local": self.extractor.identity(), "guidance": self.guidance}
        if self.dino is not None:
            dconf = {k: v for k, v in self.dino.conf.items() if k not in ("weights", "download")}
            ident["dino"] = {"conf": dconf, "weights_sha256": sha256_file(self.dino.weights_path)}
        return ident

    def __call__(self, image: np.ndarray) -> dict[str, Tensor]:
        """Features of one ``H x W x 3`` uint8 image: ``keypoints`` N x 2, ``keypoint_scores``
        N, ``descriptors`` N x D, ``mask`` N, and ``dino`` N x C when guidance is on (CPU)."""
        feats = extract_cached(self.extractor, self.cache, image, self.device)
        if self.dino is not None:
            key = None
            if self.cache is not None:
                key = self.cache.key(image, {"dino_at": self.identity()})
                hit = self.cache.get(key)
                if hit is not None:
                    feats["dino"] = torch.from_numpy(hit["dino"])
                    return {k: v.cpu() for k, v in feats.items()}
            img = torch.from_numpy(np.ascontiguousarray(image)).to(self.device)
            img = img.permute(2, 0, 1)[None].float() / 255.0
            with torch.no_grad():
                dino = self.dino.to(self.device)(img, feats["keypoints"][None].to(self.device))[0]
            feats["dino"] = dino.cpu()
            if self.cache is not None:
                self.cache.put(key, {"dino": feats["dino"].numpy()})
        return {k: v.cpu() for k, v in feats.items()}

    def frozen_modules(self) -> list[torch.nn.Module]:
        return [m for m in (self.extractor, self.dino) if m is not None]


def _view_tensors(feats: dict[str, Tensor], i: int, size: tuple[int, int]) -> dict[str, Tensor]:
    out = {
        f"keypoints{i}": feats["keypoints"].float(),
        f"keypoint_scores{i}": feats["keypoint_scores"].float(),
        f"descriptors{i}": feats["descriptors"].float(),
        f"mask{i}": feats["mask"].bool(),
        f"image_size{i}": torch.tensor(size, dtype=torch.float32),
    }
    if "dino" in feats:
        out[f"dino{i}"] = feats["dino"].float()
    return out


class MatchingPairs(Dataset):
    """Pairs of one or more rendered datasets as matcher inputs with GT labels.

    Items are dicts of tensors without batch dimension: ``keypoints0/1`` N x 2,
    ``descriptors0/1`` N x D, ``keypoint_scores0/1``, ``mask0/1``, ``image_size0/1`` (W, H),
    ``dino0/1`` when guidance is on, ``gt_matches0/1`` (index, -1 unmatched, -2 ignored),
    ``K0/1``, ``T_1_0``, and ``index`` (position in :attr:`records`).

    Features must have been computed with :meth:`precompute` (or are computed on first access
    in the calling process).
    """

    def __init__(
        self,
        datasets: Sequence[PairDataset],
        features: FrozenFeatures,
        labeler: KeypointLabeler | None = None,
        max_keypoints: int | None = None,
    ):
        self.items: list[tuple[Path, PairRecord]] = [
            (d.root, r) for d in datasets for r in d.records
        ]
        self.features = features
        self.labeler = labeler or KeypointLabeler()
        # Use only the top-k cached keypoints (they are sorted by score): cheaper training
        # steps from the same feature cache.
        self.max_keypoints = max_keypoints

    @property
    def records(self) -> list[PairRecord]:
        return [r for _, r in self.items]

    def select(self, keep: Callable[[PairRecord], bool]) -> MatchingPairs:
        """The pairs whose record ``keep`` accepts, in their order, with the same features,
        labels and keypoint cap (an item depends on its own pair alone)."""
        out = copy.copy(self)
        out.items = [(root, rec) for root, rec in self.items if keep(rec)]
        return out

    def repeat(self, counts: Sequence[int]) -> MatchingPairs:
        """The pairs with pair ``i`` appearing ``counts[i]`` times (0 drops it), in their order:
        a training set that samples some pairs more often per epoch."""
        if len(counts) != len(self.items):
            raise ValueError(f"{len(counts)} counts for {len(self.items)} pairs")
        out = copy.copy(self)
        out.items = [item for item, c in zip(self.items, counts) for _ in range(int(c))]
        return out

    def __len__(self) -> int:
        return len(self.items)

    def image(self, index: int, view: int) -> np.ndarray:
        root, rec = self.items[index]
        return read_image(root / rec.files[f"image{view}"])

    def precompute(self, progress: bool = True, desc: str = "features") -> None:
        """Run the frozen features on every image once (cache hits are cheap)."""
        from tqdm.auto import tqdm

        for i in tqdm(range(len(self)), desc=desc, unit="pair", disable=not progress):
            for v in (0, 1):
                self.features(self.image(i, v))

    def view_features(self, index: int, view: int) -> dict[str, Tensor]:
        feats = self.features(self.image(index, view))
        if self.max_keypoints is not None:
            feats = {k: v[: self.max_keypoints] for k, v in feats.items()}
        return feats

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        root, rec = self.items[index]
        item: dict[str, Tensor] = {}
        kpts = []
        for v in (0, 1):
            feats = self.view_features(index, v)
            item.update(_view_tensors(feats, v, (rec.width, rec.height)))
            kpts.append(feats["keypoints"].numpy().astype(np.float64))
        masks = [item["mask0"].numpy(), item["mask1"].numpy()]
        depth0 = read_depth(root / rec.files["depth0"])
        depth1 = read_depth(root / rec.files["depth1"])
        labels = self.labeler(
            kpts[0][masks[0]], kpts[1][masks[1]], depth0, depth1, rec.K(0), rec.K(1),
            rec.T_1_0_matrix,
        )  # fmt: skip
        item["gt_matches0"] = _scatter_labels(labels.matches0, masks[0], masks[1])
        item["gt_matches1"] = _scatter_labels(labels.matches1, masks[1], masks[0])
        item["K0"] = torch.from_numpy(rec.K(0)).float()
        item["K1"] = torch.from_numpy(rec.K(1)).float()
        item["T_1_0"] = torch.from_numpy(rec.T_1_0_matrix).float()
        item["index"] = torch.tensor(index)
        return item


def _scatter_labels(labels: np.ndarray, mask_self: np.ndarray, mask_other: np.ndarray) -> Tensor:
    """Labels computed on the real keypoints, put back at their padded positions.

    Indices point into the other view's real keypoints, which come first (padding is at the
    end), so they are valid padded indices as they are; padded slots get -2 (ignored).
    """
    out = np.full(len(mask_self), -2, dtype=np.int64)
    out[mask_self] = labels
    assert mask_other[: mask_other.sum()].all(), "real keypoints must precede padding"
    return torch.from_numpy(out)


def collate(items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Stack items into a batch, padding keypoint-indexed tensors to the largest N and M."""
    out: dict[str, Tensor] = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        if vals[0].ndim >= 1 and any(v.shape != vals[0].shape for v in vals):
            n = max(v.shape[0] for v in vals)
            fill = -2 if key.startswith("gt_matches") else 0
            vals = [torch.cat([v, v.new_full((n - v.shape[0], *v.shape[1:]), fill)]) for v in vals]
        out[key] = torch.stack(vals)
    return out


# ----------------------------------------------------------------------------- rendered sets
def mesh_layouts(meshes: Path, render_conf: dict) -> list[str]:
    """The layouts of every object under ``meshes`` (they enter a render's identity)."""
    from synth.meshes import scan_meshes

    return [r.layout for r in scan_meshes(meshes, render_conf.get("categories_csv"))]


def render_dir(
    cache: Path, meshes: Path, render_conf: dict, layouts: list[str] | None = None
) -> Path:
    """The cache folder of one render of ``meshes`` (by folder and render identity);
    ``layouts``: :func:`mesh_layouts` of ``meshes`` where the caller has them already."""
    if layouts is None:
        layouts = mesh_layouts(meshes, render_conf)
    ident = render_identity(render_conf, layouts)
    key = json.dumps({"meshes": str(meshes.resolve()), "render": ident}, sort_keys=True)
    return cache / "renders" / hashlib.sha256(key.encode()).hexdigest()[:16]


def render_sets(
    meshes: Path,
    objects: list[MeshRecord],
    render: dict,
    pairs: dict[str, int],
    cache: Path,
    progress: bool,
    seed_offset: int = 0,
) -> list[PairDataset]:
    """Render ``pairs[baseline]`` pairs per object for each baseline; one dataset each."""
    out = []
    ids = [r.mesh_id for r in objects]
    layouts = mesh_layouts(meshes, merge(DEFAULT_RENDER_CONF, render))  # one scan for all subsets
    for baseline, count in pairs.items():
        if not count:
            continue
        conf = merge(DEFAULT_RENDER_CONF, render)
        conf["pairs_per_mesh"] = int(count)
        conf["camera"]["baseline"] = list(parse_baseline(baseline))
        conf["seed"] = int(conf["seed"]) + seed_offset
        folder = render_dir(cache, meshes, conf, layouts)
        summary = run_render(meshes, folder, conf, progress=progress, mesh_ids=ids)
        if summary.failed_pairs:
            log.warning("%d pairs could not be rendered: %s", len(summary.failed_pairs),
                        summary.failed_pairs[:3])  # fmt: skip
        if summary.rendered + summary.reused == 0 and not (folder / DATASET_INFO).is_file():
            continue  # not one pair of this baseline rendered (the warning above says why)
        out.append(PairDataset(folder, mesh_ids=ids))
    return out
