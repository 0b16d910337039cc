"""Offscreen rendering of one normalised mesh: RGB, depth and mask at OpenCV pixel centres.

pyrender is imported lazily inside :class:`Renderer`, because PyOpenGL fixes its platform (OSMesa
or EGL) from ``PYOPENGL_PLATFORM`` on first import; :func:`set_gl_platform` must run before.

Two facts about pyrender-maintained 1.0.1 decide the accuracy of the ground truth:

* ``IntrinsicsCamera(fx, fy, cx, cy)`` puts a point at OpenGL *window* coordinates
  ``x = fx X/Z + cx`` and ``y = H - (fy Y/Z + cy)`` (rows counted from the bottom; the read-back
  image is flipped). Window pixel centres sit at ``i + 0.5``, so the centre of OpenCV pixel
  ``(u, v)`` is at window ``(u + 0.5, H - v - 0.5)``: pyrender needs ``cx + 0.5`` and
  ``cy + 0.5``.
* With a framebuffer-capable platform (EGL) pyrender renders into a 4x multisampled buffer and
  blits depth with ``GL_NEAREST``, which keeps one sample: on Mesa EGL it is sample 0, at
  (-0.125, +0.375) px from the pixel centre (measured), so depth and coverage are off-centre.
  Depth is then taken from a second pass with ``RenderFlags.SEG``, which disables
  ``GL_MULTISAMPLE`` so that depth is rasterised at pixel centres. OSMesa has no framebuffer
  objects in pyrender: it draws single-sampled into the default buffer, so depth from the colour
  pass is already at pixel centres and one pass suffices (the RGB is not antialiased there).
  Each :class:`Renderer` verifies this on its driver once at start-up (``self_check``).

Back faces are never culled, so depth is the first surface along each ray, as for a ray caster.
pyrender's shader cache misses on every render under OSMesa (see :func:`_stable_program_cache`),
which is worked around here.
"""

from __future__ import annotations

import math
import os
import sys
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth.cameras import Camera, invert_pose
from synth.config import Check, check_values, merge

GL_PLATFORMS = ("osmesa", "egl")

# OpenCV camera axes (x right, y down, z forward) to OpenGL camera axes (x right, y up, z back).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _loaded_gl_platform() -> str | None:
    """The platform PyOpenGL already bound to ("osmesa", "egl", "glx", ...), None if not yet."""
    module = sys.modules.get("OpenGL.platform")
    platform = getattr(module, "PLATFORM", None) if module is not None else None
    if platform is None:
        return None
    name = type(platform).__name__.lower()  # e.g. OSMesaPlatform, EGLPlatform, GLXPlatform
    for known in ("osmesa", "egl", "glx", "darwin", "win32"):
        if known in name:
            return known
    return name


def set_gl_platform(platform: str = "osmesa") -> None:
    """Select the OpenGL platform for headless rendering (before pyrender/OpenGL is imported).

    Raises:
        ValueError: for a platform other than "osmesa" or "egl".
        RuntimeError: if PyOpenGL was already imported under another platform (it cannot be
            switched within a process; set the platform first thing, or use a fresh process).
    """
    platform = platform.lower()
    if platform not in GL_PLATFORMS:
        raise ValueError(f"unknown GL platform '{platform}'; choose one of {GL_PLATFORMS}")
    loaded = _loaded_gl_platform()
    if loaded is not None and loaded != platform:
        raise RuntimeError(
            f"PyOpenGL is already initialised with the '{loaded}' platform, so '{platform}' "
            "cannot be used in this process. Call synth.render.set_gl_platform() (or set "
            f"PYOPENGL_PLATFORM={platform}) before anything imports pyrender or OpenGL."
        )
    os.environ["PYOPENGL_PLATFORM"] = platform


def _load_llvm_users_first() -> None:
    """Import triton (if installed) before Mesa's libLLVM is loaded into this process.

    Mesa's software rasteriser (OSMesa / llvmpipe) brings a shared libLLVM; importing triton
    (which PyTorch does on first use of an optimizer or torch.compile) after it crashes the
    process with a segfault, while the other order works. Doing it here keeps the fix next to
    the library that causes it; it costs about half a second, once per process.
    """
    import importlib.util

    if importlib.util.find_spec("triton") is not None and _loaded_gl_platform() is None:
        try:
            import triton  # noqa: F401
        except Exception:  # noqa: BLE001 - a broken triton must not stop rendering
            pass


# ---------------------------------------------------------------------------------------------
# Lighting
# ---------------------------------------------------------------------------------------------


@dataclass
class Light:
    """One light.

    Attributes:
        kind: "directional" or "point".
        color: (3,) linear RGB in [0, 1].
        intensity: pyrender units (lux for directional, candela for point lights).
        vector: (3,) for a directional light the unit direction the light travels, for a point
            light its position (scene units).
        frame: "camera" (OpenCV camera axes, so the light moves with the view) or "world".
    """

    kind: str
    color: np.ndarray
    intensity: float
    vector: np.ndarray
    frame: str = "camera"

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise ValueError(f"light kind must be 'directional' or 'point', got '{self.kind}'")
        if self.frame not in ("camera", "world"):
            raise ValueError(f"light frame must be 'camera' or 'world', got '{self.frame}'")
        self.color = np.asarray(self.color, dtype=np.float64).reshape(3)
        self.vector = np.asarray(self.vector, dtype=np.float64).reshape(3)


