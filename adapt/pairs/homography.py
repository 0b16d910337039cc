"""Synthetic homography pairs over any folder of images (the SH100 / SH200 pretraining data).

Each pair is a pure function of ``(seed, split, image name, k)``: item ``index`` of a split is
pair ``k = index % pairs_per_image`` of image ``index // pairs_per_image`` (so more or fewer pairs
per image, or another image list, keep the pairs that both have) and draws, with its own
``numpy.random.Generator``:

1. a scale: the source image is resized so that one output pixel is one resized pixel, the
   crop spanning a fraction ``scale`` of the largest extent that fits with the margin below;
2. view 0: an axis-aligned ``size = [W, H]`` crop whose corners lie at least ``P`` pixels inside
   the resized image, where ``P = max_perturb * W / reference_width`` (``reference_width`` null:
   ``P = max_perturb``), so that SH100 means corner offsets of up to 100 px at 640 px width and
   the same relative distortion at any crop size;
3. view 1: the quadrilateral whose corners are view 0's corners each moved by up to ``P`` in x
   and y (redrawn until convex), rectified to ``W x H``; the views are swapped with probability
   1/2 (``swap``), so either view may be the distorted one;
4. photometric augmentation of each view on its own: blur, contrast, brightness, noise.

The ground-truth homography ``H_0to1`` maps view-0 pixels to view-1 pixels (pixel centres at
integer coordinates, docs/architecture.md). Images are sampled with an exact float64 bilinear
interpolation of the resized source (no fixed-point warp), so ``H_0to1`` describes the pixels
to far below a pixel. Labels follow :func:`synth.gt.label_from_warps` (the 3 / 5 px rules of
synth.gt).

Image sources: a folder (every png/jpg/jpeg/bmp/tif/tiff/webp below it, sorted by relative
path), or ``skimage`` for the photos bundled with scikit-image (offline, the same for every
user; see :data:`SKIMAGE_PHOTOS`).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from synth.config import ConfigError, merge
from synth.gt import MatchLabels, check_label_thresholds, in_frame_status, label_from_warps
from synth.photos import DEBIAN_PHOTO_PACKAGES, DEBIAN_ROOT, PhotoCorpusError, debian_photos

#: Corner perturbation (pixels at ``reference_width`` 640) of the paper's synthetic datasets.
PRESETS: dict[str, float] = {"sh100": 100.0, "sh200": 200.0}

#: The photos that scikit-image ships inside its wheel (``skimage.data``, no download): natural
#: images and textures; the synthetic, binary and tiny ones are left out (``cat`` is
#: ``chelsea``). ``stereo_motorcycle`` gives its left view.
SKIMAGE_PHOTOS: tuple[str, ...] = (
    "astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass",
    "gravel", "hubble_deep_field", "immunohistochemistry", "moon", "page", "retina", "rocket",
    "stereo_motorcycle", "text",
)  # fmt: skip

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

#: Seed domain tags of the splits (pairs of different splits never share a generator).
SPLIT_TAGS = {"train": 0, "val": 1, "test": 2}

HOMOGRAPHY_DEFAULTS: dict[str, Any] = {
    "preset": "sh100",  # sh100 | sh200 | custom (then max_perturb is required)
    "max_perturb": None,  # corner offset bound in px at reference_width; None: from preset
    "reference_width": 640,  # None: max_perturb is in output pixels
    "size": [320, 240],  # output W, H of both views
    "scale": [0.5, 1.0],  # crop extent, fraction of the largest crop that fits
    "swap": True,  # swap the views with probability 1/2
    "photometric": {
        "enabled": True,
        "brightness": 0.15,  # add U(-b, b) * 255
        "contrast": 0.3,  # scale around the mean by U(1 - c, 1 + c)
        "noise": 6.0,  # gaussian noise, sigma U(0, noise) grey levels
        "blur": 1.5,  # gaussian blur, sigma U(0.3, blur) px ...
        "blur_prob": 0.3,  # ... with this probability
    },
}


class ImageSourceError(ValueError):
    """No usable image in the given source."""


# ----------------------------------------------------------------------------- image sources
def _as_rgb_uint8(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        f = img.astype(np.float64)
        lo, hi = float(np.nanmin(f)), float(np.nanmax(f))
        img = np.uint8(np.clip((f - lo) / max(hi - lo, 1e-12) * 255.0 + 0.5, 0, 255))
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    elif img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


class ImageSource:
    """Named RGB uint8 images from a folder, Debian's photo corpus or scikit-image's photos.

    Args:
        source: a folder, ``"debian"`` (:data:`synth.photos.DEBIAN_PHOTOS`, installed by
            ``make pretrain-data``) or ``"skimage"``.
        memory: how many decoded images to keep in memory (LRU).
        max_side: images whose longer side exceeds this many pixels are downscaled (area
            interpolation) on load: wallpapers of 5120 x 2880 would hold 44 MB each in memory,
            and the pairs are views of a few hundred pixels anyway.
    """

    def __init__(self, source: str | Path, memory: int = 64, max_side: int = 1600) -> None:
        self.source = str(source)
        self.memory = int(memory)
        self.max_side = int(max_side)
        self._lru: OrderedDict[str, np.ndarray] = OrderedDict()
        if self.source == "skimage":
            self.kind = "skimage"
            self.root: Path | None = None
            self.names = list(SKIMAGE_PHOTOS)
            try:
                import skimage.data  # noqa: F401
            except ImportError as e:
                raise ImageSourceError(
                    "--images skimage needs scikit-image: pip install 'omniglue-adapt[pretrain]'"
                ) from e
        elif self.source == "debian":
            try:
                photos = debian_photos(strict=True)
            except PhotoCorpusError as e:
                raise ImageSourceError(str(e)) from e
            self.kind, self.root = "debian", DEBIAN_ROOT
            self.names = [p.relative_to(DEBIAN_ROOT).as_posix() for p in photos]
        else:
            root = Path(source)
            if not root.is_dir():
                raise ImageSourceError(f"--images {root} is not a folder (or 'debian', 'skimage')")
            self.kind, self.root = "folder", root
            self.names = sorted(
                p.relative_to(root).as_posix()
                for p in root.rglob("*")
                if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
            )
            if not self.names:
                raise ImageSourceError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) under {root}")

    def __len__(self) -> int:
        return len(self.names)

    def describe(self) -> dict[str, Any]:
        """For cards: where the images come from."""
        if self.kind == "skimage":
            import skimage

            return {"kind": "skimage", "version": skimage.__version__}
        if self.kind == "debian":
            return {
                "kind": "debian",
                "packages": list(DEBIAN_PHOTO_PACKAGES),
                "max_side": self.max_side,
            }
        return {"kind": "folder", "path": str(self.root), "max_side": self.max_side}

    def load(self, name: str) -> np.ndarray:
        """The ``H x W x 3`` uint8 RGB image called ``name``."""
        if name in self._lru:
            self._lru.move_to_end(name)
            return self._lru[name]
        if self.kind == "skimage":
            import skimage.data

            img = getattr(skimage.data, name)()
            if isinstance(img, tuple):  # stereo_motorcycle: (left, right, disparity)
                img = img[0]
        else:
            assert self.root is not None
            path = self.root / name
            data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if data is None:
                raise ImageSourceError(f"cannot read image {path}")
            if data.ndim == 3:
                code = cv2.COLOR_BGRA2RGBA if data.shape[2] == 4 else cv2.COLOR_BGR2RGB
                data = cv2.cvtColor(data, code)
            img = data
            scale = self.max_side / max(img.shape[:2])
            if scale < 1:
                size = (round(img.shape[1] * scale), round(img.shape[0] * scale))
                img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        img = _as_rgb_uint8(img)
        if self.memory > 0:
            self._lru[name] = img
            while len(self._lru) > self.memory:
                self._lru.popitem(last=False)
        return img


def split_names(names: Sequence[str], val: float, test: float, seed: int) -> dict[str, list[str]]:
    """Disjoint ``train`` / ``val`` / ``test`` image lists, deterministic by ``seed``.

    ``val`` and ``test`` are counts (>= 1) or fractions (< 1) of the images; the rest trains.
    """
    n = len(names)

    def count(x: float) -> int:
        x = float(x)
        return int(round(x * n)) if 0 < x < 1 else int(x)

    n_val, n_test = count(val), count(test)
    if n_val < 0 or n_test < 0 or n_val + n_test >= n:
        raise ConfigError(
            f"val_images={val} and test_images={test} leave no training image out of {n}"
        )
    order = np.random.default_rng([7, int(seed)]).permutation(n)
    shuffled = [names[i] for i in order]
    return {
        "val": sorted(shuffled[:n_val]),
        "test": sorted(shuffled[n_val : n_val + n_test]),
        "train": sorted(shuffled[n_val + n_test :]),
    }


# ----------------------------------------------------------------------------- geometry
def homography_from_points(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography (``H[2, 2] = 1``) mapping 4 points ``src`` onto ``dst`` (float64)."""
    src = np.asarray(src, dtype=np.float64).reshape(4, 2)
    dst = np.asarray(dst, dtype=np.float64).reshape(4, 2)
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for k, ((x, y), (u, v)) in enumerate(zip(src, dst)):
        a[2 * k] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        a[2 * k + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * k], b[2 * k + 1] = u, v
    h = np.linalg.solve(a, b)
    return np.append(h, 1.0).reshape(3, 3)


