"""Ground-truth correspondences from rendered depth.

A point of view 0 with depth is lifted to 3D, moved into view 1 with ``T_1_0`` and projected. It
is *visible* in view 1 when it lands inside the image on a surface whose depth agrees with the
projected depth to a relative tolerance ``rel_tol``; otherwise it is occluded, off the object or
out of frame. The tolerance is relative (depth errors of a perspective depth buffer grow with
distance) and tight, 0.1 % by default, so that a thin occluder hovering 1-2 % of the distance in
front of a surface still hides what lies behind it.

Depth maps hold z in camera coordinates (scene units, float32, 0 where there is no surface) sampled
at pixel centres, which sit at integer coordinates (docs/architecture.md).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from synth.config import merge

# int8 status of a warped point
VISIBLE, NO_DEPTH, OUT_OF_FRAME, OFF_OBJECT, OCCLUDED = 0, 1, 2, 3, 4

# labels in MatchLabels.matches0 / matches1 besides a match index
UNMATCHED, IGNORED = -1, -2


def unproject(points: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift pixels to camera coordinates.

    Args:
        points: (N, 2) pixel coordinates (x, y).
        z: (N,) depth (camera z, scene units).
        K: 3x3 intrinsics.

    Returns:
        (N, 3) float64 points in camera coordinates.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    homog = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    rays = np.linalg.solve(np.asarray(K, dtype=np.float64), homog.T).T  # rays with z = 1
    return rays * z[:, None]


def project(X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels.

    Args:
        X: (N, 3) points in camera coordinates.
        K: 3x3 intrinsics.

    Returns:
        (N, 2) float64 pixel coordinates (nan for points with z <= 0, behind the camera) and the
        (N,) depth z.
    """
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    z = X[:, 2].copy()
    p = X @ np.asarray(K, dtype=np.float64).T
    uv = np.full((len(X), 2), np.nan)
    front = z > 0
    uv[front] = p[front, :2] / p[front, 2:3]
    return uv, z


