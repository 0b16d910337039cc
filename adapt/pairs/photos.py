"""Posed photos as matcher inputs: COLMAP text models (one object each) into pairs drawn by
relative rotation, with the item layout of :class:`adapt.pairs.rendered.MatchingPairs`, so that
evaluation, validation during fine-tuning and the operating-point rule run on photos as on
renders (``adapt eval --photos``, ``adapt finetune --val-photos``, ``adapt sweep --photos``).

Photos have no depth: there are no ground-truth matches, only COLMAP's poses (their own error,
typically < 0.5 deg for a good reconstruction, is a floor under the smallest threshold).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapt.evaluation.evaluate import subset_name
from adapt.pairs.colmap import ColmapError


class PhotoViews:
    """Photos of one model, undistorted and resized once, with their features (cached here)."""

    def __init__(self, model: Any, features: Any, max_size: int | None) -> None:
        self.model, self.features, self.max_size = model, features, max_size
        self._views: dict[int, dict[str, Any]] = {}

    def __getitem__(self, i: int) -> dict[str, Any]:
        """View ``i``: ``image`` (H x W x 3 uint8), ``K`` (3 x 3) and ``feats``."""
        if i not in self._views:
            from adapt.pairs.colmap import undistort
            from adapt.pairs.megadepth import resize_view
            from synth.dataset import read_image

            im = self.model.images[i]
            cam = self.model.camera(im)
            image = undistort(read_image(im.path), cam)
            if image.shape[:2] != (cam.height, cam.width):
                raise ColmapError(
                    f"{im.path} is {image.shape[1]}x{image.shape[0]} but camera "
                    f"{cam.camera_id} is {cam.width}x{cam.height}"
                )
            longer = (
                self.max_size if self.max_size and max(image.shape[:2]) > self.max_size else None
            )
            image, _, K = resize_view(image, np.zeros((1, 1), np.float32), cam.K, longer)
            self._views[i] = {"image": image, "K": K, "feats": self.features(image)}
        return self._views[i]


@dataclass(frozen=True)
class PhotoPairRecord:
    """One pair of posed photos, with the fields of a rendered pair's record that scoring
    reads (:func:`adapt.evaluation.evaluate.evaluate_pairs`): ``K(view)`` is the intrinsics of
    the photo as matched (undistorted, resized), ``T_1_0_matrix`` COLMAP's relative pose."""

    pair_id: str
    mesh_id: str
    baseline: tuple[float, float]
    angle_deg: float
    names: tuple[str, str]
    T_1_0_matrix: np.ndarray
    views: PhotoViews
    positions: tuple[int, int]

    @property
    def category(self) -> str:
        return self.mesh_id  # a photo model is one object, its own category

    def K(self, view: int) -> np.ndarray:
        return self.views[self.positions[view]]["K"]