def warp_points_h(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(N, 2) points mapped by ``H`` (float64); nan where the point maps to or beyond infinity
    (homogeneous w <= 0: the other side of the vanishing line)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    q = p @ np.asarray(H, dtype=np.float64)[:, :2].T + np.asarray(H, dtype=np.float64)[:, 2]
    out = np.full((len(p), 2), np.nan)
    ok = q[:, 2] > 1e-12
    out[ok] = q[ok, :2] / q[ok, 2:3]
    return out


def sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``image`` (H x W x C) at float positions ``x``, ``y`` (same shape S): S x C.

    Exact bilinear interpolation between pixel centres (at integer coordinates): positions are
    used in float64, only the interpolated values are float32 (float64 for a float64 image); 0
    outside ``[0, W-1] x [0, H-1]``.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    h, w, ch = img.shape
    dtype = np.float64 if img.dtype == np.float64 else np.float32
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    shape = x.shape
    x, y = x.ravel(), y.ravel()
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xs, ys = np.where(inside, x, 0.0), np.where(inside, y, 0.0)
    # pad by one column and row so the cell's far corners always exist (weight 0 at the border)
    flat = np.pad(img, ((0, 1), (0, 1), (0, 0))).reshape(-1, ch).astype(dtype, copy=False)
    x0 = np.floor(xs).astype(np.int64)
    y0 = np.floor(ys).astype(np.int64)
    ax = (xs - x0).astype(dtype)[:, None]
    ay = (ys - y0).astype(dtype)[:, None]
    i00 = y0 * (w + 1) + x0
    top = flat[i00] * (1 - ax) + flat[i00 + 1] * ax
    bottom = flat[i00 + w + 1] * (1 - ax) + flat[i00 + w + 2] * ax
    out = top * (1 - ay) + bottom * ay
    out[~inside] = 0
    return out.reshape(*shape, ch)


def warp_image(source: np.ndarray, M: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The ``size = (W, H)`` image whose pixel ``p`` shows ``source`` at ``M p`` (bilinear,
    float64 coordinates, 0 outside); returns the source's dtype (uint8 rounded)."""
    w, h = int(size[0]), int(size[1])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    q = warp_points_h(np.stack([u.ravel(), v.ravel()], 1), M)
    out = sample_bilinear(source, q[:, 0].reshape(h, w), q[:, 1].reshape(h, w))
    if np.asarray(source).ndim == 2:
        out = out[..., 0]
    if np.asarray(source).dtype == np.uint8:
        return np.uint8(np.clip(out + 0.5, 0, 255))
    return out.astype(np.asarray(source).dtype)


def _convex(quad: np.ndarray) -> bool:
    """Strictly convex, counter-clockwise in image coordinates (the rectangle's orientation)."""
    cross = []
    for k in range(4):
        a, b, c = quad[k], quad[(k + 1) % 4], quad[(k + 2) % 4]
        cross.append((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))
    return all(c > 1e-6 for c in cross)


def perturb_px(conf: dict[str, Any]) -> float:
    """The corner offset bound ``P`` in output pixels."""
    preset, p = conf["preset"], conf["max_perturb"]
    if p is None:
        if preset not in PRESETS:
            raise ConfigError(
                f"homography.preset {preset!r} unknown ({', '.join(PRESETS)}); or set "
                "homography.max_perturb"
            )
        p = PRESETS[preset]
    p = float(p)
    if p < 0:
        raise ConfigError(f"homography.max_perturb must be >= 0, got {p}")
    ref = conf["reference_width"]
    return p * float(conf["size"][0]) / float(ref) if ref else p


def check_homography_conf(conf: dict[str, Any]) -> dict[str, Any]:
    conf = merge(HOMOGRAPHY_DEFAULTS, conf, where="data.homography.")
    w, h = (int(v) for v in conf["size"])
    if w < 16 or h < 16:
        raise ConfigError(f"homography.size must be at least 16 x 16, got {conf['size']}")
    lo, hi = (float(v) for v in conf["scale"])
    if not 0 < lo <= hi <= 1:
        raise ConfigError(f"homography.scale must satisfy 0 < lo <= hi <= 1, got {conf['scale']}")
    p = perturb_px(conf)
    if 2 * p >= min(w, h) * 0.95:
        raise ConfigError(
            f"corner perturbation {p:.1f} px is too large for {w} x {h} views (the quadrilateral "
            "could fold); lower max_perturb or raise size"
        )
    return conf


def photometric(image: np.ndarray, rng: np.random.Generator, conf: dict[str, Any]) -> np.ndarray:
    """Blur, contrast, brightness and noise, drawn from ``rng`` (uint8 in and out)."""
    if not conf["enabled"]:
        return image
    img = image.astype(np.float32)
    blur = rng.random() < float(conf["blur_prob"])
    sigma = rng.uniform(0.3, max(float(conf["blur"]), 0.3))
    if blur and float(conf["blur"]) > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma)
    c, b = float(conf["contrast"]), float(conf["brightness"])
    gain = rng.uniform(1 - c, 1 + c)
    shift = rng.uniform(-b, b) * 255.0
    mean = img.mean()
    img = (img - mean) * gain + mean + shift
    noise = rng.uniform(0, float(conf["noise"]))
    if noise > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * noise
    return np.uint8(np.clip(img + 0.5, 0, 255))


def sample_pair(
    image: np.ndarray, rng: np.random.Generator, conf: dict[str, Any]
) -> dict[str, Any]:
    """One homography pair of ``image`` (``conf``: :data:`HOMOGRAPHY_DEFAULTS`, checked).

    Returns ``image0``, ``image1`` (H x W x 3 uint8), ``H_0to1`` (3x3 float64), and for tests
    and debugging ``source`` (the resized image both views were cut from) and ``M0``, ``M1``
    (view pixel -> source pixel) before photometric augmentation (``raw0``, ``raw1``).
    """
    w, h = (int(v) for v in conf["size"])
    P = perturb_px(conf)
    hs, ws = image.shape[:2]
    fit = min(ws / (w + 2 * P), hs / (h + 2 * P))  # source px per output px, at most
    s = fit * rng.uniform(*(float(v) for v in conf["scale"]))
    wr, hr = max(1, int(round(ws / s))), max(1, int(round(hs / s)))
    interp = cv2.INTER_AREA if wr < ws else cv2.INTER_LINEAR
    source = cv2.resize(image, (wr, hr), interpolation=interp)

    def corner(extent: int, size: int) -> int:
        lo, hi = int(np.ceil(P)), int(np.floor(extent - size - P))
        if hi < lo:  # rounding: centre it; the quad may leave the image by a pixel
            return max(0, (extent - size) // 2)
        return int(rng.integers(lo, hi + 1))

    x0, y0 = corner(wr, w), corner(hr, h)
    rect = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    M0 = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
    quad = rect + [x0, y0]
    for _ in range(100):
        cand = quad + rng.uniform(-P, P, size=(4, 2))
        if _convex(cand):
            quad = cand
            break
    else:  # pragma: no cover - practically unreachable with the bound checked above
        quad = quad + rng.uniform(-P / 4, P / 4, size=(4, 2))
    M1 = homography_from_points(rect, quad)
    raw0 = np.ascontiguousarray(source[y0 : y0 + h, x0 : x0 + w])
    raw1 = warp_image(source, M1, (w, h))
    if raw0.shape[:2] != (h, w):  # source smaller than a view (rounding): sample it too
        raw0 = warp_image(source, M0, (w, h))
    H = np.linalg.inv(M1) @ M0
    if conf["swap"] and rng.random() < 0.5:
        raw0, raw1, M0, M1, H = raw1, raw0, M1, M0, np.linalg.inv(H)
    H = H / H[2, 2]
    pconf = conf["photometric"]
    image0 = photometric(raw0, rng, pconf)
    image1 = photometric(raw1, rng, pconf)
    return {
        "image0": image0,
        "image1": image1,
        "H_0to1": H,
        "source": source,
        "M0": M0,
        "M1": M1,
        "raw0": raw0,
        "raw1": raw1,
    }


def pair_rng(seed: int, split: str, name: str, k: int) -> np.random.Generator:
    """The generator of pair ``k`` of image ``name`` in ``split``: a pure function of its
    arguments (the name enters through its sha256, not Python's salted ``hash``)."""
    digest = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")
    return np.random.default_rng(
        [11, int(seed) & 0xFFFFFFFFFFFFFFFF, SPLIT_TAGS[split], digest, int(k)]
    )


# ----------------------------------------------------------------------------- labels
class HomographyLabeler:
    """Labels keypoints of a homography pair with the rules of :func:`synth.gt.label_from_warps`.

    A keypoint is VISIBLE in the other view when its warp lands inside it (else OUT_OF_FRAME,
    hence unmatched); positives are mutual nearest neighbours within ``pos_th`` of the symmetric
    reprojection error, a visible keypoint farther than ``neg_th`` from every keypoint is
    unmatched, the rest is ignored.
    """

    default_conf = {"pos_th": 3.0, "neg_th": 5.0}

    def __init__(self, conf: dict | None = None) -> None:
        self.conf = merge(self.default_conf, conf)
        check_label_thresholds(self.conf)

    def __call__(
        self,
        kpts0: np.ndarray,
        kpts1: np.ndarray,
        H_0to1: np.ndarray,
        size0: tuple[int, int],
        size1: tuple[int, int],
    ) -> MatchLabels:
        """Label (N, 2) ``kpts0`` and (M, 2) ``kpts1``; ``size0/1`` are (W, H)."""
        H = np.asarray(H_0to1, dtype=np.float64)
        w01 = warp_points_h(kpts0, H)
        w10 = warp_points_h(kpts1, np.linalg.inv(H))
        st0 = in_frame_status(w01, *size1)
        st1 = in_frame_status(w10, *size0)
        c = self.conf
        return label_from_warps(
            kpts0, kpts1, w01, st0, w10, st1, float(c["pos_th"]), float(c["neg_th"])
        )


# ----------------------------------------------------------------------------- dataset
class HomographyPairs(Dataset):
    """Homography pairs of a list of images as matcher inputs with GT labels.

    Items have the keys of :class:`adapt.pairs.rendered.MatchingPairs` (``keypoints0/1``,
    ``descriptors0/1``, ``keypoint_scores0/1``, ``mask0/1``, ``image_size0/1``, ``dino0/1``
    when guidance is on, ``gt_matches0/1``, ``index``) with ``H_0to1`` (3x3) instead of the
    camera keys. Item ``i`` is pair ``i % pairs_per_image`` of image ``i // pairs_per_image``,
    a pure function of ``(seed, split, i)``; features come from the (cached)
    :class:`adapt.pairs.rendered.FrozenFeatures`, so after :meth:`precompute` an item only
    regenerates its two images (to find their cache entries) and labels the keypoints.
    """

    def __init__(
        self,
        source: ImageSource,
        names: Sequence[str],
        pairs_per_image: int,
        conf: dict[str, Any],
        features,
        labeler: HomographyLabeler | None = None,
        seed: int = 0,
        split: str = "train",
        memory_items: int = 0,
    ) -> None:
        if split not in SPLIT_TAGS:
            raise ValueError(f"split must be one of {', '.join(SPLIT_TAGS)}, got {split!r}")
        self.source, self.names = source, list(names)
        self.ppi = int(pairs_per_image)
        self.conf = check_homography_conf(conf)
        self.features = features
        self.labeler = labeler or HomographyLabeler()
        self.seed, self.split = int(seed), split
        self.memory_items = int(memory_items)
        self._memo: OrderedDict[int, dict[str, Tensor]] = OrderedDict()

    def __len__(self) -> int:
        return len(self.names) * self.ppi if self.ppi > 0 else 0

    def image_name(self, index: int) -> str:
        return self.names[index // self.ppi]

    def pair(self, index: int) -> dict[str, Any]:
        """The raw pair (images and homography) of item ``index``; see :func:`sample_pair`."""
        if not 0 <= index < len(self):
            raise IndexError(f"pair {index} out of range (0..{len(self) - 1})")
        name = self.image_name(index)
        rng = pair_rng(self.seed, self.split, name, index % self.ppi)
        return sample_pair(self.source.load(name), rng, self.conf)

    def precompute(self, progress: bool = True, desc: str = "features") -> None:
        """Run the frozen features on every pair once (cache hits are cheap)."""
        from tqdm.auto import tqdm

        for i in tqdm(range(len(self)), desc=desc, unit="pair", disable=not progress):
            p = self.pair(i)
            self.features(p["image0"])
            self.features(p["image1"])

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        index = int(index)
        hit = self._memo.get(index)
        if hit is not None:
            self._memo.move_to_end(index)
            return dict(hit)
        item = self._make_item(index)
        if self.memory_items > 0:
            self._memo[index] = item
            while len(self._memo) > self.memory_items:
                self._memo.popitem(last=False)
        return dict(item)

    def _make_item(self, index: int) -> dict[str, Tensor]:
        from adapt.pairs.rendered import _scatter_labels, _view_tensors

        p = self.pair(index)
        w, h = (int(v) for v in self.conf["size"])
        item: dict[str, Tensor] = {}
        kpts, masks = [], []
        for v in (0, 1):
            feats = self.features(p[f"image{v}"])
            item.update(_view_tensors(feats, v, (w, h)))
            kpts.append(feats["keypoints"].numpy().astype(np.float64))
            masks.append(feats["mask"].numpy().astype(bool))
        labels = self.labeler(kpts[0][masks[0]], kpts[1][masks[1]], p["H_0to1"], (w, h), (w, h))
        item["gt_matches0"] = _scatter_labels(labels.matches0, masks[0], masks[1])
        item["gt_matches1"] = _scatter_labels(labels.matches1, masks[1], masks[0])
        item["H_0to1"] = torch.from_numpy(p["H_0to1"]).float()
        item["index"] = torch.tensor(int(index))
        return item
