"""Camera effects on rendered views: what a photo has that a clean render does not.

A render is a perfect pinhole image: exact exposure, neutral white, no lens falloff, no blur, no
sensor noise, lossless. Photos of the same object differ in all of these, and a matcher trained
on clean renders only learns clean renders. :class:`CameraEffects` draws each effect per view,
in the order a camera applies them:

1. ``exposure`` (stops) and ``white_balance`` (per-channel gains), in linear light;
2. ``vignetting``: brightness falling off towards the corners (``cos^4``-like, quadratic in the
   distance from the centre), in linear light;
3. ``defocus`` (Gaussian blur, sigma in px) or ``motion_blur`` (a line kernel of ``length`` px at
   a random angle), on the encoded image;
4. ``noise``: Poisson-like shot noise (std grows with the square root of the level) plus
   Gaussian read noise, in 8-bit levels;
5. ``jpeg``: encoded and decoded at a random quality.

Each effect has its own ``prob`` (0: never, the default), so each is a recipe switch of its own
(``render.effects.defocus.prob=0.3``). None of them moves a pixel, so depth, masks and the
ground-truth correspondences of a pair stay exact. The effects draw from their own generator
(seeded by the pair's seed), so switching them on changes no camera, light or background.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from synth.config import Check, check_values, merge

#: sRGB is approximated by a power law for the effects that act on light, not on code values.
GAMMA = 2.2


class CameraEffects:
    """Photo-like degradations of a rendered ``H x W x 3`` uint8 view (see the module docstring).

    Example:
        >>> fx = CameraEffects({"noise": {"prob": 1.0}})
        >>> out = fx.apply(np.random.default_rng(0), image)   # same shape and dtype
    """

    default_conf = {
        "exposure": {"prob": 0.0, "stops": [-0.7, 0.7]},
        # red x (1 + u), blue x (1 - u), u uniform in [-gain, gain]; green kept
        "white_balance": {"prob": 0.0, "gain": 0.12},
        # light at the image corners is (1 - strength) of the centre's
        "vignetting": {"prob": 0.0, "strength": [0.1, 0.45]},
        "defocus": {"prob": 0.0, "sigma": [0.6, 1.8]},  # Gaussian sigma, px
        "motion_blur": {"prob": 0.0, "length": [3.0, 9.0]},  # kernel length, px
        # read noise std in 8-bit levels; shot noise std = shot x sqrt(level)
        "noise": {"prob": 0.0, "std": [1.0, 5.0], "shot": [0.0, 0.4]},
        "jpeg": {"prob": 0.0, "quality": [55, 95]},
    }
    conf_checks = {
        **{f"{k}.prob": Check("float", low=0, high=1) for k in default_conf},
        "exposure.stops": Check("range", low=-4, high=4),
        "white_balance.gain": Check("float", low=0, below=1),
        "vignetting.strength": Check("range", low=0, below=1),
        "defocus.sigma": Check("range", above=0, high=20),
        "motion_blur.length": Check("range", low=1, high=64),
        "noise.std": Check("range", low=0, high=64),
        "noise.shot": Check("range", low=0, high=4),
        "jpeg.quality": Check("range", of="int", low=1, high=100),
    }

    def __init__(self, conf: dict | None = None):
        self.conf = check_values(merge(self.default_conf, conf), self.conf_checks)

    @property
    def enabled(self) -> bool:
        """Whether any effect can be drawn (every ``prob`` 0: a view is returned unchanged)."""
        return any(float(v["prob"]) > 0 for v in self.conf.values())

    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """The effects one view gets: ``{name: parameters}``, only those drawn.

        Every effect consumes the same draws whether or not it is taken, so the parameters of
        one effect do not depend on the probabilities of the others.
        """
        c = self.conf
        taken: dict[str, Any] = {}
        for name in self.default_conf:
            take = rng.uniform() < float(c[name]["prob"])
            if name == "exposure":
                value: Any = float(rng.uniform(*c[name]["stops"]))
            elif name == "white_balance":
                value = float(rng.uniform(-1.0, 1.0) * float(c[name]["gain"]))
            elif name == "vignetting":
                value = float(rng.uniform(*c[name]["strength"]))
            elif name == "defocus":
                value = float(rng.uniform(*c[name]["sigma"]))
            elif name == "motion_blur":
                value = (float(rng.uniform(*c[name]["length"])), float(rng.uniform(0, 180)))
            elif name == "noise":
                value = (float(rng.uniform(*c[name]["std"])), float(rng.uniform(*c[name]["shot"])),
                         int(rng.integers(2**31)))  # fmt: skip
            else:
                lo, hi = (int(q) for q in c[name]["quality"])
                value = int(rng.integers(lo, hi + 1))
            if take:
                taken[name] = value
        return taken

    def apply(self, rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
        """``image`` (``H x W x 3`` uint8) with the effects drawn from ``rng``; the same array
        object when none is drawn."""
        if not self.enabled:
            return image
        return apply_effects(image, self.draw(rng))


def apply_effects(image: np.ndarray, effects: dict[str, Any]) -> np.ndarray:
    """``image`` (``H x W x 3`` uint8) with ``effects`` as :meth:`CameraEffects.draw` gives them.

    Returns:
        ``H x W x 3`` uint8 (``image`` itself when ``effects`` is empty).
    """
    import cv2

    if not effects:
        return image
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an H x W x 3 uint8 image, got {image.shape} {image.dtype}")
    out = image.astype(np.float32) / 255.0
    light_effects = {"exposure", "white_balance", "vignetting"} & set(effects)
    if light_effects:
        lin = np.power(out, GAMMA)
        if "exposure" in effects:
            lin *= 2.0 ** effects["exposure"]
        if "white_balance" in effects:
            u = effects["white_balance"]
            lin *= np.array([1.0 + u, 1.0, 1.0 - u], np.float32)
        if "vignetting" in effects:
            h, w = image.shape[:2]
            y, x = np.mgrid[0:h, 0:w].astype(np.float32)
            cx, cy = (w - 1) / 2, (h - 1) / 2
            r2 = ((x - cx) ** 2 + (y - cy) ** 2) / max(cx**2 + cy**2, 1e-9)
            lin *= (1.0 - effects["vignetting"] * r2)[..., None]
        out = np.power(np.clip(lin, 0.0, 1.0), 1.0 / GAMMA)
    out *= 255.0
    if "defocus" in effects:
        sigma = effects["defocus"]
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REFLECT)
    if "motion_blur" in effects:
        kernel = motion_kernel(*effects["motion_blur"])
        out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if "noise" in effects:
        std, shot, seed = effects["noise"]
        noise_rng = np.random.default_rng(seed)
        sigma = np.sqrt(std**2 + shot**2 * np.clip(out, 0.0, 255.0))
        out = out + sigma * noise_rng.standard_normal(out.shape, dtype=np.float32)
    out8 = np.clip(out + 0.5, 0.0, 255.0).astype(np.uint8)
    if "jpeg" in effects:
        ok, buf = cv2.imencode(".jpg", out8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, effects["jpeg"]])
        if not ok:
            raise RuntimeError("OpenCV could not encode a JPEG")
        out8 = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out8


def motion_kernel(length: float, angle_deg: float) -> np.ndarray:
    """A normalised line kernel of ``length`` px at ``angle_deg`` (0: horizontal), odd-sized:
    each pixel weighs the share of the line that falls into it (16 samples a pixel)."""
    size = int(math.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = (size - 1) / 2
    dx, dy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    steps = 16 * size
    for s in (np.arange(steps) + 0.5) / steps * length - length / 2:
        xi, yi = int(round(c + s * dx)), int(round(c + s * dy))
        if 0 <= xi < size and 0 <= yi < size:
            kernel[yi, xi] += 1.0
    return kernel / kernel.sum()
