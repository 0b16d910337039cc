"""MegaDepth pairs in the LoFTR / glue-factory layout, as matcher inputs with GT from depth + pose.

Layout (the D2-Net preprocessing used by LoFTR and glue-factory)::

    ROOT/
        scene_info/<scene>.npz          one file per scene (name = scene id, e.g. 0015_0.1_0.3)
        <image_paths[i]>                e.g. Undistorted_SfM/0015/images/123.jpg
        <depth_paths[i]>                e.g. phoenix/S6/zl548/MegaDepth_v1/0015/dense0/depths/123.h5
        train_scenes.txt, valid_scenes.txt   (optional) one scene id per line

A scene npz holds ``image_paths`` and ``depth_paths`` (object arrays of paths relative to ROOT,
None for unused images), ``intrinsics`` (N x 3 x 3), ``poses`` (N x 4 x 4 **world-to-camera**,
``T_cam_world``, as LoFTR reads them: ``T_0to1 = poses[j] @ inv(poses[i])``) and the pairs:
``pair_infos`` (LoFTR: entries ``((i, j), overlap_score, central_matches)``) or
``overlap_matrix`` (glue-factory: N x N overlap). Pairs whose overlap lies in ``overlap`` are
kept, at most ``pairs_per_scene`` of them drawn by ``seed``. Depth files are HDF5 with a
``depth`` dataset (``pip install 'omniglue-adapt[megadepth]'`` for h5py) or ``.npy``; 0 = no
depth. Paths that do not exist as given are looked up in glue-factory's flat layout too
(``ROOT/images/<scene>/<name>``, ``ROOT/depths/<scene>/<name>.h5``).

Images are resized so that their longer side is ``resize`` (intrinsics scaled with them, depth
resampled at the new pixel centres by nearest neighbour); the labels come from
:class:`synth.gt.KeypointLabeler`, as for rendered pairs. MVS depth is noisier than rendered
depth, so the megadepth defaults loosen the occlusion tolerance (``labels.rel_tol``) and ignore
keypoints without depth rather than calling them unmatched (holes in MVS depth are not sky).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from synth.config import ConfigError, merge
from synth.gt import KeypointLabeler

MEGADEPTH_DEFAULTS: dict[str, Any] = {
    "root": None,  # the MegaDepth folder (or --megadepth)
    "scene_info_dir": "scene_info",  # relative to root
    "train_scenes": "train_scenes.txt",  # list of scene ids, a txt file (in root), or None: all
    "val_scenes": "valid_scenes.txt",  # same; a missing default file means no validation
    "overlap": [0.1, 0.7],  # keep pairs with overlap score in this range
    "pairs_per_scene": 200,  # at most, drawn by seed (0 or None: all)
    "val_pairs_per_scene": 20,
    "resize": 640,  # longer image side in pixels (None: original size)
    "depth_key": "depth",  # dataset name inside the h5 files
    "seed": 0,
}

#: Label settings for MVS depth (merged over :attr:`synth.gt.KeypointLabeler.default_conf`).
MEGADEPTH_LABELS: dict[str, Any] = {"rel_tol": 0.1, "background_unmatched": False}


class MegaDepthError(ValueError):
    """The MegaDepth folder does not have the expected layout."""


def read_depth_file(path: Path, key: str = "depth") -> np.ndarray:
    """A depth map (H x W float32, 0 = none) from an HDF5 (``key``) or .npy file."""
    if path.suffix == ".npy":
        return np.load(path).astype(np.float32)
    try:
        import h5py
    except ImportError as e:
        raise MegaDepthError(
            f"{path} is HDF5 and h5py is not installed: pip install 'omniglue-adapt[megadepth]'"
        ) from e
    with h5py.File(path, "r") as f:
        if key not in f:
            raise MegaDepthError(f"{path} has no dataset {key!r} (it has {list(f.keys())})")
        d = np.asarray(f[key], dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def resize_view(
    image: np.ndarray, depth: np.ndarray, K: np.ndarray, longer: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize an image to longer side ``longer``; the depth is resampled onto the new pixel grid
    (nearest neighbour, also when its own resolution differs) and ``K`` scaled to match.

    With pixel centres at integers, a pixel ``u`` of an image scaled by ``f`` sits at
    ``(u + 0.5) * f - 0.5``, so ``K' = diag(fx, fy, 1) K`` with ``c' = f (c + 0.5) - 0.5``.
    """
    h, w = image.shape[:2]
    if longer:
        f = float(longer) / max(h, w)
        nw, nh = max(1, int(round(w * f))), max(1, int(round(h * f)))
    else:
        nw, nh = w, h
    if (nw, nh) != (w, h):
        interp = cv2.INTER_AREA if nw < w else cv2.INTER_LINEAR
        image = cv2.resize(image, (nw, nh), interpolation=interp)
    fx, fy = nw / w, nh / h
    S = np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])
    K2 = S @ np.asarray(K, dtype=np.float64)
    dh, dw = depth.shape
    # new pixel centre -> position in the depth map (which may have its own size)
    xs = (np.arange(nw) + 0.5) * (dw / nw) - 0.5
    ys = (np.arange(nh) + 0.5) * (dh / nh) - 0.5
    xi = np.clip(np.rint(xs).astype(np.int64), 0, dw - 1)
    yi = np.clip(np.rint(ys).astype(np.int64), 0, dh - 1)
    return image, depth[yi[:, None], xi[None, :]].astype(np.float32), K2