@dataclass
class Lighting:
    """Ambient level plus a few lights.

    Attributes:
        ambient: (3,) ambient RGB in [0, 1] (scalars are broadcast).
        lights: the directional and point lights.
    """

    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.3))
    lights: list[Light] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ambient = np.broadcast_to(np.asarray(self.ambient, dtype=np.float64), (3,)).copy()


def default_lighting() -> Lighting:
    """Fixed lighting: moderate ambient and a headlight travelling along the optical axis."""
    return Lighting(
        ambient=np.full(3, 0.3),
        lights=[Light("directional", np.ones(3), 3.0, np.array([0.0, 0.0, 1.0]))],
    )


def _unit_in_cone(rng: np.random.Generator, max_angle_rad: float) -> np.ndarray:
    """Unit vector uniformly distributed (by area) within ``max_angle_rad`` of +z."""
    cos_t = rng.uniform(math.cos(max_angle_rad), 1.0)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t])


class LightingSampler:
    """Randomised lighting, defined relative to the camera so the visible side is lit."""

    default_conf = {
        "num_lights": [1, 3],  # inclusive range of the number of lights
        "ambient": [0.15, 0.45],  # ambient level range
        "intensity": [1.5, 4.5],  # directional intensity range; point lights are scaled
        "point_light_prob": 0.3,  # probability that a light is a point light
        "cone_deg": 60.0,  # lights travel within this angle of the viewing direction
        "color_temp_jitter": 0.15,  # warm/cool tint: red *= 1+t, blue *= 1-t, t in [-j, j]
        "point_distance": [1.5, 3.0],  # point light distance from the camera, scene units
        # dim directional lights from anywhere around the object (inclusive count range): light
        # from the room rather than one flat ambient level; [0, 0]: none
        "fill_lights": [0, 0],
        "fill_intensity": [0.2, 0.8],
        # the object's material roughness, drawn once per pair from this range (lower: sharper,
        # brighter highlights that move with the view); None keeps each mesh's own
        "roughness": None,
    }
    #: Value checks of every key (:func:`synth.config.check_values`). The ranges are drawn from
    #: with ``rng.uniform(lo, hi)``, so each must be a pair (no single number).
    conf_checks = {
        "num_lights": Check("range", of="int", low=0),
        "ambient": Check("range", low=0, high=1),  # a level of the [0, 1] ambient RGB
        "intensity": Check("range", low=0),
        "point_light_prob": Check("float", low=0, high=1),
        "cone_deg": Check("float", low=0, high=180),
        "color_temp_jitter": Check("float", low=0, below=1),
        "point_distance": Check("range", low=0),
        "fill_lights": Check("range", of="int", low=0),
        "fill_intensity": Check("range", low=0),
        "roughness": Check("range", low=0, high=1, optional=True),
    }

    def __init__(self, conf: dict | None = None):
        """Merge ``conf`` into :attr:`default_conf` and check its values.

        Raises:
            ConfigError: a key this sampler does not have, or a value :attr:`conf_checks`
                refuses (the render command checks them before any work; this covers code that
                builds a sampler directly).
        """
        self.conf = check_values(merge(self.default_conf, conf), self.conf_checks)

    def _tint(self, rng: np.random.Generator) -> np.ndarray:
        t = rng.uniform(-1.0, 1.0) * float(self.conf["color_temp_jitter"])
        color = np.array([1.0 + t, 1.0, 1.0 - t])
        return color / color.max()

    def sample(self, rng: np.random.Generator, camera: Camera) -> Lighting:
        """Draw a lighting setup for ``camera`` (lights are expressed in its frame)."""
        c = self.conf
        n = int(rng.integers(int(c["num_lights"][0]), int(c["num_lights"][1]) + 1))
        cone = math.radians(float(c["cone_deg"]))
        lights = []
        for _ in range(n):
            direction = _unit_in_cone(rng, cone)
            intensity = rng.uniform(*c["intensity"])
            if rng.uniform() < float(c["point_light_prob"]):
                # Behind the camera, offset so that the light travels along ``direction``.
                dist = rng.uniform(*c["point_distance"])
                position = -dist * direction
                # Point light intensity falls off with the squared distance to the object.
                obj_dist = float(np.linalg.norm(camera.center)) + dist
                lights.append(Light("point", self._tint(rng), intensity * obj_dist**2, position))
            else:
                lights.append(Light("directional", self._tint(rng), intensity, direction))
        ambient = np.full(3, rng.uniform(*c["ambient"])) * self._tint(rng)
        lo, hi = (int(x) for x in c["fill_lights"])
        if hi > 0:  # drawn only when asked for: other renders keep their draws
            for _ in range(int(rng.integers(lo, hi + 1))):
                direction = rng.normal(size=3)
                direction /= max(float(np.linalg.norm(direction)), 1e-12)
                intensity = rng.uniform(*c["fill_intensity"])
                lights.append(Light("directional", self._tint(rng), intensity, direction))
        return Lighting(ambient=ambient, lights=lights)

    def sample_roughness(self, rng: np.random.Generator) -> float | None:
        """The object's roughness for one pair (both views), or None (nothing drawn) to keep
        the mesh's own."""
        if self.conf["roughness"] is None:
            return None
        return float(rng.uniform(*self.conf["roughness"]))


