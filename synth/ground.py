"""A textured ground plane under the object, with a contact shadow baked into its texture.

Photos show objects standing on something: a table, cardboard, a floor. Those pixels are part of
the static scene, so a matcher may match them and the pose they give is the object's. Rendered
on black, a matcher never sees that. :class:`GroundSampler` draws, per pair, a horizontal square
under the object (a :class:`synth.render.GroundPlane` at its lowest vertex, world +z up),
textured with a crop of a photo or noise, and darkened where the object is close above it: the
soft contact shadow that makes an object look like it stands rather than floats. The shadow is
baked into the texture, so both views see the same ground, and the ground is real geometry: it
is in the depth, and its pixels get ground truth correspondences like the object's (the mask
stays the object's).

Cast shadows of the lights are not drawn: pyrender draws shadow maps only with framebuffers,
which OSMesa lacks.

A pair gets a ground only where both cameras see it from above by at least
``min_elevation_deg`` (seen from the point under the object's centre); others are rendered as
before, so a recipe that wants a ground on every pair raises ``render.camera.elevation_deg``.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
import trimesh

from synth.cameras import Camera
from synth.config import Check, check_values, merge, prefixed
from synth.render import BackgroundSampler, GroundPlane


def contact_shadow(
    mesh: trimesh.Trimesh,
    height: float,
    half_extent: float,
    size: int,
    softness: float,
    num_points: int = 40000,
) -> np.ndarray:
    """How much of the ambient light the object takes from each texel of the ground.

    Each texel is darkened by ``exp(-h / softness)``, ``h`` the height of the lowest surface
    point of the object above it, then blurred by ``softness``: dark where the object touches
    the ground, fading out under parts that are higher up and around the footprint.

    Args:
        mesh: the normalised object (scene units, +z up).
        height: z of the ground.
        half_extent: half the side of the ground square.
        size: texels per side of the returned map (the texture's layout, see :class:`GroundPlane`).
        softness: the fall-off height and the blur, scene units.
        num_points: surface samples (seeded: the map is a function of the mesh).

    Returns:
        (size, size) float32 occlusion in [0, 1] (0: open sky).
    """
    import cv2

    points, _ = trimesh.sample.sample_surface(mesh, num_points, seed=0)
    points = np.concatenate([points, np.asarray(mesh.vertices)])
    texel = 2.0 * half_extent / size
    col = np.floor((points[:, 0] + half_extent) / texel).astype(np.int64)
    row = np.floor((half_extent - points[:, 1]) / texel).astype(np.int64)
    keep = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    lowest = np.full(size * size, np.inf)
    np.minimum.at(lowest, row[keep] * size + col[keep], points[keep, 2] - height)
    occlusion = np.exp(-np.maximum(lowest, 0.0) / max(softness, 1e-6)).reshape(size, size)
    sigma = max(softness / texel, 0.5)
    return np.clip(cv2.GaussianBlur(occlusion.astype(np.float32), (0, 0), sigma), 0.0, 1.0)


class GroundSampler:
    """Per pair, a :class:`GroundPlane` under the object, or None (see the module docstring)."""

    default_conf = {
        "prob": 0.0,  # share of pairs with a ground (0: never, the default)
        # the texture: a background kind (synth.render.BackgroundSampler), e.g.
        # {kind: images, image_dir: debian} for crops of Debian's photos
        "texture": {"kind": "noise", "image_dir": None},
        "texture_size": 1024,  # texels per side
        "half_extent": [3.0, 5.0],  # half the side of the square, object radii
        "shadow": [0.5, 0.9],  # contact shadow strength: texels under a touching part x (1 - s)
        "shadow_softness": 0.08,  # object radii: fall-off height and blur of the shadow
        "roughness": [0.5, 1.0],
        "min_elevation_deg": 5.0,  # both cameras at least this far above the ground
    }
    conf_checks = {
        "prob": Check("float", low=0, high=1),
        **prefixed("texture.", BackgroundSampler.conf_checks),
        "texture_size": Check("int", low=16, high=8192),
        "half_extent": Check("range", above=0),
        "shadow": Check("range", low=0, high=1),
        "shadow_softness": Check("float", above=0),
        "roughness": Check("range", low=0, high=1),
        "min_elevation_deg": Check("float", low=0, below=90),
    }
    #: contact-shadow maps kept per mesh (their size is fixed, their scale is the plane's)
    SHADOW_SIZE = 256

    def __init__(self, conf: dict | None = None):
        self.conf = check_values(merge(self.default_conf, conf), self.conf_checks)
        # built only when used: a photo folder need not exist while the ground is off
        self._textures: BackgroundSampler | None = None
        if self.enabled:
            self._textures = BackgroundSampler(self.conf["texture"])
        self._shadows: OrderedDict[tuple, np.ndarray] = OrderedDict()

    @property
    def enabled(self) -> bool:
        return float(self.conf["prob"]) > 0

    def _shadow(self, mesh: trimesh.Trimesh, key: str, height: float, half: float) -> np.ndarray:
        # the map is made once per mesh at the widest extent and cropped to the drawn one
        widest = float(self.conf["half_extent"][1])
        cache_key = (key, len(mesh.vertices), len(mesh.faces))
        full = self._shadows.get(cache_key)
        if full is None:
            full = contact_shadow(
                mesh, height, widest, self.SHADOW_SIZE, float(self.conf["shadow_softness"])
            )
            self._shadows[cache_key] = full
            while len(self._shadows) > 4:
                self._shadows.popitem(last=False)
        self._shadows.move_to_end(cache_key)
        n = self.SHADOW_SIZE
        m = max(1, min(n, round(n * half / widest)))
        lo = (n - m) // 2
        return full[lo : lo + m, lo : lo + m]

    def sample(
        self,
        rng: np.random.Generator,
        mesh: trimesh.Trimesh,
        mesh_key: str,
        cameras: tuple[Camera, ...],
    ) -> GroundPlane | None:
        """Draw the ground of one pair: None when it is off, not drawn, or seen from below.

        Draws from ``rng`` only when :attr:`enabled`, so renders without a ground keep their
        draws (and pixels) whatever this sampler's other settings are.
        """
        if not self.enabled:
            return None
        import cv2

        c = self.conf
        wanted = rng.uniform() < float(c["prob"])
        half = float(rng.uniform(*c["half_extent"]))
        strength = float(rng.uniform(*c["shadow"]))
        roughness = float(rng.uniform(*c["roughness"]))
        size = int(c["texture_size"])
        assert self._textures is not None
        texture = self._textures.sample(rng, size, size)
        height = float(np.asarray(mesh.vertices)[:, 2].min())
        plane = GroundPlane(height, half, texture, roughness)
        if not wanted or any(
            plane.elevation_deg(cam.center) < float(c["min_elevation_deg"]) for cam in cameras
        ):
            return None
        shadow = self._shadow(mesh, mesh_key, height, half)
        shadow = cv2.resize(shadow, (size, size), interpolation=cv2.INTER_LINEAR)
        lit = 1.0 - strength * shadow[..., None]
        plane.texture = np.clip(texture.astype(np.float32) * lit + 0.5, 0, 255).astype(np.uint8)
        plane.key = f"{mesh_key}:{rng.integers(1 << 62)}"
        return plane


def ground_record(plane: GroundPlane | None) -> dict[str, Any]:
    """What a pair's manifest record says of its ground (``extra.ground``), {} without one."""
    if plane is None:
        return {}
    return {"ground": {"height": plane.height, "half_extent": plane.half_extent}}