def _stack(values, shape: tuple[int, int]) -> np.ndarray:
    """Object arrays with None for unused images -> float64 array (nan for those)."""
    return np.stack(
        [np.full(shape, np.nan) if v is None else np.asarray(v, dtype=np.float64) for v in values]
    )


class MegaDepthScene:
    """One scene_info npz: paths, intrinsics, poses and candidate pairs."""

    def __init__(self, root: Path, npz: Path) -> None:
        self.root, self.name = root, npz.stem
        try:
            z = np.load(npz, allow_pickle=True)
        except (OSError, ValueError) as e:
            raise MegaDepthError(f"cannot read scene info {npz}: {e}") from e
        missing = [k for k in ("image_paths", "depth_paths", "intrinsics", "poses") if k not in z]
        if missing:
            raise MegaDepthError(f"{npz} lacks {', '.join(missing)} (has {', '.join(z.files)})")
        self.image_paths = list(z["image_paths"])
        self.depth_paths = list(z["depth_paths"])
        self.intrinsics = _stack(z["intrinsics"], (3, 3))
        self.poses = _stack(z["poses"], (4, 4))
        self._pair_infos = z["pair_infos"] if "pair_infos" in z else None
        self._overlap = z["overlap_matrix"] if "overlap_matrix" in z else None
        if self._pair_infos is None and self._overlap is None:
            raise MegaDepthError(f"{npz} has neither pair_infos (LoFTR) nor overlap_matrix")

    def pairs(self, overlap: Sequence[float]) -> list[tuple[int, int, float]]:
        """``(i, j, overlap)`` of the pairs in the overlap range with both images present."""
        lo, hi = (float(v) for v in overlap)
        out = []
        if self._pair_infos is not None:
            for info in self._pair_infos:
                (i, j), score = info[0], float(info[1])
                out.append((int(i), int(j), score))
        else:
            ov = np.asarray(self._overlap, dtype=np.float64)
            ii, jj = np.nonzero(np.triu(ov, 1) > 0)
            out = [(int(i), int(j), float(ov[i, j])) for i, j in zip(ii, jj)]
        return [
            (i, j, s)
            for i, j, s in out
            if lo <= s <= hi
            and self.image_paths[i] is not None
            and self.image_paths[j] is not None
            and self.depth_paths[i] is not None
            and self.depth_paths[j] is not None
        ]

    def _resolve(self, rel: str, kind: str) -> Path:
        p = self.root / str(rel)
        if p.is_file():
            return p
        scene = self.name.split("_")[0]
        name = Path(str(rel)).name
        alt = self.root / kind / scene / name
        if kind == "depths" and not alt.is_file():
            alt = alt.with_suffix(".h5")
        if alt.is_file():
            return alt
        raise MegaDepthError(f"{kind[:-1]} file {p} not found (nor {alt})")

    def image_path(self, i: int) -> Path:
        return self._resolve(self.image_paths[i], "images")

    def depth_path(self, i: int) -> Path:
        return self._resolve(self.depth_paths[i], "depths")


