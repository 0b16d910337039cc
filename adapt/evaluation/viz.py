"""Pictures of matches: side by side, lines between matched keypoints.

With ground truth, correct matches are drawn green and wrong ones red (as in the report's
``matches_*.png``); without it, lines are coloured by position for legibility. After RANSAC
(:func:`draw_pose_matches`), inliers are green and outliers red, with the pose error in a title
band above the pair.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from synth.dataset import atomic_write_bytes, encode_png

GREEN, RED = (40, 200, 40), (230, 40, 40)


def match_canvas(
    image0: np.ndarray,
    image1: np.ndarray,
    points0: np.ndarray,
    points1: np.ndarray,
    correct: np.ndarray | None = None,
    title: str = "",
    max_lines: int = 400,
    seed: int = 0,
) -> np.ndarray:
    """``H x (W0 + W1) x 3`` uint8 RGB picture of K matches (``points0/1``: K x 2 pixels).

    Args:
        correct: (K,) bool; green for True, red for False. None: colour by x position.
        max_lines: at most this many lines (a random, seeded subset) to stay readable.
    """
    h = max(image0.shape[0], image1.shape[0])
    w0 = image0.shape[1]
    canvas = np.zeros((h, w0 + image1.shape[1], 3), np.uint8)
    canvas[: image0.shape[0], :w0] = image0
    canvas[: image1.shape[0], w0:] = image1
    k = len(points0)
    idx = np.arange(k)
    if k > max_lines:
        idx = np.sort(np.random.default_rng(seed).choice(k, max_lines, replace=False))
    for i in idx:
        p0 = (int(round(points0[i, 0])), int(round(points0[i, 1])))
        p1 = (int(round(points1[i, 0])) + w0, int(round(points1[i, 1])))
        if correct is not None:
            color = GREEN if correct[i] else RED
        else:
            hue = int(170 * points0[i, 0] / max(w0, 1))
            color = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0].tolist()
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, color, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, color, -1, cv2.LINE_AA)
    if title:
        for thickness, color in ((4, (0, 0, 0)), (1, (255, 255, 255))):
            cv2.putText(
                canvas, title, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, color, thickness, cv2.LINE_AA
            )
    return canvas


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    points0: np.ndarray,
    points1: np.ndarray,
    out: str | Path,
    correct: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Write :func:`match_canvas` to ``out`` (PNG)."""
    out = Path(out)
    atomic_write_bytes(
        out, encode_png(match_canvas(image0, image1, points0, points1, correct, title))
    )
    return out


def stack_rows(rows: list[np.ndarray], gap: int = 6) -> np.ndarray:
    """Stack pictures vertically on a white background (rows may differ in width)."""
    w = max(r.shape[1] for r in rows)
    h = sum(r.shape[0] for r in rows) + gap * (len(rows) - 1)
    out = np.full((h, w, 3), 255, np.uint8)
    y = 0
    for r in rows:
        out[y : y + r.shape[0], : r.shape[1]] = r
        y += r.shape[0] + gap
    return out


def pose_title(
    label: str, n_matches: int, inliers: np.ndarray | None, rot_err: float | None
) -> str:
    """``label: K matches, I inliers, rot. err E deg`` (``pose failed`` without a pose;
    no error part where the true pose is unknown, ``rot_err`` None)."""
    text = f"{label}: {n_matches} matches, "
    if inliers is None:
        return text + "pose failed"
    text += f"{int(inliers.sum())} inliers"
    if rot_err is not None:
        text += f", rot. err {rot_err:.1f} deg" if np.isfinite(rot_err) else ", rot. err inf"
    return text


def draw_pose_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    points0: np.ndarray,
    points1: np.ndarray,
    inliers: np.ndarray | None,
    rot_err: float | None,
    out: str | Path,
    label: str = "",
) -> Path:
    """Matches after RANSAC: inliers green, outliers red (all red when no pose was found), the
    counts and the rotation error (deg, None = unknown) in the title; writes ``out`` (PNG)."""
    correct = np.zeros(len(points0), bool) if inliers is None else np.asarray(inliers, bool)
    canvas = match_canvas(image0, image1, points0, points1, correct)
    canvas = with_title_band(canvas, pose_title(label, len(points0), inliers, rot_err))
    out = Path(out)
    atomic_write_bytes(out, encode_png(canvas))
    return out


def with_title_band(canvas: np.ndarray, title: str, max_scale: float = 0.6) -> np.ndarray:
    """``canvas`` below a black band holding ``title`` in white, the text shrunk (down from
    ``max_scale``) until it fits the width, so that small renders keep a readable title."""
    font, thickness, margin = cv2.FONT_HERSHEY_SIMPLEX, 1, 6
    width = canvas.shape[1] - 2 * margin
    (w, h), base = cv2.getTextSize(title, font, max_scale, thickness)
    scale = max_scale * min(1.0, width / max(w, 1))
    (w, h), base = cv2.getTextSize(title, font, scale, thickness)
    band = np.zeros((h + base + 2 * margin, canvas.shape[1], 3), np.uint8)
    cv2.putText(band, title, (margin, margin + h), font, scale, (255, 255, 255), thickness,
                cv2.LINE_AA)  # fmt: skip
    return np.concatenate([band, canvas], 0)


def epipolar_inliers(points0: np.ndarray, points1: np.ndarray, th_px: float) -> np.ndarray | None:
    """RANSAC inliers (K bool) of a fundamental matrix between K matched points (pixels), for
    pictures of pairs whose cameras are unknown; None when fewer than 8 matches or no model."""
    if len(points0) < 8:
        return None
    F, mask = cv2.findFundamentalMat(
        points0.astype(np.float64), points1.astype(np.float64), cv2.USAC_MAGSAC, th_px, 0.999
    )
    if F is None or mask is None:
        return None
    return mask.ravel().astype(bool)
