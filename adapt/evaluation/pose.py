"""Relative pose from matches: essential matrix with a robust estimator, then cheirality.

Conventions (docs/architecture.md): OpenCV camera axes; the estimated ``(R, t)`` maps camera-0
points into camera 1, ``X1 = R @ X0 + t`` (the same as ``T_1_0`` of the pair format), ``t`` is a
unit vector (scale is unobservable). Keypoints are ``N x 2`` pixel coordinates ``(x, y)`` with the
top-left pixel centre at ``(0, 0)``; ``K0``, ``K1`` are the 3 x 3 intrinsics of the two views.

Two backends:

- ``opencv``: ``cv2.findEssentialMat`` (the two cameras may differ). The default method is USAC
  MAGSAC++ driven by an explicit ``cv2.UsacParams`` whose ``randomGeneratorState`` is
  ``conf["seed"]``, so identical inputs give bit-identical results; USAC gets pixel coordinates,
  both ``K`` and the threshold in pixels (it normalises internally; OpenCV's MAGSAC++ degrades
  badly when fed pre-normalised coordinates: measured AUC@5 65 vs 89 % at a 2 px threshold on
  synthetic pairs with 1 px noise and 40 % outliers).
  ``opencv_method="RANSAC"`` selects classic 5-point RANSAC (glue-factory's opencv estimator)
  on ``K^-1``-normalised points with the threshold divided by the mean focal length
  ``(fx0 + fy0 + fx1 + fy1) / 4``; OpenCV seeds it internally with a constant, so it is
  deterministic and ``seed`` has no effect there. Every essential matrix returned is then
  decomposed by ``cv2.recoverPose`` on normalised points; the ``(R, t)`` with the most
  cheirality-passing inliers wins. OpenCV's USAC has a precision floor (it appears to work in
  float32 internally): on exact, noise-free matches its poses are accurate to ~3e-3 deg
  (classic RANSAC: ~1e-7 deg); irrelevant at the 5-20 deg thresholds of the GSO table.
- ``poselib``: ``poselib.estimate_relative_pose`` (LO-RANSAC + non-linear refinement) with
  ``max_epipolar_error = ransac_th_px`` and ``seed``; used only when poselib is importable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from synth.config import merge

__all__ = ["PoseEstimator", "PoseResult", "poselib_available"]

#: opencv_method name -> (score method, local optimisation) of the cv2.UsacParams we build. With
#: the uniform sampler and seed 0 they reproduce OpenCV's own USAC_MAGSAC / USAC_DEFAULT presets
#: bit for bit (checked on OpenCV 5.1); the explicit params only add a settable seed.
#: USAC_ACCURATE (graph-cut LO) is left out: built through UsacParams it segfaults in OpenCV 5.1.
_USAC = {
    "USAC_MAGSAC": ("SCORE_METHOD_MAGSAC", "LOCAL_OPTIM_SIGMA"),
    "USAC_DEFAULT": ("SCORE_METHOD_MSAC", "LOCAL_OPTIM_INNER_AND_ITER_LO"),
}
_OPENCV_METHODS = (*_USAC, "RANSAC")


def poselib_available() -> bool:
    """True when ``import poselib`` works in this environment."""
    try:
        import poselib  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class PoseResult:
    """A relative pose estimate.

    Attributes:
        R: 3 x 3 float64 rotation, camera 0 -> camera 1.
        t: (3,) float64 unit translation direction, camera 0 -> camera 1.
        inliers: (N,) bool over the input matches: the robust-estimator inliers that also pass the
            cheirality check of the chosen decomposition (opencv), or poselib's inliers.
        n_inliers: ``inliers.sum()``.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    n_inliers: int


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{name} must be a finite 3 x 3 intrinsics matrix, got shape {K.shape}")
    return K


