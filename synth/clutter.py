"""Clutter: textured pieces beside the object and in front of it, hiding parts of it.

Photos of an object rarely show it alone: other things stand next to it, and some hide part of
it from one view but not the other. :class:`ClutterSampler` draws, per pair, a few boxes,
cylinders and spheres textured with crops of photos or noise (a :class:`synth.render.Clutter`).
Some stand beside the object (on the ground where the pair has one); the others stand between a
camera and a point of the object, so that they cover that point in that view. The pieces are
static scene geometry: they are in the depth and their pixels get ground truth correspondences
like the object's, and the mask stays the object's visible pixels, so an occluded part of the
object leaves the mask and the overlap that accepts a pair.

No piece meets the object's bounding sphere, another piece or the space next to either camera.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh

from synth.cameras import Camera
from synth.config import Check, check_values, merge, prefixed
from synth.render import BackgroundSampler, Clutter, GroundPlane

SHAPES = ("box", "cylinder", "sphere")


def _rotation_pose(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) a uniformly random rotation."""
    q = rng.normal(size=4)
    q /= max(float(np.linalg.norm(q)), 1e-12)
    return trimesh.transformations.quaternion_matrix(q)


def textured_piece(
    shape: str, radius: float, texture: np.ndarray, rng: np.random.Generator
) -> trimesh.Trimesh:
    """One piece centred at the origin, its bounding sphere of ``radius``.

    Each face takes the texture by projection along the axis its normal is closest to (its
    vertices are not shared, so faces of a box do not smear the texture across edges).

    Args:
        shape: "box", "cylinder" or "sphere".
        radius: bounding radius, scene units.
        texture: (S, S, 3) uint8.
        rng: draws the proportions of a box or cylinder.
    """
    from PIL import Image

    if shape == "box":
        extents = rng.uniform(0.4, 1.0, size=3)
        mesh = trimesh.creation.box(extents=extents)
    elif shape == "cylinder":
        r, h = rng.uniform(0.3, 1.0), rng.uniform(0.5, 2.0)
        mesh = trimesh.creation.cylinder(radius=r, height=h, sections=32)
    elif shape == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    else:
        raise ValueError(f"clutter shape '{shape}' is unknown; choose one of {SHAPES}")
    mesh.apply_translation(-0.5 * (mesh.bounds[0] + mesh.bounds[1]))
    mesh.apply_scale(radius / float(np.linalg.norm(mesh.vertices, axis=1).max()))
    mesh.unmerge_vertices()
    faces = np.asarray(mesh.faces)
    axis = np.abs(np.asarray(mesh.face_normals)).argmax(axis=1)
    vertices = np.asarray(mesh.vertices)
    uv = np.zeros((len(vertices), 2))
    for k in range(3):
        others = [a for a in range(3) if a != k]
        idx = faces[axis == k].ravel()
        uv[idx] = vertices[idx][:, others] / (2.0 * radius) + 0.5
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    return trimesh.Trimesh(vertices, faces, visual=visual, process=False)