# ---------------------------------------------------------------------------------------------
# Ground
# ---------------------------------------------------------------------------------------------


@dataclass
class GroundPlane:
    """A horizontal textured square in the object's frame (scene units, world +z up).

    Attributes:
        height: z of the plane (the object's lowest vertex).
        half_extent: half the side of the square, centred under the origin.
        texture: (S, S, 3) uint8, row 0 at world +y, column 0 at world -x (as seen from above).
        roughness: the material's roughness in [0, 1] (1: matte, lower: glossier highlights).
        key: identifies the texture, so a renderer reuses one upload for both views of a pair.
    """

    height: float
    half_extent: float
    texture: np.ndarray
    roughness: float = 0.9
    key: str = ""

    def corners(self) -> np.ndarray:
        """(4, 3) world corners, counter-clockwise seen from above (the front face is up)."""
        h, z = self.half_extent, self.height
        return np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], dtype=np.float64)

    def elevation_deg(self, camera_center: np.ndarray) -> float:
        """Elevation of a camera centre above the plane, seen from the point under the origin."""
        c = np.asarray(camera_center, dtype=np.float64)
        return math.degrees(math.atan2(c[2] - self.height, math.hypot(c[0], c[1])))

    def depth(self, camera: Camera) -> np.ndarray:
        """(H, W) float32 camera z of the plane at each pixel centre, 0 where the ray misses the
        square or meets it behind the camera."""
        T = invert_pose(camera.T_world_cam)  # world -> camera
        n_cam = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
        d_cam = float(n_cam @ (T[:3, :3] @ np.array([0.0, 0.0, self.height]) + T[:3, 3]))
        v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
        K = np.asarray(camera.K, dtype=np.float64)
        rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))  # 3 x HW
        denom = n_cam @ rays
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.abs(denom) > 1e-12, d_cam / denom, 0.0)
        world = camera.T_world_cam[:3, :3] @ (rays * z) + camera.T_world_cam[:3, 3:4]
        inside = (
            (z > 0)
            & (np.abs(world[0]) <= self.half_extent)
            & (np.abs(world[1]) <= self.half_extent)
        )
        return np.where(inside, z, 0.0).reshape(camera.height, camera.width).astype(np.float32)


@dataclass
class Clutter:
    """Textured pieces standing still in the scene beside or in front of the object.

    They are static (world frame, scene units), so both views see them where they are and their
    pixels get ground truth correspondences from depth; they are in the depth, never in the mask.

    Attributes:
        meshes: the pieces, textured, in world coordinates.
        roughness: their material's roughness in [0, 1].
        key: identifies the draw, so a renderer reuses one upload for both views of a pair.
    """

    meshes: list[trimesh.Trimesh]
    roughness: float = 0.8
    key: str = ""

    def spheres(self) -> np.ndarray:
        """(N, 4) a sphere around each piece: world centre and radius."""
        out = np.zeros((len(self.meshes), 4))
        for i, mesh in enumerate(self.meshes):
            v = np.asarray(mesh.vertices, dtype=np.float64)
            out[i, :3] = 0.5 * (v.min(0) + v.max(0))
            out[i, 3] = float(np.linalg.norm(v - out[i, :3], axis=1).max())
        return out


# ---------------------------------------------------------------------------------------------
# Renderer
# ---------------------------------------------------------------------------------------------