def _normalise(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) -> normalised image coordinates (N, 2) via ``K^-1``."""
    h = np.concatenate([kpts, np.ones((len(kpts), 1))], axis=1)
    n = h @ np.linalg.inv(K).T
    return np.ascontiguousarray(n[:, :2] / n[:, 2:])


class PoseEstimator:
    """Relative pose ``(R, t)`` of two calibrated views from 2D-2D matches.

    Config (``default_conf``, merged with ``synth.config.merge``):
        backend: ``"opencv"`` (default), ``"poselib"`` or ``"auto"`` (poselib if importable,
            else opencv). The default is explicit so that a number does not depend on what
            happens to be installed; the backend that ran is part of the evaluation protocol.
        ransac_th_px: inlier threshold on the epipolar (Sampson) error, in pixels.
        confidence: RANSAC success probability.
        max_iters: maximum RANSAC iterations.
        seed: RANSAC random seed (USAC and poselib).
        min_matches: fewer finite matches than this (and never fewer than 5, the minimal
            sample) -> ``None`` without trying.
        opencv_method: ``"USAC_MAGSAC"`` (default), ``"USAC_DEFAULT"`` or ``"RANSAC"`` (classic
            5-point RANSAC, as glue-factory's opencv estimator).

    ``backend_name`` names what actually runs, for reports, e.g.
    ``"opencv-5.1.0 USAC_MAGSAC"`` or ``"poselib-2.0.5"``.
    """

    default_conf: dict[str, Any] = {
        "backend": "opencv",
        "ransac_th_px": 1.0,
        "confidence": 0.99999,
        "max_iters": 10000,
        "seed": 0,
        "min_matches": 5,
        "opencv_method": "USAC_MAGSAC",
    }

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        self.conf = merge(self.default_conf, conf)
        backend = self.conf["backend"]
        if backend == "auto":
            backend = "poselib" if poselib_available() else "opencv"
        if backend == "poselib":
            if not poselib_available():
                raise ImportError("backend 'poselib' requested but poselib is not importable")
            import poselib

            self.backend_name = f"poselib-{getattr(poselib, '__version__', 'unknown')}"
        elif backend == "opencv":
            method = self.conf["opencv_method"]
            if method not in _OPENCV_METHODS:
                raise ValueError(
                    f"unknown opencv_method {method!r}; valid: {', '.join(_OPENCV_METHODS)}"
                )
            self.backend_name = f"opencv-{cv2.__version__} {method}"
        else:
            raise ValueError(f"unknown backend {backend!r}; valid: auto, opencv, poselib")
        self.backend = backend
        if float(self.conf["ransac_th_px"]) <= 0:
            raise ValueError("ransac_th_px must be > 0")

    # ------------------------------------------------------------------------------------------
    def estimate(
        self, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray
    ) -> PoseResult | None:
        """Estimate the relative pose from matched keypoints.

        Args:
            kpts0: (N, 2) pixel coordinates in view 0.
            kpts1: (N, 2) pixel coordinates in view 1; row i matches ``kpts0[i]``.
            K0, K1: 3 x 3 intrinsics of views 0 and 1.

        Returns:
            ``PoseResult`` (``inliers`` is over all N input rows), or ``None`` on failure: fewer
            than ``min_matches`` finite matches, no model found, or no decomposition with a
            point in front of both cameras. Callers count ``None`` as a failed pair.

        Raises:
            ValueError: on malformed inputs (shapes), which are bugs rather than failures.
        """
        kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
        kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
        if kpts0.shape != kpts1.shape:
            raise ValueError(f"kpts0 {kpts0.shape} and kpts1 {kpts1.shape} differ in shape")
        K0 = _check_K(K0, "K0")
        K1 = _check_K(K1, "K1")
        n = len(kpts0)
        finite = np.all(np.isfinite(kpts0), axis=1) & np.all(np.isfinite(kpts1), axis=1)
        idx = np.flatnonzero(finite)
        if len(idx) < max(int(self.conf["min_matches"]), 5):
            return None
        p0, p1 = kpts0[idx], kpts1[idx]
        if self.backend == "poselib":
            out = self._poselib(p0, p1, K0, K1)
        else:
            out = self._opencv(p0, p1, K0, K1)
        if out is None:
            return None
        R, t, inl = out
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or not inl.any():
            return None
        t = t / np.linalg.norm(t)
        inliers = np.zeros(n, dtype=bool)
        inliers[idx] = inl
        return PoseResult(R=R, t=t, inliers=inliers, n_inliers=int(inliers.sum()))

    # ------------------------------------------------------------------------------------------
    def _mean_focal(self, K0: np.ndarray, K1: np.ndarray) -> float:
        return float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))

    def _opencv(
        self, p0: np.ndarray, p1: np.ndarray, K0: np.ndarray, K1: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        n0, n1 = _normalise(p0, K0), _normalise(p1, K1)
        th = float(self.conf["ransac_th_px"]) / self._mean_focal(K0, K1)
        eye = np.eye(3)
        method = self.conf["opencv_method"]
        seed = int(self.conf["seed"])
        try:
            # cv2's global RNG is reseeded before every call: USAC uses the explicit
            # randomGeneratorState below, classic RANSAC seeds itself, and this guards any path
            # that still reads theRNG().
            cv2.setRNGSeed(seed)
            if method == "RANSAC":
                E, mask = cv2.findEssentialMat(
                    n0,
                    n1,
                    eye,
                    method=cv2.RANSAC,
                    prob=float(self.conf["confidence"]),
                    threshold=th,
                    maxIters=int(self.conf["max_iters"]),
                )
            else:
                score, lo = _USAC[method]
                params = cv2.UsacParams()
                params.threshold = float(self.conf["ransac_th_px"])
                params.confidence = float(self.conf["confidence"])
                params.maxIterations = int(self.conf["max_iters"])
                params.randomGeneratorState = seed
                params.isParallel = False
                params.sampler = cv2.SAMPLING_UNIFORM
                params.score = getattr(cv2, score)
                params.loMethod = getattr(cv2, lo)
                # USAC gets pixels and both K (it normalises internally): OpenCV's MAGSAC++ has
                # pixel-scale constants and is markedly worse when fed normalised coordinates.
                E, mask = cv2.findEssentialMat(
                    np.ascontiguousarray(p0), np.ascontiguousarray(p1), K0, K1, None, None, params
                )
        except cv2.error:
            return None
        if E is None or mask is None or E.size == 0 or E.shape[0] % 3 != 0:
            return None
        mask = np.ascontiguousarray(mask.reshape(-1, 1).astype(np.uint8))
        best: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        for Ei in np.split(np.asarray(E, dtype=np.float64), E.shape[0] // 3):
            if not np.all(np.isfinite(Ei)):
                continue
            try:
                n_good, R, t, m = cv2.recoverPose(Ei, n0, n1, eye, mask=mask.copy())
            except cv2.error:
                continue
            if best is None or n_good > best[0]:
                best = (int(n_good), R, t.ravel(), m.ravel() > 0)
        if best is None or best[0] == 0:
            return None
        return best[1].astype(np.float64), best[2].astype(np.float64), best[3]

    def _poselib(
        self, p0: np.ndarray, p1: np.ndarray, K0: np.ndarray, K1: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        import poselib

        th = float(self.conf["ransac_th_px"])
        if K0[0, 1] != 0 or K1[0, 1] != 0:
            # PINHOLE has no skew: normalise ourselves and use unit cameras, threshold scaled.
            p0, p1 = _normalise(p0, K0), _normalise(p1, K1)
            th = th / self._mean_focal(K0, K1)
            K0 = K1 = np.eye(3)

        def camera(K: np.ndarray) -> dict[str, Any]:
            return {
                "model": "PINHOLE",
                "width": max(1, int(round(2 * K[0, 2] + 1))),
                "height": max(1, int(round(2 * K[1, 2] + 1))),
                "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
            }

        max_iters = int(self.conf["max_iters"])
        ransac_opt = {
            "max_epipolar_error": th,
            "success_prob": float(self.conf["confidence"]),
            "max_iterations": max_iters,
            "min_iterations": min(1000, max_iters),
            "seed": int(self.conf["seed"]),
        }
        try:
            pose, info = poselib.estimate_relative_pose(
                p0, p1, camera(K0), camera(K1), ransac_opt, {}
            )
        except (RuntimeError, ValueError):
            return None
        inl = np.asarray(info.get("inliers", []), dtype=bool).ravel()
        if inl.shape != (len(p0),):
            return None
        return np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64), inl