class ClutterSampler:
    """Per pair, a :class:`Clutter` of a few pieces, or None (see the module docstring)."""

    default_conf = {
        "prob": 0.0,  # share of pairs with clutter (0: never, the default)
        "count": [1, 3],  # pieces per pair (inclusive)
        "front": 0.5,  # share of pieces put between a camera and the object (occluders)
        "size": [0.15, 0.4],  # bounding radius of a piece, object radii
        # an occluder's centre on the way from its camera to a point of the object (0: at the
        # camera, 1: at the point)
        "front_position": [0.5, 0.8],
        "beside_distance": [1.3, 2.5],  # a piece beside the object: its centre's distance
        # the texture: a background kind (synth.render.BackgroundSampler), e.g.
        # {kind: images, image_dir: debian} for crops of Debian's photos
        "texture": {"kind": "noise", "image_dir": None},
        "texture_size": 256,
        "roughness": [0.4, 1.0],
        "max_tries": 30,  # placements tried per piece before it is left out
    }
    conf_checks = {
        "prob": Check("float", low=0, high=1),
        "count": Check("range", of="int", low=1, high=16),
        "front": Check("float", low=0, high=1),
        "size": Check("range", above=0, high=2),
        "front_position": Check("range", above=0, below=1),
        "beside_distance": Check("range", above=1),
        **prefixed("texture.", BackgroundSampler.conf_checks),
        "texture_size": Check("int", low=16, high=4096),
        "roughness": Check("range", low=0, high=1),
        "max_tries": Check("int", low=1),
    }

    def __init__(self, conf: dict | None = None):
        self.conf = check_values(merge(self.default_conf, conf), self.conf_checks)
        # built only when used: a photo folder need not exist while clutter is off
        self._textures = BackgroundSampler(self.conf["texture"]) if self.enabled else None

    @property
    def enabled(self) -> bool:
        return float(self.conf["prob"]) > 0

    def _place(
        self, rng: np.random.Generator, front: bool, points: np.ndarray, cameras: tuple[Camera, ...]
    ) -> np.ndarray:
        """A piece's centre: between a camera and one of ``points`` (the object's vertices)
        when ``front``, else around the object."""
        c = self.conf
        if front:
            camera = cameras[int(rng.integers(len(cameras)))].center
            target = points[int(rng.integers(len(points)))]
            return camera + rng.uniform(*c["front_position"]) * (target - camera)
        azimuth = rng.uniform(0.0, 2.0 * math.pi)
        elevation = math.asin(rng.uniform(-0.5, 0.7))
        direction = np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        return rng.uniform(*c["beside_distance"]) * direction

    def sample(
        self,
        rng: np.random.Generator,
        mesh: trimesh.Trimesh,
        mesh_key: str,
        cameras: tuple[Camera, ...],
        ground: GroundPlane | None = None,
    ) -> Clutter | None:
        """Draw the clutter of one pair: None when it is off, not drawn, or no piece fits.

        Draws from ``rng`` only when :attr:`enabled`, so renders without clutter keep their
        draws (and pixels) whatever this sampler's other settings are.
        """
        if not self.enabled:
            return None
        c = self.conf
        if rng.uniform() >= float(c["prob"]):
            return None
        count = int(rng.integers(int(c["count"][0]), int(c["count"][1]) + 1))
        points = np.asarray(mesh.vertices, dtype=np.float64)
        centres = [cam.center for cam in cameras]
        placed: list[tuple[np.ndarray, float]] = []
        pieces: list[trimesh.Trimesh] = []
        assert self._textures is not None
        for _ in range(count):
            shape = SHAPES[int(rng.integers(len(SHAPES)))]
            radius = float(rng.uniform(*c["size"]))
            front = bool(rng.uniform() < float(c["front"]))
            size = int(c["texture_size"])
            texture = self._textures.sample(rng, size, size)
            piece = textured_piece(shape, radius, texture, rng)
            piece.apply_transform(_rotation_pose(rng))
            lowest = float(np.asarray(piece.vertices)[:, 2].min())
            for _ in range(int(c["max_tries"])):
                centre = self._place(rng, front, points, cameras)
                if ground is not None and not front:
                    centre[2] = ground.height - lowest  # standing on the ground
                clear_of_object = float(np.linalg.norm(centre)) >= 1.0 + radius
                clear_of_cameras = all(
                    float(np.linalg.norm(centre - x)) >= 2.0 * radius + 0.2 for x in centres
                )
                clear_of_pieces = all(
                    float(np.linalg.norm(centre - p)) >= radius + r for p, r in placed
                )
                above_ground = ground is None or centre[2] + lowest >= ground.height - 1e-9
                if clear_of_object and clear_of_cameras and clear_of_pieces and above_ground:
                    break
            else:
                continue  # no room for this piece
            piece.apply_translation(centre)
            placed.append((centre, radius))
            pieces.append(piece)
        if not pieces:
            return None
        roughness = float(rng.uniform(*c["roughness"]))
        return Clutter(pieces, roughness, key=f"{mesh_key}:{rng.integers(1 << 62)}")


def clutter_record(clutter: Clutter | None) -> dict[str, Any]:
    """What a pair's manifest record says of its clutter (``extra.clutter``), {} without one:
    each piece's world centre and bounding radius."""
    if clutter is None:
        return {}
    spheres = clutter.spheres()
    return {"clutter": {"pieces": [[round(float(x), 6) for x in s] for s in spheres]}}