@dataclass
class RenderOutput:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8, object (and ground and clutter, where the view has them) over
            black.
        depth: (H, W) float32 camera z at pixel centres (scene units), 0 where there is no surface
            (the ground and the clutter are surfaces).
        mask: (H, W) bool object pixels (``depth > 0`` where the visible surface is the
            object's: off the ground, not behind a piece of clutter).
        coverage: (H, W) float32 in [0, 1], the share of each pixel the surfaces cover
            where the colour is antialiased (EGL's multisampled pass: ``rgb`` is then their
            colour times the coverage over black); None where it is not (OSMesa: ``mask`` is
            exact).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    coverage: np.ndarray | None = None


@dataclass
class _CachedMesh:
    node: Any  # pyrender.Node holding the textured mesh
    depth_node: Any | None  # double-sided untextured copy for the depth pass, if one is used
    center: np.ndarray  # (3,) centre of a sphere holding all vertices, for near/far planes
    radius: float  # its radius (1 for a normalised mesh centred at the origin)
    signature: tuple[int, int]  # (vertices, faces), to catch a key reused for another mesh
    roughness: list[float] = field(default_factory=list)  # each primitive's own

    def set_roughness(self, value: float | None) -> None:
        """Every primitive's roughness to ``value``, or back to its own with None."""
        for prim, own in zip(self.node.mesh.primitives, self.roughness):
            prim.material.roughnessFactor = own if value is None else float(value)


def _ordered_light_scene(pyrender: Any) -> type:
    """A pyrender Scene class that hands its lights to the shader in the order they were added.

    pyrender keeps light nodes in sets of Node objects, which iterate in an order of their ids:
    a different order on every render. The shader sums the lights in that order, and a float
    sum in another order rounds differently in a few pixels (measured with
    ``bench/render_determinism.py``: the same view rendered again changed one pixel by one grey
    level in about 1 of 80 views, under llvmpipe and softpipe alike). The Renderer names its
    lights ``light-000``, ``light-001``, ... so sorting by name restores the order of addition.
    """

    class OrderedLightScene(pyrender.Scene):
        @property
        def light_nodes(self) -> list:
            return sorted(super().light_nodes, key=lambda node: node.name or "")

    return OrderedLightScene


def _stable_program_cache(pyrender: Any) -> Any:
    """A pyrender shader cache whose keys do not depend on the GL context handle.

    pyrender keys compiled shaders by ``OpenGL.contextdata.getContext()``. Under OSMesa that is
    a fresh ctypes pointer object on every call (hashed by identity), so the stock cache misses
    on every render: each view recompiles its shader program (~10 ms) and leaks the old one.
    A Renderer owns exactly one context, so the context needs no place in the key.
    """
    from pyrender.shader_program import ShaderProgramCache

    class StableProgramCache(ShaderProgramCache):
        def __init__(self) -> None:
            super().__init__()
            self._by_key: dict[tuple, Any] = {}

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            key = (
                vertex_shader,
                fragment_shader,
                geometry_shader,
                tuple(sorted((defines or {}).items())),
            )
            program = self._by_key.get(key)
            if program is None:
                program = super().get_program(
                    vertex_shader, fragment_shader, geometry_shader, defines
                )
                self._by_key[key] = program
            return program

        def clear(self) -> None:
            super().clear()
            self._by_key = {}

    return StableProgramCache()


def _light_pose(direction_world: np.ndarray) -> np.ndarray:
    """4x4 pose whose -z axis (pyrender's light direction) is ``direction_world``."""
    z = -direction_world / np.linalg.norm(direction_world)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    return T


class RendererUnavailable(RuntimeError):
    """The GL platform cannot start (no EGL device, no OSMesa library)."""


def gl_start_hint(platform: str, error: BaseException) -> str:
    """What to do when ``platform`` failed to start with ``error``."""
    if platform == "egl":
        return (
            f"EGL could not start ({type(error).__name__}: {error}): no usable EGL device or "
            "driver. Render with OSMesa instead (render.platform=osmesa, the default, or "
            "--platform osmesa; CPU only), or install the GPU's EGL driver (libegl1 and the "
            "vendor's libEGL)"
        )
    return (
        f"OSMesa could not start ({type(error).__name__}: {error}). Install it (Debian: "
        "apt-get install libosmesa6, which `make setup` does) or use render.platform=egl on "
        "a machine with a GPU"
    )


class Renderer:
    """Offscreen renderer reused across many views (one per worker process).

    Args:
        width, height: image size; every camera passed to :meth:`render` must have it.
        platform: "osmesa" (CPU) or "egl" (GPU), see :func:`set_gl_platform`.
        cache_size: number of converted meshes kept resident (textures stay uploaded).
        separate_depth_pass: take depth from a non-multisampled second pass; None chooses it
            exactly when the platform renders multisampled (EGL).
        self_check: render a test plane once and verify that depth and coverage land on
            OpenCV pixel centres on this driver (a few ms; raises RuntimeError otherwise).
    """

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        platform: str = "osmesa",
        cache_size: int = 4,
        separate_depth_pass: bool | None = None,
        self_check: bool = True,
    ):
        set_gl_platform(platform)
        _load_llvm_users_first()
        import pyrender  # lazy: the platform must be chosen first

        self._pyrender = pyrender
        self.width, self.height = int(width), int(height)
        self.platform = platform.lower()
        self.cache_size = max(1, int(cache_size))
        try:
            self._offscreen = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as e:  # EGL / OSMesa raise their own types (RuntimeError, ...)
            raise RendererUnavailable(gl_start_hint(self.platform, e)) from e
        self._offscreen._renderer._program_cache = _stable_program_cache(pyrender)
        multisampled = self._offscreen._platform.supports_framebuffers()
        self.separate_depth_pass = (
            multisampled if separate_depth_pass is None else bool(separate_depth_pass)
        )
        self._scene = _ordered_light_scene(pyrender)(
            bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0] * 3
        )
        self._camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.1, zfar=10.0)
        self._camera_node = self._scene.add(self._camera, pose=np.eye(4))
        self._light_nodes: list[Any] = []
        self._cache: OrderedDict[str, _CachedMesh] = OrderedDict()
        self._ground: tuple[str, _CachedMesh] | None = None  # (ground key, its nodes)
        self._clutter: tuple[str, list[_CachedMesh]] | None = None  # (clutter key, its pieces)
        if self_check:
            self._self_check()

    # -- mesh cache ------------------------------------------------------------------------------

    def _convert(self, mesh: trimesh.Trimesh, roughness: float | None = None) -> _CachedMesh:
        pyrender = self._pyrender
        # Face colours cannot be interpolated; such meshes are drawn with flat normals.
        smooth = getattr(mesh.visual, "kind", None) != "face"
        pmesh = pyrender.Mesh.from_trimesh(mesh, smooth=smooth)
        # pyrender turns an OBJ/MTL (SimpleMaterial) into a fully metallic PBR material, which
        # renders dark; such materials describe diffuse surfaces. glTF PBR values are kept.
        diffuse = not isinstance(
            getattr(mesh.visual, "material", None), trimesh.visual.material.PBRMaterial
        )
        for prim in pmesh.primitives:
            # Opaque so that RGB and depth agree even where a texture has an alpha channel.
            prim.material.alphaMode = "OPAQUE"
            if diffuse and getattr(mesh.visual, "kind", None) == "texture":
                prim.material.metallicFactor = 0.0
            if roughness is not None:
                prim.material.roughnessFactor = float(roughness)
        node = self._scene.add(pmesh)
        depth_node = None
        if self.separate_depth_pass:
            # The SEG pass culls back faces regardless of flags: give it both windings.
            faces = np.asarray(mesh.faces)
            prim = pyrender.Primitive(
                positions=np.asarray(mesh.vertices, dtype=np.float32),
                indices=np.concatenate([faces, faces[:, ::-1]]),
                mode=pyrender.constants.GLTF.TRIANGLES,
                material=pyrender.MetallicRoughnessMaterial(alphaMode="OPAQUE"),
            )
            depth_node = self._scene.add(pyrender.Mesh([prim]))
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        center = 0.5 * (vertices.min(0) + vertices.max(0))
        radius = float(np.linalg.norm(vertices - center, axis=1).max())
        signature = (len(mesh.vertices), len(mesh.faces))
        own = [float(p.material.roughnessFactor) for p in pmesh.primitives]
        return _CachedMesh(node, depth_node, center, radius, signature, own)

    def _remove(self, entry: _CachedMesh) -> None:
        # Removing a node frees its buffers and textures at the next render.
        self._scene.remove_node(entry.node)
        if entry.depth_node is not None:
            self._scene.remove_node(entry.depth_node)

    def _evict(self, key: str) -> None:
        self._remove(self._cache.pop(key))

    def _get(self, mesh: trimesh.Trimesh, key: str) -> _CachedMesh:
        entry = self._cache.get(key)
        if entry is not None and entry.signature != (len(mesh.vertices), len(mesh.faces)):
            self._evict(key)
            entry = None
        if entry is None:
            entry = self._convert(mesh)
            self._cache[key] = entry
            while len(self._cache) > self.cache_size:
                self._evict(next(iter(self._cache)))
        self._cache.move_to_end(key)
        return entry

    def _ground_entry(self, ground: GroundPlane | None) -> _CachedMesh | None:
        """The uploaded nodes of ``ground``, kept while views share its key (both views of a
        pair); a previous ground is removed."""
        if self._ground is not None and (
            ground is None or not ground.key or ground.key != self._ground[0]
        ):
            self._remove(self._ground[1])
            self._ground = None
        if ground is None:
            return None
        if self._ground is None:
            from PIL import Image

            uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
            visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(ground.texture))
            quad = trimesh.Trimesh(ground.corners(), [[0, 1, 2], [0, 2, 3]], visual=visual,
                                   process=False)  # fmt: skip
            self._ground = (ground.key, self._convert(quad, roughness=ground.roughness))
        return self._ground[1]

    def _clutter_entries(self, clutter: Clutter | None) -> list[_CachedMesh]:
        """The uploaded pieces of ``clutter``, kept while views share its key; a previous
        draw's are removed."""
        if self._clutter is not None and (
            clutter is None or not clutter.key or clutter.key != self._clutter[0]
        ):
            for entry in self._clutter[1]:
                self._remove(entry)
            self._clutter = None
        if clutter is None:
            return []
        if self._clutter is None:
            pieces = [self._convert(m, roughness=clutter.roughness) for m in clutter.meshes]
            self._clutter = (clutter.key, pieces)
        return self._clutter[1]

    # -- per view state --------------------------------------------------------------------------

    def _set_camera(
        self,
        camera: Camera,
        center: np.ndarray,
        radius: float,
        ground: GroundPlane | None = None,
        clutter: Clutter | None = None,
    ) -> None:
        K = np.asarray(camera.K, dtype=np.float64)
        if abs(K[0, 1]) > 1e-12:
            raise ValueError("pyrender cannot render a camera with skew (K[0, 1] != 0)")
        cam = self._camera
        cam.fx, cam.fy = K[0, 0], K[1, 1]
        # OpenCV pixel centres (integers) to OpenGL window pixel centres (+0.5), see module doc.
        cam.cx, cam.cy = K[0, 2] + 0.5, K[1, 2] + 0.5
        # Tight planes around the bounding sphere keep the 24-bit depth buffer precise.
        z_center = float((invert_pose(camera.T_world_cam) @ np.append(center, 1.0))[2])
        margin = 1e-3 * radius
        far = max(z_center + radius + margin, 2.0 * margin)
        near = z_center - radius - margin
        if ground is not None:
            corners_cam = invert_pose(camera.T_world_cam) @ np.c_[ground.corners(), np.ones(4)].T
            far = max(far, float(corners_cam[2].max()) + margin)
            # A visible ground point is at least the camera's height above the ground away,
            # and its z is that distance times the cosine of its ray's angle to the axis.
            w, h = camera.width - 1, camera.height - 1
            corner_px = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64)
            rays = np.linalg.solve(K, corner_px.T)
            cos_edge = float((1.0 / np.linalg.norm(rays, axis=0)).min())
            height = abs(float(camera.T_world_cam[2, 3]) - ground.height)
            near = min(near, 0.99 * height * cos_edge)
        if clutter is not None and clutter.meshes:
            spheres = clutter.spheres()
            world = np.c_[spheres[:, :3], np.ones(len(spheres))].T
            z = (invert_pose(camera.T_world_cam) @ world)[2]
            ahead = z + spheres[:, 3] > 0  # pieces behind the camera are never drawn
            if ahead.any():
                far = max(far, float((z + spheres[:, 3])[ahead].max()) + margin)
                near = min(near, float((z - spheres[:, 3])[ahead].min()) - margin)
        near = max(near, 1e-4 * far)
        cam.znear = min(cam.znear, near)  # pyrender checks znear < zfar on every assignment
        cam.zfar = far
        cam.znear = near
        self._scene.set_pose(self._camera_node, camera.T_world_cam @ _CV_TO_GL)

    def _set_lights(self, lighting: Lighting, camera: Camera) -> None:
        pyrender = self._pyrender
        for node in self._light_nodes:
            self._scene.remove_node(node)
        self._light_nodes = []
        self._scene.ambient_light = lighting.ambient
        R, c = camera.T_world_cam[:3, :3], camera.T_world_cam[:3, 3]
        for light in lighting.lights:
            if light.kind == "directional":
                d = R @ light.vector if light.frame == "camera" else light.vector
                obj = pyrender.DirectionalLight(color=light.color, intensity=light.intensity)
                pose = _light_pose(d)
            else:
                p = R @ light.vector + c if light.frame == "camera" else light.vector
                obj = pyrender.PointLight(color=light.color, intensity=light.intensity)
                pose = np.eye(4)
                pose[:3, 3] = p
            name = f"light-{len(self._light_nodes):03d}"  # the order _ordered_light_scene sorts by
            self._light_nodes.append(self._scene.add(obj, name=name, pose=pose))

    def _show_only(self, *nodes: Any) -> None:
        entries = list(self._cache.values()) + ([self._ground[1]] if self._ground else [])
        entries += self._clutter[1] if self._clutter else []
        for entry in entries:
            entry.node.mesh.is_visible = False
            if entry.depth_node is not None:
                entry.depth_node.mesh.is_visible = False
        for node in nodes:
            node.mesh.is_visible = True

    def _render_entry(
        self,
        entry: _CachedMesh,
        camera: Camera,
        lighting: Lighting | None,
        ground: GroundPlane | None = None,
        roughness: float | None = None,
        clutter: Clutter | None = None,
    ) -> RenderOutput:
        flags = self._pyrender.RenderFlags
        floor = self._ground_entry(ground)
        pieces = self._clutter_entries(clutter)
        entry.set_roughness(roughness)
        self._set_camera(camera, entry.center, entry.radius, ground, clutter)
        self._set_lights(lighting or default_lighting(), camera)
        scenery = ([floor] if floor else []) + pieces
        self._show_only(entry.node, *(e.node for e in scenery))
        # A multisampled pass (a depth node exists for it) blends the silhouette with the clear
        # colour; its alpha is the coverage that composites it over a background without a rim.
        msaa = entry.depth_node is not None
        color_flags = flags.SKIP_CULL_FACES | (flags.RGBA if msaa else flags.NONE)
        rgb, depth = self._offscreen.render(self._scene, color_flags)
        coverage = None
        if rgb.shape[-1] == 4:
            coverage = np.ascontiguousarray(rgb[..., 3], dtype=np.float32) / 255.0
            rgb = rgb[..., :3]
        if msaa:
            depth = self._depth_pass([entry.depth_node] + [e.depth_node for e in scenery])
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        mask = depth > 0
        if ground is not None:
            # off the ground: nearer than the plane by more than the depth buffer's precision
            # (about 1e-7 relative here; object points closer to the plane count as ground)
            plane = ground.depth(camera)
            mask &= (plane <= 0) | (depth < plane * (1.0 - 2e-5))
        if pieces:
            # the object's own depth: where a piece is nearer, the pixel is the piece's
            if msaa:
                alone = self._depth_pass([entry.depth_node])
            else:
                self._show_only(entry.node)
                alone = self._offscreen.render(
                    self._scene, flags.DEPTH_ONLY | flags.SKIP_CULL_FACES
                )
            alone = np.asarray(alone, dtype=np.float32)
            mask &= (alone > 0) & (depth >= alone * (1.0 - 2e-5))
        return RenderOutput(
            rgb=np.ascontiguousarray(rgb), depth=depth, mask=mask, coverage=coverage
        )

    def _depth_pass(self, depth_nodes: list[Any]) -> np.ndarray:
        """Depth of ``depth_nodes`` alone, rasterised at pixel centres (no multisampling)."""
        self._show_only(*depth_nodes)
        _, depth = self._offscreen.render(
            self._scene,
            self._pyrender.RenderFlags.SEG,
            seg_node_map={n: (255, 255, 255) for n in depth_nodes},
        )
        return depth

    def _self_check(self) -> None:
        """Verify on this GL driver that depth and coverage are sampled at OpenCV pixel centres.

        Renders a steep plane with a slanted edge and compares with closed-form ray casting.
        Depth taken at a multisample position instead of the centre (up to 0.375 px away) is
        off by ~1e-3 relative on this plane and moves the edge; both are caught.

        Raises:
            RuntimeError: when the driver does not render as assumed; the ground truth would be
                wrong by a fraction of a pixel.
        """
        import trimesh

        W, H = self.width, self.height
        f = 0.5 * W / math.tan(math.radians(25.0))
        K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
        # A steep plane through (0, 0, 3) in camera coordinates (~60 degrees from fronto-parallel,
        # its depth changing along both image axes); the camera sits at z = -3 in the world, so
        # the plane passes through the world origin.
        p0 = np.array([0.0, 0.0, 3.0])
        n = np.array([0.75, 0.45, -0.5]) / np.linalg.norm([0.75, 0.45, -0.5])
        e_x = np.cross([0.0, 1.0, 0.0], n)
        e_x /= np.linalg.norm(e_x)
        e_y = np.cross(n, e_x)
        # In-plane quad, its right edge slanted so that it crosses pixels at all sub-pixel phases.
        corners = [(-0.9, -0.9), (0.25, -0.9), (0.35, 0.9), (-0.9, 0.9)]
        verts = np.array([a * e_x + b * e_y for a, b in corners])  # world = camera - p0
        quad = trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False)
        entry = self._convert(quad)
        try:
            pose = np.eye(4)
            pose[:3, 3] = -p0
            out = self._render_entry(entry, Camera(K, pose, W, H), None)
        finally:
            self._remove(entry)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], axis=-1)
        z = (n @ p0) / (rays @ n)
        local = rays * z[..., None] - p0
        a, b = local @ e_x, local @ e_y
        # Right edge from (0.25, -0.9) to (0.35, 0.9): a <= 0.25 + (b + 0.9) * 0.1 / 1.8.
        inside = (a >= -0.9) & (b >= -0.9) & (b <= 0.9) & (a <= 0.25 + (b + 0.9) * 0.1 / 1.8)
        both = inside & out.mask
        rel = np.abs(out.depth[both] - z[both]) / z[both]
        edge_rows = max(1, int(np.any(inside, axis=1).sum()))
        mismatched = int((inside != out.mask).sum())
        if not both.any() or np.median(rel) > 1e-5 or mismatched > 0.05 * edge_rows:
            raise RuntimeError(
                f"GL self-check failed on platform '{self.platform}': rendered depth/coverage is "
                f"not sampled at pixel centres (median relative depth error "
                f"{np.median(rel) if both.any() else float('nan'):.2e}, {mismatched} pixels "
                "differ from the analytic coverage). Ground truth would be off by a fraction "
                "of a pixel; try separate_depth_pass=True or the other platform."
            )

    # -- public ----------------------------------------------------------------------------------

    def render(
        self,
        mesh: trimesh.Trimesh,
        mesh_key: str,
        camera: Camera,
        lighting: Lighting | None = None,
        ground: GroundPlane | None = None,
        roughness: float | None = None,
        clutter: Clutter | None = None,
    ) -> RenderOutput:
        """Render one view of a mesh normalised to bounding radius 1 around the origin.

        Args:
            mesh: the object (TextureVisuals or ColorVisuals).
            mesh_key: cache key; views of the same key reuse the converted, uploaded mesh.
            camera: the view; its size must equal the renderer's.
            lighting: None for :func:`default_lighting`.
            ground: a ground plane under the object (:mod:`synth.ground`), in the depth and the
                colour but not the mask; views of one ground key reuse its upload.
            roughness: the object's material roughness in [0, 1] for this view (None: its own).
            clutter: pieces standing beside or in front of the object (:mod:`synth.clutter`), in
                the depth and the colour but not the mask; views of one key reuse its upload.
        """
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(
                f"camera is {camera.width}x{camera.height} but the renderer is "
                f"{self.width}x{self.height}; use one Renderer per image size"
            )
        entry = self._get(mesh, mesh_key)
        return self._render_entry(entry, camera, lighting, ground, roughness, clutter)

    def close(self) -> None:
        """Free the GL context and everything uploaded to it."""
        if self._offscreen is not None:
            self._offscreen.delete()
            self._offscreen = None
            self._cache.clear()
            self._ground = None
            self._clutter = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Backgrounds