def sample_depth(depth: np.ndarray, points: np.ndarray, edge_tol: float = 1e-3) -> np.ndarray:
    """Depth at sub-pixel positions, conservative at depth edges.

    Inverse depth is interpolated bilinearly between the 4 surrounding pixel centres, which is
    exact on planes (inverse depth is affine in pixel coordinates there). The result is 0 (no
    depth) where the interpolation is not trustworthy:

    * a neighbour that carries weight has no surface (a silhouette);
    * the cell holds a depth jump between two surfaces that both have depth (an occluding edge
      or a sub-pixel thin feature): across the cell, inverse depth changes by more than on
      either side of it, beyond ``edge_tol`` (relative). On a plane the three differences are
      equal and across a crease the middle one lies between the outer two, so surfaces and
      creases pass while a jump hidden between two pixel centres does not. Without a surface
      on either side there is nothing to compare with, and the cell is rejected.

    A point exactly on a pixel centre needs only that pixel (no interpolation, no checks).

    Args:
        depth: (H, W) depth map, 0 where there is no surface.
        points: (N, 2) pixel coordinates (x, y).
        edge_tol: tolerated excess of the inverse-depth change across the cell over the
            changes beside it, relative to the inverse depth.

    Returns:
        (N,) float64 depth, 0 where undefined (see above, or outside ``[0, W-1] x [0, H-1]``).
    """
    depth = np.asarray(depth)
    H, W = depth.shape
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(pts))
    x, y = pts[:, 0], pts[:, 1]
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    if not inside.any():
        return out
    x, y = x[inside], y[inside]
    # Inverse depth, nan without a surface, padded by one pixel so the cell's outer neighbours
    # can be looked up everywhere: inv(row, col) = padded[row + 1, col + 1].
    d64 = depth.astype(np.float64)
    with np.errstate(divide="ignore"):
        padded = np.pad(np.where(d64 > 0, 1.0 / d64, np.nan), 1, constant_values=np.nan)

    def inv(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        return padded[r + 1, c + 1]

    # Clamp the cell so that points on the last row/column use it with weight 1 on the far side.
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    ax, ay = x - x0, y - y0
    corners = (
        (y0, x0, (1 - ax) * (1 - ay)),
        (y0, x1, ax * (1 - ay)),
        (y1, x0, (1 - ax) * ay),
        (y1, x1, ax * ay),
    )
    value = np.zeros(len(x))
    ok = np.ones(len(x), dtype=bool)
    for r, c, w in corners:
        v = inv(r, c)
        used = w > 0
        ok &= ~used | np.isfinite(v)
        value += np.where(used, w * np.nan_to_num(v), 0.0)

    def jump(before, a, b, after):
        """Is the change a -> b inconsistent with the changes before -> a and b -> after?"""
        mid = b - a
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-nan sides
            sides = np.stack([a - before, after - b])
            lo, hi = np.nanmin(sides, axis=0), np.nanmax(sides, axis=0)
            tol = edge_tol * np.fmin(a, b)
            return ~((mid >= lo - tol) & (mid <= hi + tol))

    interp_x, interp_y = (ax > 0) & (ax < 1), (ay > 0) & (ay < 1)
    for r, row_used in ((y0, ay < 1), (y1, ay > 0)):
        check = ok & interp_x & row_used
        ok[check] &= ~jump(inv(r, x0 - 1), inv(r, x0), inv(r, x1), inv(r, x1 + 1))[check]
    for c, col_used in ((x0, ax < 1), (x1, ax > 0)):
        check = ok & interp_y & col_used
        ok[check] &= ~jump(inv(y0 - 1, c), inv(y0, c), inv(y1, c), inv(y1 + 1, c))[check]

    res = np.zeros(len(x))
    res[ok] = 1.0 / value[ok]
    out[inside] = res
    return out


def _transform(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def _check_in_view(uv: np.ndarray, z: np.ndarray, depth1: np.ndarray, rel_tol: float) -> np.ndarray:
    """(N,) int8 status of points projected to ``uv`` at depth ``z`` against view 1's depth."""
    H, W = depth1.shape
    status = np.full(len(uv), VISIBLE, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        in_frame = (
            (z > 0)
            & (uv[:, 0] >= -0.5)
            & (uv[:, 0] < W - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] < H - 0.5)
        )
    status[~in_frame] = OUT_OF_FRAME
    d1 = np.zeros(len(uv))
    d1[in_frame] = sample_depth(depth1, uv[in_frame])
    off = in_frame & (d1 <= 0)
    status[off] = OFF_OBJECT
    occluded = in_frame & ~off & (np.abs(z - d1) > rel_tol * z)
    status[occluded] = OCCLUDED
    return status


def warp_points(
    kpts0: np.ndarray,
    depth0: np.ndarray,
    K0: np.ndarray,
    T_1_0: np.ndarray,
    K1: np.ndarray,
    depth1: np.ndarray,
    width1: int,
    height1: int,
    rel_tol: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Warp keypoints of view 0 into view 1 through depth and check their visibility there.

    Args:
        kpts0: (N, 2) pixel coordinates in view 0.
        depth0, depth1: (H0, W0) and (height1, width1) depth maps of the two views.
        K0, K1: 3x3 intrinsics.
        T_1_0: 4x4 transform from camera-0 to camera-1 coordinates.
        width1, height1: size of view 1 (must match ``depth1``).
        rel_tol: relative depth tolerance of the occlusion test.

    Returns:
        (N, 2) float64 positions in view 1 (the projection wherever the point has depth in view 0
        and lies in front of camera 1, also when it is not visible; nan otherwise) and the (N,)
        int8 status: VISIBLE; NO_DEPTH (no usable depth at the keypoint in view 0, see
        :func:`sample_depth`); OUT_OF_FRAME (outside view 1 or behind it); OFF_OBJECT (no usable
        depth in view 1 there: background, or straddling a silhouette or depth edge); OCCLUDED
        (view 1 sees a surface at a depth differing by more than ``rel_tol * z``).
    """
    if depth1.shape != (height1, width1):
        raise ValueError(f"depth1 has shape {depth1.shape}, expected ({height1}, {width1})")
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    z0 = sample_depth(depth0, kpts0)
    has_depth = z0 > 0
    warped = np.full((len(kpts0), 2), np.nan)
    status = np.full(len(kpts0), NO_DEPTH, dtype=np.int8)
    if has_depth.any():
        X1 = _transform(
            np.asarray(T_1_0, dtype=np.float64), unproject(kpts0[has_depth], z0[has_depth], K0)
        )
        uv, z = project(X1, K1)
        warped[has_depth] = uv
        status[has_depth] = _check_in_view(uv, z, depth1, rel_tol)
    return warped, status


def correspondence_field(
    depth0: np.ndarray,
    K0: np.ndarray,
    depth1: np.ndarray,
    K1: np.ndarray,
    T_1_0: np.ndarray,
    rel_tol: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Dense correspondences from view 0 to view 1 at the pixel centres of view 0.

    Pixel centres use the rendered depth directly (no interpolation in view 0).

    Returns:
        (H, W, 2) float32 position in view 1 of every pixel of view 0 (nan where not visible)
        and the (H, W) bool validity (status VISIBLE).
    """
    H, W = depth0.shape
    ys, xs = np.nonzero(depth0 > 0)
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    X1 = _transform(np.asarray(T_1_0, dtype=np.float64), unproject(pts, depth0[ys, xs], K0))
    uv, z = project(X1, K1)
    status = _check_in_view(uv, z, depth1, rel_tol)
    vis = status == VISIBLE
    field = np.full((H, W, 2), np.nan, dtype=np.float32)
    valid = np.zeros((H, W), dtype=bool)
    field[ys[vis], xs[vis]] = uv[vis]
    valid[ys[vis], xs[vis]] = True
    return field, valid


@dataclass
class MatchLabels:
    """Ground-truth labels of two keypoint sets.

    Attributes:
        matches0: (N,) int64 index into kpts1 for positives, -1 unmatched, -2 ignored.
        matches1: (M,) int64, consistent with matches0 (``matches1[matches0[i]] == i``).
        kpts0_1: (N, 2) float64 kpts0 warped to view 1 (nan where not visible).
        kpts1_0: (M, 2) float64 kpts1 warped to view 0 (nan where not visible).
        status0: (N,) int8 warp status of kpts0 (VISIBLE, NO_DEPTH, ...).
        status1: (M,) int8 warp status of kpts1.
    """

    matches0: np.ndarray
    matches1: np.ndarray
    kpts0_1: np.ndarray
    kpts1_0: np.ndarray
    status0: np.ndarray
    status1: np.ndarray


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) float32 squared distances of (N, 2) ``a`` and (M, 2) ``b``; inf where undefined (nan).

    Coordinate differences are taken before squaring, which keeps float32 accurate to well below
    a pixel (the expanded |a|^2 + |b|^2 - 2ab form is not, at coordinates of several hundred).
    """
    a32, b32 = a.astype(np.float32), b.astype(np.float32)
    dx = a32[:, None, 0] - b32[None, :, 0]
    dy = a32[:, None, 1] - b32[None, :, 1]
    d = dx * dx
    d += dy * dy
    d[np.isnan(d)] = np.inf
    return d


def _nearest_has_surface(depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: the pixel nearest to each point is in the image and has depth."""
    H, W = depth.shape
    out = np.zeros(len(points), dtype=bool)
    with np.errstate(invalid="ignore"):
        r = np.rint(points)
        ok = np.isfinite(r).all(1) & (r[:, 0] >= 0) & (r[:, 0] < W) & (r[:, 1] >= 0) & (r[:, 1] < H)
    idx = r[ok].astype(np.int64)
    out[ok] = depth[idx[:, 1], idx[:, 0]] > 0
    return out


def in_frame_status(points: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) int8 VISIBLE where ``points`` lie in a ``width x height`` image, else OUT_OF_FRAME.

    The frame is ``[-0.5, width - 0.5) x [-0.5, height - 0.5)`` (pixel centres at integers), as
    in :func:`synth.gt.warp_points`; nan points are out of frame.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        inside = (
            (p[:, 0] >= -0.5)
            & (p[:, 0] < width - 0.5)
            & (p[:, 1] >= -0.5)
            & (p[:, 1] < height - 0.5)
        )
    return np.where(inside, VISIBLE, OUT_OF_FRAME).astype(np.int8)


def label_from_warps(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    w01: np.ndarray,
    st0: np.ndarray,
    w10: np.ndarray,
    st1: np.ndarray,
    pos_th: float = 3.0,
    neg_th: float = 5.0,
    background_unmatched: bool = True,
    on_edge0: np.ndarray | None = None,
    on_edge1: np.ndarray | None = None,
) -> MatchLabels:
    """Label (N, 2) ``kpts0`` against (M, 2) ``kpts1`` from their warps into the other view.

    Args:
        kpts0, kpts1: keypoints (pixels) of views 0 and 1.
        w01, st0: (N, 2) ``kpts0`` warped into view 1 (nan where undefined) and (N,) status.
        w10, st1: (M, 2) ``kpts1`` warped into view 0 and (M,) status.
        pos_th, neg_th: thresholds in pixels (``0 < pos_th <= neg_th``).
        background_unmatched: NO_DEPTH keypoints are unmatched (else ignored).
        on_edge0, on_edge1: optional bool masks of keypoints that must not be unmatched (whose
            warp is unreliable, e.g. on a depth edge); they are ignored unless positive.

    Returns:
        :class:`synth.gt.MatchLabels`.
    """
    if not 0 < pos_th <= neg_th:
        raise ValueError(f"need 0 < pos_th <= neg_th, got pos_th={pos_th}, neg_th={neg_th}")
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    w01 = np.asarray(w01, dtype=np.float64).reshape(-1, 2)
    w10 = np.asarray(w10, dtype=np.float64).reshape(-1, 2)
    st0, st1 = np.asarray(st0, dtype=np.int8), np.asarray(st1, dtype=np.int8)
    n, m = len(kpts0), len(kpts1)
    if w01.shape[0] != n or st0.shape != (n,) or w10.shape[0] != m or st1.shape != (m,):
        raise ValueError("warps and statuses must have one row per keypoint of their view")
    vis0, vis1 = st0 == VISIBLE, st1 == VISIBLE

    fwd = _sq_dists(w01, kpts1)  # (N, M) warp(kpts0_i) vs kpts1_j
    bwd = _sq_dists(kpts0, w10)  # (N, M) kpts0_i vs warp(kpts1_j)
    err = np.maximum(fwd, bwd)
    err[~vis0] = np.inf
    err[:, ~vis1] = np.inf

    m0 = np.full(n, IGNORED, dtype=np.int64)
    m1 = np.full(m, IGNORED, dtype=np.int64)
    if n and m:
        nn0 = err.argmin(1)
        nn1 = err.argmin(0)
        i = np.arange(n)
        positive = (nn1[nn0] == i) & (err[i, nn0] < pos_th**2)
        m0[positive] = nn0[positive]
        m1[nn0[positive]] = i[positive]

    # Distances for the negative test: an undefined warp (no depth) does not rule out.
    no3d0, no3d1 = st0 == NO_DEPTH, st1 == NO_DEPTH
    neg_err = np.maximum(fwd, np.where(no3d1[None, :], 0.0, bwd))
    far0 = (neg_err.min(1) if m else np.full(n, np.inf)) > neg_th**2
    neg_err = np.maximum(np.where(no3d0[:, None], 0.0, fwd), bwd)
    far1 = (neg_err.min(0) if n else np.full(m, np.inf)) > neg_th**2

    for lab, st, far, edge in ((m0, st0, far0, on_edge0), (m1, st1, far1, on_edge1)):
        hidden = np.isin(st, (OCCLUDED, OUT_OF_FRAME, OFF_OBJECT))
        unmatched = ((st == VISIBLE) & far) | hidden
        if background_unmatched:
            unmatched |= st == NO_DEPTH
        if edge is not None:
            unmatched &= ~np.asarray(edge, dtype=bool)
        lab[unmatched & (lab < 0)] = UNMATCHED

    kpts0_1 = np.where(vis0[:, None], w01, np.nan)
    kpts1_0 = np.where(vis1[:, None], w10, np.nan)
    return MatchLabels(m0, m1, kpts0_1, kpts1_0, st0, st1)


def check_label_thresholds(conf: dict) -> None:
    """``0 < pos_th <= neg_th`` (pixels), shared by every labeller."""
    if not 0 < conf["pos_th"] <= conf["neg_th"]:
        raise ValueError(
            f"need 0 < pos_th <= neg_th, got pos_th={conf['pos_th']}, neg_th={conf['neg_th']}"
        )


class KeypointLabeler:
    """Labels keypoint pairs of a rendered pair as positives, unmatched or ignored.

    The error of a pair (i, j) is ``max(|warp(kpts0_i) - kpts1_j|, |kpts0_i - warp(kpts1_j)|)``.
    Positives are mutual nearest neighbours under this error within ``pos_th`` (pixels), both
    keypoints visible in the other view. A visible keypoint is unmatched (-1) when every
    keypoint of the other view is farther than ``neg_th``; a keypoint whose 3D point is occluded,
    out of frame or off the object in the other view is unmatched; one without depth (on the
    background) is unmatched if ``background_unmatched``, else ignored. All others are ignored
    (-2): near misses between ``pos_th`` and ``neg_th`` and non-mutual neighbours.

    For the "farther than neg_th" test a keypoint of the other view without depth of its own
    counts by its forward distance only: its 3D point is unknown, so it cannot rule a match out.

    With ``ignore_edges``, keypoints whose depth is undefined only because they straddle a
    silhouette or depth edge (NO_DEPTH in their own view, or OFF_OBJECT in the other, while the
    nearest pixel does have a surface) are ignored rather than unmatched: whether they have a
    match is unknown, and detectors fire on exactly such contours and corners.
    """

    default_conf = {
        "pos_th": 3.0,
        "neg_th": 5.0,
        "rel_tol": 1e-3,
        "background_unmatched": True,
        "ignore_edges": True,
    }

    def __init__(self, conf: dict | None = None):
        self.conf = merge(self.default_conf, conf)
        check_label_thresholds(self.conf)

    def __call__(
        self,
        kpts0: np.ndarray,
        kpts1: np.ndarray,
        depth0: np.ndarray,
        depth1: np.ndarray,
        K0: np.ndarray,
        K1: np.ndarray,
        T_1_0: np.ndarray,
    ) -> MatchLabels:
        """Label (N, 2) ``kpts0`` against (M, 2) ``kpts1`` (pixels) given depth and the pose."""
        c = self.conf
        kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
        kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
        T_1_0 = np.asarray(T_1_0, dtype=np.float64)
        (H0, W0), (H1, W1) = depth0.shape, depth1.shape
        w01, st0 = warp_points(kpts0, depth0, K0, T_1_0, K1, depth1, W1, H1, c["rel_tol"])
        T_0_1 = np.linalg.inv(T_1_0)
        w10, st1 = warp_points(kpts1, depth1, K1, T_0_1, K0, depth0, W0, H0, c["rel_tol"])
        edge0 = edge1 = None
        if c["ignore_edges"]:
            # A keypoint on a depth edge has no reliable warp: never call it unmatched.
            edge0 = ((st0 == NO_DEPTH) & _nearest_has_surface(depth0, kpts0)) | (
                (st0 == OFF_OBJECT) & _nearest_has_surface(depth1, w01)
            )
            edge1 = ((st1 == NO_DEPTH) & _nearest_has_surface(depth1, kpts1)) | (
                (st1 == OFF_OBJECT) & _nearest_has_surface(depth0, w10)
            )
        return label_from_warps(
            kpts0, kpts1, w01, st0, w10, st1, c["pos_th"], c["neg_th"],
            c["background_unmatched"], edge0, edge1,
        )  # fmt: skip
