"""Read posed photos from COLMAP text models, undistort them and pick evaluation pairs.

A model is a folder with ``cameras.txt`` and ``images.txt`` (COLMAP's ``model_converter
--output_type TXT``, or ``adapt render --colmap``); its images are in ``images/`` beside the
text files, or in the ``images/`` folder of the project when the model is ``sparse/0``.
Conventions are those of :mod:`synth.colmap`: poses come back as ``T_world_cam`` (4 x 4
float64, OpenCV axes) and intrinsics in this project's pixel convention (top-left pixel centre
at (0, 0), i.e. COLMAP's principal point minus :data:`synth.colmap.COLMAP_PIXEL_OFFSET`).

Camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL and OPENCV; the distorted ones are
undistorted to a pinhole image with the same ``K`` (:func:`undistort`). Others (fisheye ...)
are refused with a hint: ``colmap image_undistorter`` writes a PINHOLE model of any model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synth.cameras import invert_pose, rotation_angle_deg
from synth.colmap import COLMAP_PIXEL_OFFSET, quaternion_to_rotation

#: Parameter names of the supported camera models, in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


class ColmapError(ValueError):
    """A COLMAP model that cannot be read or used."""


@dataclass
class ColmapCamera:
    """One line of ``cameras.txt``."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def _p(self) -> dict[str, float]:
        return dict(zip(CAMERA_MODELS[self.model], self.params.tolist()))

    @property
    def K(self) -> np.ndarray:
        """3 x 3 intrinsics in this project's pixel convention."""
        p = self._p()
        fx, fy = p.get("fx", p.get("f")), p.get("fy", p.get("f"))
        cx, cy = p["cx"] - COLMAP_PIXEL_OFFSET, p["cy"] - COLMAP_PIXEL_OFFSET
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """OpenCV distortion coefficients ``(k1, k2, p1, p2)``; all zero for pinhole models."""
        p = self._p()
        return np.array([p.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")])


@dataclass
class ColmapImage:
    """One image of ``images.txt``: ``T_world_cam`` 4 x 4 float64 and the file it names."""

    image_id: int
    name: str
    camera_id: int
    T_world_cam: np.ndarray
    path: Path


@dataclass
class ColmapModel:
    """A model folder's cameras (by id) and images (by id order)."""

    folder: Path
    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]

    def camera(self, image: ColmapImage) -> ColmapCamera:
        return self.cameras[image.camera_id]


def read_cameras(path: Path) -> dict[int, ColmapCamera]:
    """``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``."""
    cams = {}
    if not path.is_file():
        raise ColmapError(f"{path} does not exist: expected a COLMAP text model")
    for number, ln in enumerate(path.read_text().splitlines(), start=1):
        if not ln.strip() or ln.startswith("#"):
            continue
        parts = ln.split()
        where = f"{path}, line {number}"
        if len(parts) < 4:
            raise ColmapError(
                f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {ln.strip()[:80]!r}"
            )
        model = parts[1]
        if model not in CAMERA_MODELS:
            raise ColmapError(
                f"{path}: camera model {model} is not supported ({', '.join(CAMERA_MODELS)}); "
                "run `colmap image_undistorter` to get a PINHOLE model and undistorted images"
            )
        try:
            cam_id, width, height = int(parts[0]), int(parts[2]), int(parts[3])
            params = np.array([float(x) for x in parts[4:]])
        except ValueError:
            raise ColmapError(
                f"{where}: CAMERA_ID, WIDTH and HEIGHT are integers and the parameters numbers, "
                f"got {ln.strip()[:80]!r}"
            ) from None
        if len(params) != len(CAMERA_MODELS[model]):
            raise ColmapError(f"{where}: {model} takes {len(CAMERA_MODELS[model])} parameters")
        if width < 1 or height < 1 or not np.isfinite(params).all() or params[0] <= 0:
            raise ColmapError(
                f"{where}: a camera needs a positive size and focal length and finite "
                f"parameters, got {ln.strip()[:80]!r}"
            )
        cams[cam_id] = ColmapCamera(cam_id, model, width, height, params)
    return cams


def image_folder(model: Path) -> Path:
    """``model/images``, else the project's ``images/`` for a ``sparse/<n>`` model."""
    for cand in (model / "images", model.parent / "images", model.parent.parent / "images"):
        if cand.is_dir():
            return cand
    raise ColmapError(f"no images/ folder beside {model} (nor in the project above it)")


def read_images(path: Path, images: Path) -> list[ColmapImage]:
    """``images.txt``: per image two lines, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``
    and its 2D points (``X Y POINT3D_ID`` triples, ignored; an empty line when it has none).

    Raises:
        ColmapError: naming the file and line where the two-line rule breaks (an image line
            where a points line belongs: a missing empty line) or a field does not parse.
    """
    if not path.is_file():
        raise ColmapError(f"{path} does not exist: expected a COLMAP text model")
    lines = [(k + 1, ln) for k, ln in enumerate(path.read_text().splitlines())
             if not ln.startswith("#")]  # fmt: skip
    out = []
    i = 0
    while i < len(lines):
        number, ln = lines[i]
        if not ln.strip():
            if any(rest.strip() for _, rest in lines[i:]):
                raise ColmapError(
                    f"{path}, line {number}: an empty line where an image line belongs "
                    "(IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME); every image takes two "
                    "lines, the second its 2D points (empty when it has none)"
                )
            break
        parts = ln.split(maxsplit=9)
        try:
            if len(parts) < 10:
                raise ValueError
            image_id, camera_id = int(parts[0]), int(parts[8])
            q = [float(x) for x in parts[1:5]]
            t = [float(x) for x in parts[5:8]]
            if not np.isfinite(q + t).all() or np.linalg.norm(q) < 1e-6:
                raise ValueError  # a zero or non-finite quaternion, a non-finite position
        except ValueError:
            raise ColmapError(
                f"{path}, line {number}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME "
                f"(a unit quaternion, finite numbers), got {ln.strip()[:80]!r}"
            ) from None
        if i + 1 < len(lines):
            points_number, points = lines[i + 1]
            if not _is_points_line(points):
                raise ColmapError(
                    f"{path}, line {points_number}: expected the 2D points of image {image_id} "
                    f"(X Y POINT3D_ID triples, or an empty line), got {points.strip()[:80]!r}; "
                    "every image takes two lines: add the empty line of an image without points"
                )
        T_cam_world = np.eye(4)
        T_cam_world[:3, :3] = quaternion_to_rotation(q)
        T_cam_world[:3, 3] = t
        out.append(ColmapImage(image_id, parts[9], camera_id, invert_pose(T_cam_world),
                               images / parts[9]))  # fmt: skip
        i += 2
    return sorted(out, key=lambda im: im.image_id)


def _is_points_line(line: str) -> bool:
    """Whether ``line`` is a POINTS2D line: empty, or numbers in ``X Y POINT3D_ID`` triples."""
    parts = line.split()
    if len(parts) % 3:
        return False
    try:
        [float(x) for x in parts]
    except ValueError:
        return False
    return True


def read_model(folder: str | Path) -> ColmapModel:
    """Read the text model in ``folder`` (see the module docstring)."""
    folder = Path(folder)
    cams = read_cameras(folder / "cameras.txt")
    images = read_images(folder / "images.txt", image_folder(folder))
    missing = sorted({im.camera_id for im in images} - set(cams))
    if missing:
        raise ColmapError(f"{folder}/images.txt names cameras not in cameras.txt: {missing[:5]}")
    return ColmapModel(folder, cams, images)


def find_models(root: str | Path) -> dict[str, Path]:
    """Every text model under ``root`` (``root`` itself included), by object id: the model
    folder relative to ``root``, without a trailing ``sparse/<n>`` (``.`` for ``root``)."""
    root = Path(root)
    if not root.is_dir():
        raise ColmapError(f"--photos {root} is not a folder")
    found = {}
    for cams in sorted(root.rglob("cameras.txt")):
        model = cams.parent
        if not (model / "images.txt").is_file():
            continue
        obj = model.parent.parent if model.parent.name == "sparse" else model
        found[obj.relative_to(root).as_posix()] = model
    if not found:
        raise ColmapError(
            f"no COLMAP text model (cameras.txt + images.txt) under {root}; convert a binary "
            "model with `colmap model_converter --output_type TXT`"
        )
    return found


def undistort(image: np.ndarray, camera: ColmapCamera) -> np.ndarray:
    """``image`` (H x W x 3) remapped to the pinhole camera ``camera.K`` (no distortion).

    OpenCV's pixel convention is this project's, so :attr:`ColmapCamera.K` is passed as is;
    pinhole cameras return ``image`` unchanged.
    """
    dist = camera.distortion
    if not dist.any():
        return image
    K = camera.K
    return cv2.undistort(image, K, dist, None, K)


def relative_pose(T_world_cam0: np.ndarray, T_world_cam1: np.ndarray) -> np.ndarray:
    """``T_1_0 = inv(T_world_cam1) @ T_world_cam0`` (camera-0 points to camera 1)."""
    return invert_pose(T_world_cam1) @ T_world_cam0


def pick_pairs(
    model: ColmapModel, baseline: tuple[float, float], n: int, rng: np.random.Generator
) -> list[tuple[int, int, float]]:
    """Up to ``n`` image pairs whose relative rotation lies in ``baseline`` (degrees).

    Returns ``(i, j, angle_deg)`` with positions into ``model.images`` (``i < j``), sorted;
    drawn without replacement by ``rng`` when more pairs qualify.
    """
    lo, hi = baseline
    cands = []
    for i, a in enumerate(model.images):
        for j in range(i + 1, len(model.images)):
            R = relative_pose(a.T_world_cam, model.images[j].T_world_cam)[:3, :3]
            angle = rotation_angle_deg(R)
            if lo <= angle <= hi:
                cands.append((i, j, angle))
    if len(cands) > n:
        keep = rng.choice(len(cands), n, replace=False)
        cands = [cands[k] for k in sorted(keep)]
    return cands
