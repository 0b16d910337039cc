"""Synthetic matcher inputs with ground truth, for the model tests and bench/matchers.py.

:func:`homography_pair` draws keypoints in image 0, maps them through a random homography into
image 1 (a fraction is "redetected" there with pixel noise, the rest of image 1 is clutter),
and gives matched keypoints shared random descriptors (and DINO-like guidance features) plus
noise. Ground truth is mutual nearest reprojection within ``gt_px`` pixels. :func:`collate` pads
pairs of different sizes into one batch with ``mask0/1``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _random_homography(rng: np.random.Generator, w: int, h: int, jitter: float) -> np.ndarray:
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    dst = src + rng.uniform(-jitter, jitter, size=(4, 2)) * np.array([w, h])
    a = []
    for (x, y), (u, v) in zip(src, dst):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.asarray(a))
    hom = vt[-1].reshape(3, 3)
    return hom / hom[2, 2]


def _warp(hom: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ hom.T
    return p[:, :2] / p[:, 2:]


def _mutual_nearest(a: np.ndarray, b: np.ndarray, th: float) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    nn0, nn1 = d.argmin(1), d.argmin(0)
    ok0 = (nn1[nn0] == np.arange(len(a))) & (d[np.arange(len(a)), nn0] < th)
    gt0 = np.where(ok0, nn0, -1)
    gt1 = np.full(len(b), -1)
    gt1[gt0[ok0]] = np.nonzero(ok0)[0]
    return gt0, gt1


def homography_pair(
    rng: np.random.Generator,
    n0: int = 128,
    n1: int | None = None,
    desc_dim: int = 128,
    dino_dim: int = 64,
    size: tuple[int, int] = (640, 480),
    match_ratio: float = 0.7,
    desc_noise: float = 0.3,
    dino_noise: float = 0.5,
    gt_px: float = 3.0,
) -> dict[str, Tensor]:
    """One synthetic pair (batch of 1) in the matcher input format plus ``gt_matches0/1``.

    Args:
        rng: the random generator (all randomness comes from it).
        n0, n1: keypoints in image 0 / 1 (``n1`` defaults to ``n0``).
        desc_dim, dino_dim: widths of the local descriptors and the guidance features.
        size: (W, H) of both images.
        match_ratio: fraction of the image-0 keypoints redetected in image 1.
        desc_noise, dino_noise: noise relative to the unit-norm shared vectors.
        gt_px: reprojection threshold of the ground truth.

    Returns:
        ``keypoints0/1`` 1 x N x 2, ``descriptors0/1`` 1 x N x D (unit norm), ``dino0/1``
        1 x N x C, ``keypoint_scores0/1``, ``image_size0/1`` 1 x 2, ``gt_matches0/1`` 1 x N,
        all float32 / long.
    """
    n1 = n0 if n1 is None else n1
    w, h = size
    hom = _random_homography(rng, w, h, 0.12)
    k0 = rng.uniform([0, 0], [w - 1, h - 1], size=(n0, 2))
    p1 = _warp(hom, k0)
    inside = (p1 >= 0).all(1) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1)
    cand = np.nonzero(inside & (rng.random(n0) < match_ratio))[0][:n1]
    k1 = rng.uniform([0, 0], [w - 1, h - 1], size=(n1, 2))
    src = np.full(n1, -1)
    k1[: len(cand)] = p1[cand] + rng.normal(0, 0.5, size=(len(cand), 2))
    src[: len(cand)] = cand
    perm = rng.permutation(n1)
    k1, src = k1[perm], src[perm]
    gt0, gt1 = _mutual_nearest(p1, k1, gt_px)

    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    def features(dim: int, noise: float) -> tuple[np.ndarray, np.ndarray]:
        base0 = unit(rng.normal(size=(n0, dim)))
        f1 = unit(rng.normal(size=(n1, dim)))
        has = src >= 0
        f1[has] = base0[src[has]]
        f0 = unit(base0 + noise * rng.normal(size=(n0, dim)) / np.sqrt(dim))
        f1 = unit(f1 + noise * rng.normal(size=(n1, dim)) / np.sqrt(dim))
        return f0, f1

    d0, d1 = features(desc_dim, desc_noise)
    g0, g1 = features(dino_dim, dino_noise)

    def t(x: np.ndarray, dtype: torch.dtype = torch.float32) -> Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype)[None]

    return {
        "keypoints0": t(k0),
        "keypoints1": t(k1),
        "descriptors0": t(d0),
        "descriptors1": t(d1),
        "dino0": t(g0),
        "dino1": t(g1),
        "keypoint_scores0": t(rng.uniform(0.2, 1.0, n0)),
        "keypoint_scores1": t(rng.uniform(0.2, 1.0, n1)),
        "image_size0": t([w, h]),
        "image_size1": t([w, h]),
        "gt_matches0": t(gt0, torch.long),
        "gt_matches1": t(gt1, torch.long),
    }


#: Per-keypoint entries (padded along dim 1) by image index, and their padding values.
_PAD = {"gt_matches": -1, "keypoint_scores": 0.0, "keypoints": 0.0, "descriptors": 0.0, "dino": 0.0}


def collate(pairs: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Stack batch-of-1 pairs, padding per-keypoint tensors to the largest count with ``mask0/1``.

    Padded keypoints get zeros (``gt_matches`` -1) and ``mask`` False.
    """
    out: dict[str, Tensor] = {}
    for i in "01":
        n = max(p[f"keypoints{i}"].shape[1] for p in pairs)
        masks = []
        for p in pairs:
            k = p[f"keypoints{i}"].shape[1]
            masks.append(torch.arange(n)[None] < k)
        out[f"mask{i}"] = torch.cat(masks)
        for base, fill in _PAD.items():
            key = f"{base}{i}"
            if key not in pairs[0]:
                continue
            rows = []
            for p in pairs:
                x = p[key]
                pad = x.new_full((1, n - x.shape[1], *x.shape[2:]), fill)
                rows.append(torch.cat([x, pad], 1))
            out[key] = torch.cat(rows)
        out[f"image_size{i}"] = torch.cat([p[f"image_size{i}"] for p in pairs])
    return out