class PhotoPairs:
    """Pairs of posed photos (COLMAP text models, one object each) as matcher inputs.

    The same item layout as :class:`adapt.pairs.rendered.MatchingPairs` (``keypoints0/1``,
    ``descriptors0/1``, ..., ``K0/1``, ``T_1_0``, ``index``), so evaluation, validation during
    fine-tuning and the operating-point rule run on photos unchanged. Photos have no depth:
    ``gt_matches0/1`` are all -2 (ignored), so match precision and recall are undefined and
    only pose accuracy is scored.

    Per object and subset, up to ``pairs`` pairs whose relative rotation lies in the subset's
    range are drawn (:func:`adapt.pairs.colmap.pick_pairs`, seeded by ``seed``, the object and the
    subset), so the same settings give the same pairs.

    Args:
        photos: a folder of COLMAP text models (:func:`adapt.pairs.colmap.find_models`).
        features: the frozen local features (and guidance) the matcher runs on.
        subsets: baseline specs (``easy``, ``hard``, ``"20,40"``), as ``eval.baselines``.
        pairs: pairs per object and subset: one number, or ``{subset name: number}``.
        max_size: photos whose longer side exceeds this are shrunk (px; None: as they are).
        seed: seed of the pair draw.
    """

    def __init__(
        self,
        photos: str | Path,
        features: Any,
        subsets: list[str],
        pairs: int | dict[str, int],
        max_size: int | None = 1024,
        seed: int = 0,
    ) -> None:
        from adapt.pairs.colmap import find_models, pick_pairs, read_model, relative_pose
        from synth.cameras import parse_baseline
        from synth.pipeline import pair_seed

        self.root = Path(photos)
        self.features = features
        self.found = find_models(photos)
        self.records: list[PhotoPairRecord] = []
        for obj, folder in self.found.items():
            colmap = read_model(folder)
            views = PhotoViews(colmap, features, max_size)
            for spec in subsets:
                rng_range = parse_baseline(spec)
                subset = subset_name(rng_range)
                n = pairs if isinstance(pairs, int) else int(pairs.get(subset, 0))
                if n < 1:
                    continue
                rng = np.random.default_rng(pair_seed(int(seed), obj, subset))
                for i, j, angle in pick_pairs(colmap, rng_range, n, rng):
                    names = (colmap.images[i].name, colmap.images[j].name)
                    self.records.append(
                        PhotoPairRecord(
                            pair_id=f"{obj}/{names[0]}+{names[1]}",
                            mesh_id=obj,
                            baseline=tuple(float(x) for x in rng_range),
                            angle_deg=float(angle),
                            names=names,
                            T_1_0_matrix=relative_pose(
                                colmap.images[i].T_world_cam, colmap.images[j].T_world_cam
                            ),
                            views=views,
                            positions=(i, j),
                        )
                    )

    def __len__(self) -> int:
        return len(self.records)

    @property
    def objects(self) -> list[str]:
        """The photo models (objects), in their order."""
        return list(self.found)

    def model_hashes(self) -> dict[str, str]:
        """Per object the sha256 of its ``cameras.txt`` + ``images.txt`` (for protocols)."""
        return {obj: _model_hash(folder) for obj, folder in self.found.items()}

    @staticmethod
    def hashes_of(photos: str | Path) -> dict[str, str]:
        """:meth:`model_hashes` of the models under ``photos``, without reading a photo."""
        from adapt.pairs.colmap import find_models

        return {obj: _model_hash(folder) for obj, folder in find_models(photos).items()}

    def view(self, index: int, view: int) -> dict[str, Any]:
        """``image`` (H x W x 3 uint8), ``K`` and ``feats`` of one photo of pair ``index``."""
        rec = self.records[index]
        return rec.views[rec.positions[view]]

    def image(self, index: int, view: int) -> np.ndarray:
        return self.view(index, view)["image"]

    def precompute(self, progress: bool = True, desc: str = "features (photos)") -> None:
        """Undistort, resize and extract every photo once (kept in memory)."""
        from tqdm.auto import tqdm

        for i in tqdm(range(len(self)), desc=desc, unit="pair", disable=not progress):
            self.view(i, 0), self.view(i, 1)

    def __getitem__(self, index: int) -> dict[str, Any]:
        from adapt.pairs.rendered import _view_tensors

        rec = self.records[index]
        item: dict[str, Any] = {}
        for v in (0, 1):
            photo = self.view(index, v)
            h, w = photo["image"].shape[:2]
            item.update(_view_tensors(photo["feats"], v, (w, h)))
            item[f"gt_matches{v}"] = torch.full((len(photo["feats"]["keypoints"]),), -2)
            item[f"K{v}"] = torch.from_numpy(photo["K"]).float()
        item["T_1_0"] = torch.from_numpy(rec.T_1_0_matrix).float()
        item["index"] = torch.tensor(index)
        return item


def _model_hash(folder: Path) -> str:
    """sha256 of a model's ``cameras.txt`` + ``images.txt`` (the photos' poses and intrinsics)."""
    digest = hashlib.sha256()
    for name in ("cameras.txt", "images.txt"):
        digest.update((Path(folder) / name).read_bytes())
    return digest.hexdigest()


def photo_set_spec(
    hashes: Mapping[str, str], subsets: list[str], pairs: int | Mapping[str, int], photos_conf: Any
) -> dict[str, Any]:
    """The pair-set part of a protocol (:mod:`adapt.core.protocol`) for posed photos: which photo
    models (by hash), the baselines, the pairs per object and how they were drawn."""
    return {
        "photos": dict(hashes),
        "baselines": list(subsets),
        "pairs_per_object": pairs if isinstance(pairs, int) else dict(pairs),
        "photos_conf": dict(photos_conf),
    }
