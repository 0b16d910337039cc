"""COLMAP text models (``cameras.txt``, ``images.txt``, ``points3D.txt``) of rendered views.

A rendered dataset becomes one COLMAP model per object, in the layout COLMAP itself writes::

    OUT/<mesh_id>/cameras.txt   one PINHOLE camera per view (all with the same intrinsics)
    OUT/<mesh_id>/images.txt    world-to-camera pose of every view
    OUT/<mesh_id>/points3D.txt  empty (no triangulated points)
    OUT/<mesh_id>/images/<index>_<view>.png

All views of an object share its world frame (the object centre at the origin), so the model
holds every view of every pair. Every rendered view has the same intrinsics, fixed by
``render.camera`` ``width``, ``height`` and ``fov_deg`` (the scale jitter moves the camera, it does
not zoom); each view still gets its own camera entry. ``adapt eval --photos`` reads such models
back (:mod:`adapt.pairs.colmap`); for renders, that round trip is exact up to float printing.

Conventions (what COLMAP stores vs this project):

* poses: ``images.txt`` holds ``QW QX QY QZ TX TY TZ``, the rotation (Hamilton quaternion) and
  translation of world-to-camera ``T_cam_world``; this project keeps ``T_world_cam``. Both use
  OpenCV camera axes.
* pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5) (its image origin is the
  pixel's corner); this project puts it at (0, 0). Principal points therefore differ by
  :data:`COLMAP_PIXEL_OFFSET`: ``cx_colmap = cx + 0.5``.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.cameras import invert_pose

#: COLMAP pixel coordinate minus this project's pixel coordinate of the same point, pixels.
COLMAP_PIXEL_OFFSET = 0.5


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a 3 x 3 rotation, with ``w >= 0`` (COLMAP's order).

    Shepperd's method: the largest of the four squared components is computed from the
    trace/diagonal, the others from off-diagonal sums, which stays accurate for any rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    d = np.diag(R)
    k = int(np.argmax([t, *d]))
    if k == 0:
        w = np.sqrt(1.0 + t) / 2.0
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
             (R[1, 0] - R[0, 1]) / (4 * w)]  # fmt: skip
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m]) * 2.0  # 4 * |q_i|
        q = np.zeros(4)
        q[0] = (R[m, j] - R[j, m]) / s
        q[1 + i] = s / 4.0
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + m] = (R[m, i] + R[i, m]) / s
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q: Sequence[float]) -> np.ndarray:
    """3 x 3 rotation of a quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class ColmapView:
    """One image of a model: file name (relative to ``images/``), the file to copy there,
    size (pixels), intrinsics ``K`` (3 x 3, this project's pixel convention) and the
    camera-to-world pose ``T_world_cam`` (4 x 4 float64, OpenCV axes)."""

    name: str
    source: Path
    width: int
    height: int
    K: np.ndarray
    T_world_cam: np.ndarray


def _num(x: float) -> str:
    return repr(float(x))  # shortest text that reads back as the same float64


def write_colmap_model(folder: str | Path, views: Sequence[ColmapView]) -> Path:
    """Write ``cameras.txt``, ``images.txt``, an empty ``points3D.txt`` and ``images/``.

    Every view gets its own PINHOLE camera (``fx fy cx cy`` in COLMAP's pixel convention).
    Returns ``folder``.
    """
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    cams = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    imgs = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for i, v in enumerate(views, start=1):
        K = np.asarray(v.K, dtype=np.float64)
        params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET]
        cams.append(f"{i} PINHOLE {v.width} {v.height} " + " ".join(map(_num, params)))
        T_cam_world = invert_pose(np.asarray(v.T_world_cam, dtype=np.float64))
        q = rotation_to_quaternion(T_cam_world[:3, :3])
        pose = " ".join(map(_num, [*q, *T_cam_world[:3, 3]]))
        imgs += [f"{i} {pose} {i} {v.name}", ""]
        shutil.copyfile(v.source, folder / "images" / v.name)
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "images.txt").write_text("\n".join(imgs) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list (empty: poses from the renderer)\n")
    return folder


def write_render_models(dataset: str | Path, out: str | Path, records: Sequence) -> list[Path]:
    """One COLMAP model per object of ``records`` (:class:`synth.dataset.PairRecord` of the
    rendered ``dataset``) under ``out/<mesh_id>``; view ``v`` of pair ``index`` is named
    ``<index:04d>_<v>.png``. Returns the model folders."""
    dataset = Path(dataset)
    by_mesh: dict[str, list[ColmapView]] = {}
    for rec in sorted(records, key=lambda r: r.pair_id):
        for v in (0, 1):
            by_mesh.setdefault(rec.mesh_id, []).append(
                ColmapView(
                    name=f"{rec.index:04d}_{v}.png",
                    source=dataset / rec.files[f"image{v}"],
                    width=rec.width,
                    height=rec.height,
                    K=rec.K(v),
                    T_world_cam=rec.T_world_cam(v),
                )
            )
    return [write_colmap_model(Path(out) / mid, views) for mid, views in sorted(by_mesh.items())]
