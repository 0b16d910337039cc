"""Noise photos for tests: a coarse colour grid under fine noise, so that detectors find
repeatable keypoints everywhere (a stand-in for real photos)."""

from __future__ import annotations

import cv2
import numpy as np


def noise_photo(h: int, w: int, seed: int) -> np.ndarray:
    """An ``h x w x 3`` uint8 RGB image, deterministic by ``seed``."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), (w, h))
    img = cv2.addWeighted(img, 0.6, rng.integers(0, 256, (h, w, 3), dtype=np.uint8), 0.4, 0)
    return np.ascontiguousarray(img)