# ---------------------------------------------------------------------------------------------

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


class BackgroundSampler:
    """Backgrounds to composite behind the object.

    kind: "black", "white", "noise" (multi-scale smooth noise) or "images" (random crops of the
    images in ``image_dir``, resized to the output size). ``image_dir: debian`` takes the photos
    of Debian's wallpaper packages (:mod:`synth.photos`, ``make pretrain-data``).
    """

    #: Debian's wallpapers are shrunk to this longer side once and kept decoded (5120 px ones
    #: took longer to decode than a view takes to render); a folder's images up to it are kept
    MAX_SIDE = 1600

    default_conf = {"kind": "black", "image_dir": None}
    KINDS = ("black", "white", "noise", "images")
    conf_checks = {"kind": Check("str", choices=KINDS), "image_dir": Check("str", optional=True)}

    def __init__(self, conf: dict | None = None):
        self.conf = merge(self.default_conf, conf)
        kind = self.conf["kind"]
        if kind not in self.KINDS:
            raise ValueError(f"background kind '{kind}' is unknown; choose one of {self.KINDS}")
        self.images: list[Path] = []
        self._decoded: dict[Path, np.ndarray] = {}
        if kind == "images":
            if not self.conf["image_dir"]:
                raise ValueError("background kind 'images' needs image_dir")
            if self.conf["image_dir"] == "debian":
                from synth.photos import debian_photos

                self.images = debian_photos(strict=True)
                return
            folder = Path(self.conf["image_dir"]).expanduser()
            if not folder.is_dir():
                raise FileNotFoundError(f"background image_dir {folder} does not exist")
            self.images = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.images:
                raise FileNotFoundError(
                    f"background image_dir {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})"
                )

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        """(height, width, 3) uint8 background."""
        kind = self.conf["kind"]
        if kind == "black":
            return np.zeros((height, width, 3), dtype=np.uint8)
        if kind == "white":
            return np.full((height, width, 3), 255, dtype=np.uint8)
        if kind == "noise":
            return self._noise(rng, height, width)
        return self._image_crop(rng, height, width)

    @staticmethod
    def _noise(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        import cv2

        out = np.zeros((height, width, 3), dtype=np.float32)
        # Octaves of upsampled random grids: blotches of several sizes, like cluttered texture.
        for cells, weight in ((4, 0.5), (16, 0.3), (64, 0.2)):
            grid = rng.uniform(0.0, 1.0, size=(cells, max(1, cells * width // height), 3))
            out += weight * cv2.resize(
                grid.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC
            )
        return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def _image_crop(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        import cv2

        path = self.images[int(rng.integers(len(self.images)))]
        img = self._decoded.get(path)
        if img is None:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise OSError(f"could not read background image {path}")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            scale = self.MAX_SIDE / max(img.shape[:2])
            if scale < 1 and self.conf["image_dir"] == "debian":
                # only the Debian corpus: a folder's crops stay those of its images as they are
                size = (round(img.shape[1] * scale), round(img.shape[0] * scale))
                img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
                scale = 1.0
            if scale >= 1:  # kept decoded where small enough
                self._decoded[path] = img
        h, w = img.shape[:2]
        # Largest crop with the output aspect ratio, scaled down by a random factor.
        scale = min(h / height, w / width) * rng.uniform(0.5, 1.0)
        ch, cw = max(1, int(round(height * scale))), max(1, int(round(width * scale)))
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        interp = cv2.INTER_AREA if ch > height else cv2.INTER_LINEAR
        return cv2.resize(crop, (width, height), interpolation=interp)


def over_background(view: RenderOutput, background: np.ndarray) -> np.ndarray:
    """A rendered view over ``background`` ((H, W, 3) uint8): where it hit a surface (object or
    ground), or where its colour is antialiased by its coverage (``rgb`` already holds colour x
    coverage), so the silhouette blends into the background instead of keeping a dark rim from
    the black clear."""
    if view.coverage is None:
        return composite(view.rgb, view.depth > 0, background)
    if view.rgb.shape != background.shape:
        raise ValueError(f"shapes differ: rgb {view.rgb.shape}, background {background.shape}")
    rest = 1.0 - np.clip(view.coverage, 0.0, 1.0)[..., None]
    out = view.rgb.astype(np.float32) + rest * background.astype(np.float32)
    return np.clip(out + 0.5, 0.0, 255.0).astype(np.uint8)


def composite(rgb: np.ndarray, mask: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Object over background.

    Args:
        rgb: (H, W, 3) uint8 render over black.
        mask: (H, W) bool object pixels, or float alpha in [0, 1].
        background: (H, W, 3) uint8.

    Returns:
        (H, W, 3) uint8.
    """
    if rgb.shape != background.shape or rgb.shape[:2] != mask.shape:
        raise ValueError(
            f"shapes differ: rgb {rgb.shape}, mask {mask.shape}, background {background.shape}"
        )
    if mask.dtype == bool:
        return np.where(mask[..., None], rgb, background)
    alpha = np.clip(mask.astype(np.float32), 0.0, 1.0)[..., None]
    out = alpha * rgb.astype(np.float32) + (1.0 - alpha) * background.astype(np.float32)
    return (out + 0.5).astype(np.uint8)