def _read_list(root: Path, spec: Any, info_dir: Path, default_name: str) -> list[str] | None:
    """Scene ids of a list spec (None: not given, or the default file is absent)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        path = Path(spec) if Path(spec).is_absolute() else root / spec
        if not path.is_file():
            if spec == default_name:
                return None
            raise MegaDepthError(f"scene list {path} not found")
        names = [s.strip() for s in path.read_text().splitlines()]
        names = [s for s in names if s and not s.startswith("#")]
    else:
        names = [str(s) for s in spec]
    available = {p.stem for p in info_dir.glob("*.npz")}
    # LoFTR lists name scenes by id and overlap bin ("0015_0.1_0.3"); glue-factory by id ("0015")
    out: list[str] = []
    for n in names:
        n = n[:-4] if n.endswith(".npz") else n
        hits = [n] if n in available else sorted(a for a in available if a.split("_")[0] == n)
        if not hits:
            raise MegaDepthError(f"scene {n!r} has no scene info in {info_dir}")
        out += [h for h in hits if h not in out]
    return out


def scene_split(root: Path, conf: dict[str, Any]) -> dict[str, list[str]]:
    """``train`` and ``val`` scene names: the given lists; without a training list every other
    scene of ``scene_info_dir`` trains; without a validation list there is no validation."""
    info_dir = root / conf["scene_info_dir"]
    val = _read_list(root, conf["val_scenes"], info_dir, MEGADEPTH_DEFAULTS["val_scenes"]) or []
    train = _read_list(root, conf["train_scenes"], info_dir, MEGADEPTH_DEFAULTS["train_scenes"])
    if train is None:
        train = sorted(p.stem for p in info_dir.glob("*.npz") if p.stem not in set(val))
    clash = set(train) & set(val)
    if clash:
        raise MegaDepthError(f"validation scenes are also training scenes: {sorted(clash)}")
    return {"train": train, "val": val}


class MegaDepthPairs(Dataset):
    """MegaDepth pairs with the item keys of :class:`adapt.pairs.rendered.MatchingPairs`.

    Args:
        conf: :data:`MEGADEPTH_DEFAULTS` (``root`` required).
        features: :class:`adapt.pairs.rendered.FrozenFeatures`.
        split: ``train`` (``train_scenes``, ``pairs_per_scene``) or ``val`` (``val_scenes``,
            ``val_pairs_per_scene``).
        labeler: default ``KeypointLabeler(MEGADEPTH_LABELS)``.
    """

    def __init__(
        self,
        conf: dict[str, Any],
        features,
        split: str = "train",
        labeler: KeypointLabeler | None = None,
    ) -> None:
        self.conf = c = merge(MEGADEPTH_DEFAULTS, conf, where="data.megadepth.")
        if c["root"] is None:
            raise ConfigError("data.megadepth.root (or --megadepth ROOT) is required")
        self.root = Path(c["root"])
        info_dir = self.root / c["scene_info_dir"]
        if not info_dir.is_dir():
            raise MegaDepthError(f"{info_dir} is not a folder of scene_info npz files")
        if split not in ("train", "val"):
            raise ValueError(f"split must be train or val, got {split!r}")
        names = scene_split(self.root, c)[split]
        self.scenes = {n: MegaDepthScene(self.root, info_dir / f"{n}.npz") for n in names}
        per = c["pairs_per_scene"] if split == "train" else c["val_pairs_per_scene"]
        self.items: list[tuple[str, int, int, float]] = []
        for k, (name, scene) in enumerate(self.scenes.items()):
            pairs = scene.pairs(c["overlap"])
            if per and len(pairs) > int(per):
                rng = np.random.default_rng([13, int(c["seed"]), 0 if split == "train" else 1, k])
                pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), int(per), replace=False))]
            self.items += [(name, i, j, s) for i, j, s in pairs]
        self.features = features
        self.labeler = labeler or KeypointLabeler(MEGADEPTH_LABELS)
        self.split = split

    def __len__(self) -> int:
        return len(self.items)

    def view(self, index: int, v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Resized image, depth, K and the world-to-camera pose of view ``v`` of item ``index``."""
        name, i, j, _ = self.items[index]
        scene, k = self.scenes[name], (i, j)[v]
        img = cv2.imread(str(scene.image_path(k)), cv2.IMREAD_COLOR)
        if img is None:
            raise MegaDepthError(f"cannot read image {scene.image_path(k)}")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        depth = read_depth_file(scene.depth_path(k), self.conf["depth_key"])
        img, depth, K = resize_view(img, depth, scene.intrinsics[k], self.conf["resize"])
        return np.ascontiguousarray(img), depth, K, scene.poses[k]

    def precompute(self, progress: bool = True, desc: str = "features") -> None:
        from tqdm.auto import tqdm

        for n in tqdm(range(len(self)), desc=desc, unit="pair", disable=not progress):
            for v in (0, 1):
                self.features(self.view(n, v)[0])

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        from adapt.pairs.rendered import _scatter_labels, _view_tensors

        index = int(index)
        views = [self.view(index, v) for v in (0, 1)]
        item: dict[str, Tensor] = {}
        kpts, masks = [], []
        for v, (img, _, _, _) in enumerate(views):
            feats = self.features(img)
            item.update(_view_tensors(feats, v, (img.shape[1], img.shape[0])))
            kpts.append(feats["keypoints"].numpy().astype(np.float64))
            masks.append(feats["mask"].numpy().astype(bool))
        (_, d0, K0, P0), (_, d1, K1, P1) = views
        T_1_0 = P1 @ np.linalg.inv(P0)
        labels = self.labeler(kpts[0][masks[0]], kpts[1][masks[1]], d0, d1, K0, K1, T_1_0)
        item["gt_matches0"] = _scatter_labels(labels.matches0, masks[0], masks[1])
        item["gt_matches1"] = _scatter_labels(labels.matches1, masks[1], masks[0])
        item["K0"] = torch.from_numpy(K0).float()
        item["K1"] = torch.from_numpy(K1).float()
        item["T_1_0"] = torch.from_numpy(T_1_0).float()
        item["index"] = torch.tensor(index)
        return item
