"""Scan a folder of target-domain meshes and load one object, centred and scaled to radius 1.

Supported layouts (``MeshRecord.layout``):

- ``"ycb"``: ``<obj>/google_16k/textured.obj`` (or ``google_64k``, ``google_512k``, ``poisson``,
  ``tsdf``; the first present wins) or a flat ``<obj>/textured.obj`` with ``texture_map.*``
  beside, each with ``textured.mtl``. Metric.
- ``"gso"``: ``<obj>/model.obj`` + ``texture.png`` beside and no MTL; the texture is attached to
  the OBJ's UVs here. Metric.
- ``"gso_fuel"``: Gazebo Fuel GSO: ``<obj>/meshes/model.obj``,
  ``<obj>/materials/textures/texture.png``, category from ``<obj>/metadata.pbtxt``. Metric.
- ``"gltf"`` (``.glb``/``.gltf``, every mesh of the scene merged into one): metric, and turned
  from glTF's +Y up to the +Z up that the cameras assume (+90 degrees about x).
- ``"ply"`` (vertex colours or a texture), ``"obj"`` (OBJ + MTL + texture, or vertex colours).

All but glTF keep the file's axes, so their +Z is up in the renders (as it is for YCB and GSO).

A folder holding a mesh file is one object (the scan does not descend into it); where a folder
holds mesh files with several different stems and no known layout, each file is its own "loose"
object whose id is its path without suffix, as are mesh files directly in the scan root (the
root is always descended into). One object in several formats (same stem) is loaded from the
first of OBJ, GLB, GLTF, PLY. Hidden folders and ones starting with ``__`` are skipped.

Categories: ``categories.csv`` (given, or found in the root) wins; then the layout's own
(YCB: the object folder name; GSO Fuel: ``metadata.pbtxt``); else the name of the folder that
holds the object, or the object's own name when it sits directly in the root.

Everything here is numpy/trimesh: no torch.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import logging
import math
import os
import re
import unicodedata
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply")
#: When a folder holds one object in several formats, the first of these wins.
_FORMAT_PREFERENCE = {s: i for i, s in enumerate(MESH_SUFFIXES)}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: YCB sub-folders holding ``textured.obj``, best first.
YCB_SUBDIRS = ("google_16k", "google_64k", "google_512k", "poisson", "tsdf")
#: Layouts whose files are in metres: YCB and GSO by their datasets, glTF by its specification.
METRIC_LAYOUTS = ("ycb", "gso", "gso_fuel", "gltf")
#: Rotation of +90 degrees about x taking glTF's +Y up to the +Z up of the cameras (glTF's +Z,
#: its front, becomes -Y); applied to every gltf/glb mesh as it is loaded.
_GLTF_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CATEGORIES_CSV = "categories.csv"
#: Bytes read from the top of an OBJ while scanning to find its ``mtllib`` lines.
_OBJ_HEAD_BYTES = 1 << 16
#: Largest side of a texture atlas built when merging differently textured parts (GL limits).
_MAX_ATLAS_SIDE = 8192
#: Vertex normals of split vertices (UV seams) are averaged over all faces at the same position
#: unless that bends them by more than this: then the split is a crease and is kept.
_CREASE_COS = math.cos(math.radians(45.0))


@dataclass(frozen=True)
class MeshRecord:
    """One object found by :func:`scan_meshes`.

    Attributes:
        mesh_id: stable id: the object's folder relative to the scan root, ``/``-joined (for a
            loose file: its relative path without suffix).
        category: from ``categories.csv``, else the layout's metadata, else the parent folder.
        path: the mesh file.
        texture: the texture image where the layout names it, else None.
        layout: ``"ycb" | "gso" | "gso_fuel" | "gltf" | "ply" | "obj"``.
    """

    mesh_id: str
    category: str
    path: Path
    texture: Path | None
    layout: str


@dataclass
class LoadedMesh:
    """A loaded, normalised object.

    Attributes:
        record: where it came from.
        mesh: one Trimesh in scene units: centred on its bounding-sphere centre, bounding
            radius 1, vertex normals set. ``mesh.visual`` is either ``TextureVisuals`` with
            ``uv`` (V x 2, OpenGL convention: v = 0 at the image bottom) and a
            ``SimpleMaterial`` whose ``image`` is an RGB PIL image (diffuse white), or
            ``ColorVisuals`` with ``vertex_colors`` (V x 4 uint8 RGBA).
        center: (3,) bounding-sphere centre in the file's units (for glTF in the file's axes
            turned to +Z up, as the mesh is).
        scale: original units per scene unit (the original bounding radius).
        units: ``"m"`` where the layout is known to be metric (YCB, GSO, glTF), else None.
    """

    record: MeshRecord
    mesh: trimesh.Trimesh
    center: np.ndarray
    scale: float
    units: str | None


class MeshError(Exception):
    """A mesh that cannot be used, saying which object, what is wrong and how to fix it."""

    def __init__(self, mesh_id: str, path: str | Path, problem: str, fix: str):
        self.mesh_id = mesh_id
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        super().__init__(f"{mesh_id} ({path}): {problem}. Fix: {fix}")

    def __reduce__(self):
        # Keyword-style __init__ would break unpickling in worker pools otherwise.
        return (MeshError, (self.mesh_id, str(self.path), self.problem, self.fix))


# --------------------------------------------------------------------------------------------
# Scanning
# --------------------------------------------------------------------------------------------


def scan_meshes(root: str | Path, categories_csv: str | Path | None = None) -> list[MeshRecord]:
    """Find every object under ``root`` (recursively), sorted by ``mesh_id``.

    Args:
        root: folder to scan.
        categories_csv: optional CSV with columns ``mesh_id,category`` overriding categories;
            when None, ``root/categories.csv`` is used if it exists.

    Returns:
        The records; ``[]`` for a folder without meshes (callers decide whether that is an
        error). Nothing is loaded: bad files raise only in :func:`load_mesh`.

    Raises:
        FileNotFoundError: ``root`` (or a given ``categories_csv``) does not exist.
        NotADirectoryError: ``root`` is a file.
        MeshError: two objects would get the same id.
        ValueError: ``categories_csv`` lacks the ``mesh_id`` or ``category`` column.
    """
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(
            f"mesh folder {root} does not exist. Fix: pass the folder that holds your meshes "
            "(OBJ, GLB/GLTF, PLY; YCB and GSO layouts are recognised)"
        )
    if not root.is_dir():
        raise NotADirectoryError(f"mesh folder {root} is a file. Fix: pass its parent folder")

    records: list[MeshRecord] = []
    _scan_dir(root, root, records, visited=set())

    by_id: dict[str, MeshRecord] = {}
    for rec in records:
        if rec.mesh_id in by_id:
            raise MeshError(
                rec.mesh_id,
                rec.path,
                f"two objects get this id (the other is {by_id[rec.mesh_id].path})",
                "rename one of them (a loose file and a folder of the same name clash)",
            )
        by_id[rec.mesh_id] = rec

    if categories_csv is None and (root / CATEGORIES_CSV).is_file():
        categories_csv = root / CATEGORIES_CSV
    if categories_csv is not None:
        overrides = read_categories_csv(categories_csv)
        unknown = sorted(set(overrides) - set(by_id))
        if unknown:
            warnings.warn(
                f"{categories_csv}: {len(unknown)} mesh_id(s) match no object under {root}, "
                f"e.g. {unknown[:3]}; ids are folder paths relative to the scan root, e.g. "
                f"{sorted(by_id)[:2]}",
                stacklevel=2,
            )
        for mesh_id, category in overrides.items():
            if mesh_id in by_id:
                by_id[mesh_id] = _replace_category(by_id[mesh_id], category)

    return [by_id[k] for k in sorted(by_id)]


def read_categories_csv(path: str | Path) -> dict[str, str]:
    """``{mesh_id: category}`` from a CSV with a ``mesh_id,category`` header (other columns and
    blank lines are ignored)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"categories file {path} does not exist")
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        fields = [c.strip() for c in (reader.fieldnames or [])]
        if "mesh_id" not in fields or "category" not in fields:
            raise ValueError(
                f"{path}: needs a header with columns mesh_id,category (found {fields}). Fix: "
                "make the first line 'mesh_id,category'"
            )
        out = {}
        for row in reader:
            row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
            if row.get("mesh_id") and row.get("category"):
                out[_nfc(row["mesh_id"]).strip("/")] = row["category"]
        return out


def _replace_category(rec: MeshRecord, category: str) -> MeshRecord:
    return MeshRecord(rec.mesh_id, category, rec.path, rec.texture, rec.layout)


def _nfc(s: str) -> str:
    # File names from macOS are NFD; ids must be the same string on every machine.
    return unicodedata.normalize("NFC", s)


def _rel_id(path: Path, root: Path) -> str:
    return _nfc(path.relative_to(root).as_posix())


def _default_category(mesh_id: str) -> str:
    parts = mesh_id.split("/")
    return parts[-2] if len(parts) > 1 else parts[-1]


def _scan_dir(folder: Path, root: Path, out: list[MeshRecord], visited: set) -> None:
    real = os.path.realpath(folder)
    if real in visited:  # symlink loop
        return
    visited.add(real)
    try:
        entries = sorted(folder.iterdir())
    except OSError as e:
        log.warning("skipping unreadable folder %s: %s", folder, e)
        return
    found = _detect_objects(folder, root, entries)
    out.extend(found)
    if found and folder != root:  # an object folder; loose files in the root do not stop it
        return
    for sub in entries:
        if sub.is_dir() and not sub.name.startswith((".", "__")):
            _scan_dir(sub, root, out, visited)


def _detect_objects(folder: Path, root: Path, entries: list[Path]) -> list[MeshRecord]:
    """The object(s) that ``folder`` is, or ``[]`` when it holds no mesh (then descend)."""
    obj_id = _rel_id(folder, root) if folder != root else None

    # YCB download: <obj>/google_16k/textured.obj
    for sub in YCB_SUBDIRS:
        mesh = folder / sub / "textured.obj"
        if obj_id is not None and mesh.is_file():
            return [_ycb_record(obj_id, mesh)]

    # GSO from Gazebo Fuel: <obj>/meshes/model.obj + materials/textures/texture.png
    fuel = folder / "meshes" / "model.obj"
    if obj_id is not None and fuel.is_file():
        tex = folder / "materials" / "textures" / "texture.png"
        category = _fuel_category(folder / "metadata.pbtxt") or _default_category(obj_id)
        return [MeshRecord(obj_id, category, fuel, tex if tex.is_file() else None, "gso_fuel")]

    # A dangling link or a folder named like a mesh is kept as an object so that loading it
    # fails with a message and the object is listed among the skipped ones instead of
    # vanishing from the scan.
    files = [
        p
        for p in entries
        if p.suffix.lower() in MESH_SUFFIXES and (p.is_file() or _dangling_link(p) or p.is_dir())
    ]
    if not files:
        return []
    names = {p.name: p for p in files}

    if obj_id is not None and "textured.obj" in names:
        if any((folder / f"texture_map{s}").is_file() for s in IMAGE_SUFFIXES):
            return [_ycb_record(obj_id, names["textured.obj"])]

    if obj_id is not None and "model.obj" in names and (folder / "texture.png").is_file():
        mtls = _mtllibs(_read_head(names["model.obj"]))
        if not any((folder / m).is_file() for m in mtls):
            rec = MeshRecord(
                obj_id, _default_category(obj_id), names["model.obj"], folder / "texture.png", "gso"
            )
            return [rec]

    by_stem: dict[str, list[Path]] = {}
    for p in files:
        by_stem.setdefault(p.stem, []).append(p)
    chosen = [min(ps, key=_format_rank) for ps in by_stem.values()]
    if len(chosen) == 1 and obj_id is not None:
        return [_generic_record(obj_id, chosen[0])]
    # Loose files (several meshes in one folder, or meshes directly in the root).
    return [_generic_record(_rel_id(p.with_suffix(""), root), p) for p in sorted(chosen)]


def _dangling_link(path: Path) -> bool:
    return path.is_symlink() and not path.exists()


def _format_rank(path: Path) -> int:
    return _FORMAT_PREFERENCE[path.suffix.lower()]


def _ycb_record(obj_id: str, mesh: Path) -> MeshRecord:
    tex = _single_texture(mesh)
    if tex is None:
        tex = next(
            (
                mesh.parent / f"texture_map{s}"
                for s in IMAGE_SUFFIXES
                if (mesh.parent / f"texture_map{s}").is_file()
            ),
            None,
        )
    return MeshRecord(obj_id, obj_id.split("/")[-1], mesh, tex, "ycb")


def _generic_record(mesh_id: str, path: Path) -> MeshRecord:
    suffix = path.suffix.lower()
    layout = {".glb": "gltf", ".gltf": "gltf", ".ply": "ply"}.get(suffix, "obj")
    tex = _single_texture(path) if layout == "obj" else None
    return MeshRecord(mesh_id, _default_category(mesh_id), path, tex, layout)


def _single_texture(obj_path: Path) -> Path | None:
    """The one existing ``map_Kd`` image named by the OBJ's MTL files, if there is exactly one."""
    textures = set()
    for mtl in _mtllibs(_read_head(obj_path)):
        mtl_path = obj_path.parent / mtl
        if mtl_path.is_file():
            textures.update(ref for ref in _mtl_textures(mtl_path) if ref.is_file())
    return textures.pop() if len(textures) == 1 else None


# Category in GSO metadata.pbtxt: `categories { first: "Shoe" }`; older or hand-made files use
# `annotations { key: "category" value: "Shoe" }` or `category: "Shoe"`.
_PBTXT_CATEGORY = [
    re.compile(r'\bcategories\s*\{[^{}]*?\bfirst\s*:\s*"((?:[^"\\]|\\.)*)"', re.S),
    re.compile(r'\bkey\s*:\s*"categor(?:y|ies)"\s*value\s*:\s*"((?:[^"\\]|\\.)*)"', re.S),
    re.compile(r'\bcategor(?:y|ies)\s*:\s*"((?:[^"\\]|\\.)*)"'),
]


def _fuel_category(pbtxt: Path) -> str | None:
    """First non-empty category in a GSO ``metadata.pbtxt``; None if absent or unreadable."""
    try:
        text = pbtxt.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    for pattern in _PBTXT_CATEGORY:
        for m in pattern.finditer(text):
            value = m.group(1).replace('\\"', '"').strip()
            if value:
                return value
    return None


# --------------------------------------------------------------------------------------------
# OBJ / MTL helpers
# --------------------------------------------------------------------------------------------


def _read_head(path: Path) -> str:
    try:
        with open(path, "rb") as f:
            return _decode(f.read(_OBJ_HEAD_BYTES))
    except OSError:
        return ""


def _decode(data: bytes) -> str:
    # Old exporters write Latin-1 names; trimesh would need charset_normalizer to guess.
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _mtllibs(obj_text: str) -> list[str]:
    """Material library file names referenced by an OBJ's text (relative to the OBJ)."""
    libs = []
    for m in re.finditer(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", obj_text, re.M):
        name = m.group(1).replace("\\", "/")
        # Usually one name; names with spaces are kept whole when that file exists.
        libs.append(name)
    return libs


def _mtl_textures(mtl_path: Path) -> list[Path]:
    """Diffuse texture paths (``map_Kd``) of an MTL file, resolved beside it (may not exist)."""
    try:
        text = _decode(mtl_path.read_bytes())
    except OSError:
        return []
    refs = []
    for m in re.finditer(r"^[ \t]*map_Kd[ \t]+(.+?)[ \t]*$", text, re.M | re.I):
        rest = m.group(1).replace("\\", "/")
        # Options (-s 1 1 1, -clamp on, ...) precede the file name; a path written on another
        # machine (C:/Users/..., /home/...) falls back to its file name beside the MTL, as
        # mesh tools do
        last = rest.split()[-1]
        candidates = [mtl_path.parent / rest, mtl_path.parent / last]
        if "/" in last:
            candidates.append(mtl_path.parent / last.rsplit("/", 1)[-1])
        refs.append(next((c for c in candidates if c.is_file()), candidates[1]))
    return refs


def _missing_material_files(obj_path: Path, obj_text: str) -> list[str]:
    """Human-readable problems with an OBJ's MTL files and their textures (empty: all there)."""
    problems = []
    if not _mtllibs(obj_text):
        problems.append("it names no material library (no 'mtllib' line)")
    for mtl in _mtllibs(obj_text):
        mtl_path = obj_path.parent / mtl
        if not mtl_path.is_file():
            problems.append(f"its material library '{mtl}' is missing")
            continue
        for tex in _mtl_textures(mtl_path):
            if not tex.is_file():
                hint = _case_hint(tex)
                problems.append(f"'{mtl}' names texture '{tex.name}' which is missing{hint}")
    return problems


def _case_hint(path: Path) -> str:
    if path.parent.is_dir():
        for p in path.parent.iterdir():
            if p.name.lower() == path.name.lower():
                return f" (there is '{p.name}': names are case-sensitive)"
    return ""


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


@dataclass
class _Part:
    """One mesh of a file, in file units, with its own visual data (before merging)."""

    vertices: np.ndarray  # V x 3 float64
    faces: np.ndarray  # F x 3 int64
    normals: np.ndarray | None  # V x 3 from the file, or None
    uv: np.ndarray | None = None  # V x 2
    image: Image.Image | None = None  # RGB
    colors: np.ndarray | None = None  # V x 4 uint8
    flat: np.ndarray | None = None  # (4,) uint8: a plain material colour


def load_mesh(record: MeshRecord) -> LoadedMesh:
    """Load one object and normalise it to scene units (see :class:`LoadedMesh`).

    Raises:
        MeshError: unreadable or corrupt file, no faces, non-finite vertices, no UVs and no
            vertex colours, UVs whose texture image is missing or unreadable; any other error
            of the decoders too, so that callers skip the object instead of stopping.
    """
    path = Path(record.path)

    def fail(problem: str, fix: str) -> MeshError:
        return MeshError(record.mesh_id, path, problem, fix)

    try:
        return _load_mesh(record, path, fail)
    except MeshError:
        raise
    except Exception as e:  # a decoder error that the checks below did not anticipate
        raise fail(
            f"cannot load it ({type(e).__name__}: {e})", "re-export or re-download the mesh"
        ) from e


def _load_mesh(record: MeshRecord, path: Path, fail) -> LoadedMesh:

    if _dangling_link(path):
        raise fail(
            f"the mesh file is a symbolic link to {os.readlink(path)}, which does not exist",
            "point the link at the real file or copy the file in its place",
        )
    if path.is_dir():
        raise fail(
            "the mesh file is a folder",
            "put the mesh file itself at this path (an unpacked archive may have nested it)",
        )
    if not path.is_file():
        raise fail(
            "the mesh file does not exist (it was moved or deleted after the folder was scanned)",
            "put the file back, or re-run the command so that the folder is scanned again",
        )
    obj_text = None
    if path.suffix.lower() == ".obj":
        try:
            obj_text = _decode(path.read_bytes())
        except OSError as e:
            raise fail(f"cannot read the file ({e})", "check the file permissions") from e
    if obj_text is not None and not _looks_like_obj(obj_text):
        raise fail(
            "the file is not an OBJ file (no vertex 'v' or face 'f' lines; it looks like "
            "binary data or another format)",
            "re-export or re-download it as a Wavefront OBJ",
        )
    scene = _read_scene(path, obj_text, record.layout, fail)
    # trimesh reads MTL textures from bytes, so their images do not know their file name.
    texture = record.texture or (_single_texture(path) if obj_text is not None else None)
    parts = _scene_parts(scene, fail, texture.name if texture is not None else None)

    if record.layout in ("gso", "gso_fuel"):
        tex = record.texture
        if tex is None or not Path(tex).is_file():
            where = "texture.png beside model.obj"
            if record.layout == "gso_fuel":
                where = "materials/textures/texture.png"
            raise fail(
                "the GSO texture image is missing",
                f"put the object's {where} back (it ships with every GSO object)",
            )
        image = _open_image(Path(tex), fail)
        for p in parts:
            if p.uv is not None:
                _set_texture(p, image)
    elif obj_text is not None and any(p.uv is not None for p in parts):
        # trimesh stands in a blank image for a missing MTL; check the files named instead.
        problems = _missing_material_files(path, obj_text)
        if problems:
            raise fail(
                "the OBJ has UVs but no texture image: " + "; ".join(problems),
                "put the MTL and the image it names (map_Kd) beside the OBJ, or fix the names "
                "in the MTL (for a GSO object put texture.png beside model.obj and drop the MTL)",
            )
        # trimesh may not parse every map_Kd option; attach a texture the MTL clearly names.
        tex = record.texture or _single_texture(path)
        if tex is not None:
            image = _open_image(Path(tex), fail)
            for p in parts:
                if p.uv is not None and p.image is None:
                    _set_texture(p, image)

    _check_geometry(parts, fail)
    mesh = _merge(parts, fail)

    vertices = mesh.vertices
    normals = mesh.vertex_normals  # from _merge; uniform scaling leaves normals unchanged
    if record.layout == "gltf":
        # glTF is +Y up, the cameras take world +Z as up (elevation, roll): turned, an upright
        # glTF object stands upright in the renders instead of lying on its side.
        vertices, normals = vertices @ _GLTF_TO_Z_UP.T, normals @ _GLTF_TO_Z_UP.T
    center = _bounding_sphere_center(vertices)
    radius = float(np.linalg.norm(vertices - center, axis=1).max())
    if not radius > 0:
        raise fail("all vertices are at one point", "export the real geometry")
    mesh.vertices = (vertices - center) / radius
    mesh.vertex_normals = normals
    units = "m" if record.layout in METRIC_LAYOUTS else None
    return LoadedMesh(record, mesh, np.asarray(center, np.float64), radius, units)


def _read_scene(path: Path, obj_text: str | None, layout: str, fail) -> trimesh.Scene:
    kwargs = {"process": False}
    try:
        if obj_text is not None:
            kwargs["skip_materials"] = layout in ("gso", "gso_fuel")  # their MTL is absent/wrong
            return trimesh.load_scene(
                io.BytesIO(obj_text.encode("utf-8")),
                file_type="obj",
                resolver=trimesh.resolvers.FilePathResolver(str(path)),
                **kwargs,
            )
        return trimesh.load_scene(str(path), **kwargs)
    except Exception as e:  # trimesh raises anything from KeyError to struct.error on bad data
        raise fail(
            f"cannot read the file, it is corrupt or not a {path.suffix.lstrip('.').upper()} "
            f"file ({type(e).__name__}: {e})",
            "re-export or re-download it",
        ) from e


def _looks_like_obj(obj_text: str) -> bool:
    """Whether the text has an OBJ vertex line (a point cloud OBJ has one and no faces)."""
    return re.search(r"^[ \t]*v[ \t]+[-+.\d]", obj_text, re.M) is not None


def _scene_parts(scene: trimesh.Scene, fail, texture_name: str | None = None) -> list[_Part]:
    """Every triangle mesh in the scene, with its node transform applied."""
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        parts.append(_to_part(geom, np.asarray(transform, np.float64), fail, texture_name))
    return parts


def _to_part(
    geom: trimesh.Trimesh, transform: np.ndarray, fail, texture_name: str | None = None
) -> _Part:
    vertices = np.asarray(geom.vertices, np.float64)
    faces = np.asarray(geom.faces, np.int64)
    normals = None
    if "vertex_normals" in geom._cache:  # normals read from the file (not computed)
        normals = np.asarray(geom._cache["vertex_normals"], np.float64)
        if normals.shape != vertices.shape:
            normals = None
    if not np.allclose(transform, np.eye(4)):
        vertices = trimesh.transform_points(vertices, transform)
        if normals is not None:
            normals = normals @ np.linalg.inv(transform[:3, :3])  # inverse transpose, row vectors
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring node flips the winding
            faces = faces[:, ::-1]
    part = _Part(vertices, faces, normals)

    visual = geom.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        uv = visual.uv
        if uv is not None and len(uv) == len(vertices):
            part.uv = np.asarray(uv, np.float64)[:, :2]
            image = _material_image(material)
            if image is not None:
                _set_texture(part, _decoded_texture(image, material, fail, texture_name))
        if part.image is None and part.flat is None and material is not None:
            part.flat = _material_color(material)
    elif isinstance(visual, trimesh.visual.ColorVisuals):
        if visual.kind == "vertex":
            part.colors = np.asarray(visual.vertex_colors, np.uint8)
        elif visual.kind == "face":
            # Face colours become vertex colours of unshared vertices: exact, no blending.
            fc = np.asarray(visual.face_colors, np.uint8)
            corner = part.faces.reshape(-1)
            part.vertices = part.vertices[corner]
            if part.normals is not None:
                part.normals = part.normals[corner]
            part.faces = np.arange(len(corner), dtype=np.int64).reshape(-1, 3)
            part.colors = np.repeat(fc, 3, axis=0)
    return part


def _set_texture(part: _Part, image: Image.Image) -> None:
    """Give ``part`` its RGB texture; a one-colour image (e.g. trimesh's stand-in for a
    missing material) carries no texture and counts as a plain colour."""
    extrema = image.getextrema()
    if all(lo == hi for lo, hi in extrema):
        part.image, part.flat = None, np.array([*(lo for lo, _ in extrema), 255], np.uint8)
    else:
        part.image, part.flat = image, None


def _material_image(material) -> Image.Image | None:
    if material is None:
        return None
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if isinstance(image, np.ndarray):
        image = Image.fromarray(image)
    return image if isinstance(image, Image.Image) else None


def rgb8(image: Image.Image) -> Image.Image:
    """``image`` of any PIL mode as 8-bit RGB: 16-bit and 32-bit integer greys scaled by their
    range (PIL's own convert clips them at 255: a white object), float greys from [0, 1] or
    their range, alpha dropped (the colour under it kept), palette, CMYK and others by PIL."""
    mode = image.mode
    if mode.startswith("I") or mode == "F":
        arr = np.asarray(image, np.float64)
        if mode.startswith("I;16") or (mode == "I" and arr.max(initial=0) > 255):
            top = 65535.0 if arr.max(initial=0) <= 65535 else float(arr.max())
        elif mode == "F" and arr.max(initial=0) <= 1.0:
            top = 1.0
        else:
            top = 255.0 if arr.max(initial=0) <= 255 else float(arr.max())
        grey = np.clip(arr / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return Image.fromarray(grey, "L").convert("RGB")
    if mode in ("P", "PA") and "transparency" in image.info or mode in ("PA", "LA", "La"):
        image = image.convert("RGBA")
    return image.convert("RGB")


def _texture_rgb(image: Image.Image, material) -> Image.Image:
    """The texture as an RGB image, with a glTF ``baseColorFactor`` (a tint) multiplied in."""
    rgb = rgb8(image)
    factor = getattr(material, "baseColorFactor", None)
    if factor is not None:
        f = np.asarray(factor, np.float64)[:3]
        f = f / 255.0 if f.max() > 1.0 else f
        if not np.allclose(f, 1.0):
            arr = np.asarray(rgb, np.float64) * f
            rgb = Image.fromarray(np.clip(arr + 0.5, 0, 255).astype(np.uint8))
    return rgb


def _decoded_texture(
    image: Image.Image, material, fail, texture_name: str | None = None
) -> Image.Image:
    """:func:`_texture_rgb` of a material image, which trimesh opens lazily: a truncated or
    corrupt file only fails when its pixels are decoded here, so name the file."""
    try:
        return _texture_rgb(image, material)
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError, zlib.error, ...
        name = Path(getattr(image, "filename", "") or "").name or texture_name
        name = name or "(embedded in the mesh)"
        raise fail(
            f"cannot decode texture image {name} ({type(e).__name__}: {e})",
            "re-export or re-download the texture",
        ) from e


def _material_color(material) -> np.ndarray:
    try:
        color = np.asarray(material.main_color, np.float64).reshape(-1)
    except Exception:
        color = np.array([128, 128, 128, 255.0])
    if color.max() <= 1.0:
        color = color * 255.0
    out = np.full(4, 255, np.uint8)
    out[: min(4, len(color))] = np.clip(color[:4], 0, 255).astype(np.uint8)
    return out


def _open_image(path: Path, fail) -> Image.Image:
    try:
        with Image.open(path) as im:
            return rgb8(im)  # forces the decode, so a corrupt file fails here
    except Exception as e:
        raise fail(
            f"cannot read texture image {path.name} ({type(e).__name__}: {e})",
            "re-export or re-download the texture",
        ) from e


def _check_geometry(parts: list[_Part], fail) -> None:
    if not parts:
        raise fail(
            "the file has no triangle faces (a point cloud or an empty scene)",
            "export a triangle mesh (OBJ, GLB/GLTF or PLY with faces)",
        )
    for p in parts:
        if not np.isfinite(p.vertices).all():
            bad = int((~np.isfinite(p.vertices).all(axis=1)).sum())
            raise fail(
                f"{bad} vertices have non-finite (NaN or inf) coordinates",
                "repair or re-export the mesh (e.g. remove the broken vertices in Blender or "
                "MeshLab)",
            )
        if p.faces.min() < 0 or p.faces.max() >= len(p.vertices):
            raise fail("faces index vertices that do not exist", "re-export the mesh")
        if p.uv is not None and not np.isfinite(p.uv).all():
            raise fail("some UV coordinates are NaN or inf", "re-unwrap or re-export the mesh")


def _merge(parts: list[_Part], fail) -> trimesh.Trimesh:
    """One Trimesh (file units) from the parts: a single texture (an atlas where several) or
    vertex colours; vertex normals set."""
    textured = [p for p in parts if p.image is not None]
    colored = [p for p in parts if p.colors is not None]
    if not textured and not colored:
        with_uv = any(p.uv is not None for p in parts)
        problem = (
            "it has UVs but no texture image (its materials name none, or the image is missing)"
            if with_uv
            else "it has no UVs and no vertex colours, so it would render untextured"
        )
        raise fail(
            problem,
            "export it with its texture (OBJ + MTL + image, or GLB with embedded textures) or "
            "with vertex colours (PLY)",
        )

    for p in parts:
        if p.normals is None or not _normals_ok(p.normals):
            p.normals = _seam_aware_normals(p.vertices, p.faces, p.normals)
        else:
            p.normals = p.normals / np.linalg.norm(p.normals, axis=1, keepdims=True)

    if textured:
        uv, image = _atlas(parts)  # may unshare the vertices of colour parts: before concat
        material = trimesh.visual.material.SimpleMaterial(
            image=image,
            diffuse=[255, 255, 255, 255],
            ambient=[255, 255, 255, 255],
            specular=[0, 0, 0, 255],
        )
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    else:
        colors = []
        for p in parts:
            if p.colors is not None:
                colors.append(p.colors)
            else:
                c = p.flat if p.flat is not None else np.array([128, 128, 128, 255], np.uint8)
                colors.append(np.tile(c, (len(p.vertices), 1)))
        visual = trimesh.visual.ColorVisuals(vertex_colors=np.concatenate(colors))

    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    normals = np.concatenate([p.normals for p in parts])
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False, validate=False)
    mesh.vertex_normals = normals
    return mesh


def _normals_ok(normals: np.ndarray) -> bool:
    n = np.linalg.norm(normals, axis=1)
    return bool(np.isfinite(normals).all() and (n > 1e-12).all())


def _seam_aware_normals(
    vertices: np.ndarray, faces: np.ndarray, given: np.ndarray | None = None
) -> np.ndarray:
    """Angle-weighted vertex normals (V x 3, unit) that ignore UV seams but keep creases.

    Scanned meshes split vertices along UV seams; normals from each copy's own faces would show
    the seams as shading lines (false edges for a matcher). So copies at the same position share
    the normal of all their faces, unless it differs from their own by more than 45 degrees (a
    real crease, e.g. a box edge). Valid normals in ``given`` are kept.
    """
    tri = vertices[faces]  # F x 3 x 3
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn_len = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.divide(fn, fn_len, out=np.zeros_like(fn), where=fn_len > 0)
    angles = trimesh.triangles.angles(tri)  # F x 3, radians; 0 for degenerate triangles
    angles = np.nan_to_num(angles)
    contrib = fn[:, None, :] * angles[:, :, None]  # F x 3 x 3

    def accumulate(index: np.ndarray, n: int) -> np.ndarray:
        flat_index = index.reshape(-1)
        flat = contrib.reshape(-1, 3)
        return np.stack(
            [np.bincount(flat_index, weights=flat[:, k], minlength=n) for k in range(3)], axis=1
        )

    def unit(a: np.ndarray) -> np.ndarray:
        n = np.linalg.norm(a, axis=1, keepdims=True)
        return np.divide(a, n, out=np.zeros_like(a), where=n > 1e-20)

    own = unit(accumulate(faces, len(vertices)))
    _, position = np.unique(vertices, axis=0, return_inverse=True)
    position = position.reshape(-1)
    shared = unit(accumulate(position[faces], int(position.max()) + 1))[position]
    smooth = (shared * own).sum(axis=1) >= _CREASE_COS
    normals = np.where(smooth[:, None], shared, own)
    if given is not None and given.shape == normals.shape:
        keep = np.isfinite(given).all(axis=1) & (np.linalg.norm(given, axis=1) > 1e-12)
        normals[keep] = unit(given[keep])
    # Vertices of degenerate faces only: any unit vector keeps renderers from dividing by zero.
    normals[np.linalg.norm(normals, axis=1) == 0] = (0.0, 0.0, 1.0)
    return normals


def _atlas(parts: list[_Part]) -> tuple[np.ndarray, Image.Image]:
    """UVs (V x 2 over all parts, in order) into one RGB image holding every part's texture.

    A single shared texture is used as is. Otherwise the distinct images are packed in shelves
    (downscaled if the atlas would pass ``_MAX_ATLAS_SIDE``) and UVs are remapped; parts with
    vertex colours or a plain colour get one texel per face or a small swatch.
    """
    if len(parts) == 1 and parts[0].image is not None:
        return parts[0].uv, parts[0].image
    tiles: list[Image.Image] = []
    keys: dict[str, int] = {}
    part_tile, part_uv = [], []
    for p in parts:
        if p.image is not None:
            image, uv = p.image, p.uv
        elif p.colors is not None:
            image, uv = _face_texels(p)
        else:
            c = p.flat if p.flat is not None else np.array([128, 128, 128, 255], np.uint8)
            image = Image.new("RGB", (4, 4), tuple(int(x) for x in c[:3]))
            uv = np.full((len(p.vertices), 2), 0.5)
        key = hashlib.sha1(image.tobytes() + repr(image.size).encode()).hexdigest()
        if key not in keys:
            keys[key] = len(tiles)
            tiles.append(image)
        part_tile.append(keys[key])
        part_uv.append(uv)
    if len(tiles) == 1:
        return np.concatenate(part_uv), tiles[0]

    if any(((uv < -1e-6) | (uv > 1 + 1e-6)).any() for uv in part_uv):
        log.warning("texture tiling (UVs outside [0, 1]) is clamped when merging textures")
    pad = 4
    scale = 1.0
    while True:
        sizes = [(max(1, int(t.width * scale)), max(1, int(t.height * scale))) for t in tiles]
        boxes, width, height = _shelf_pack(sizes, pad)
        if max(width, height) <= _MAX_ATLAS_SIDE or scale < 1e-3:
            break
        scale *= 0.5
    atlas = Image.new("RGB", (width, height), (128, 128, 128))
    for tile, (x, y), (w, h) in zip(tiles, boxes, sizes):
        atlas.paste(tile.resize((w, h), Image.BILINEAR) if (w, h) != tile.size else tile, (x, y))
    out = []
    for uv, t in zip(part_uv, part_tile):
        (x, y), (w, h) = boxes[t], sizes[t]
        uv = np.clip(uv, 0.0, 1.0)
        # UV v runs up from the image bottom; shelves are placed from the image top.
        u = (x + uv[:, 0] * w) / width
        v = (height - (y + h) + uv[:, 1] * h) / height
        out.append(np.stack([u, v], axis=1))
    return np.concatenate(out), atlas


def _shelf_pack(sizes: list[tuple[int, int]], pad: int) -> tuple[list[tuple[int, int]], int, int]:
    """Top-left corners for rectangles ``sizes`` (w, h) in rows; returns corners, atlas w, h."""
    order = sorted(range(len(sizes)), key=lambda i: (-sizes[i][1], i))
    area = sum((w + pad) * (h + pad) for w, h in sizes)
    row_width = max(max(w for w, _ in sizes) + pad, int(math.ceil(math.sqrt(area))))
    boxes: list[tuple[int, int]] = [(0, 0)] * len(sizes)
    x = y = row_h = width = 0
    for i in order:
        w, h = sizes[i]
        if x > 0 and x + w + pad > row_width:
            x, y, row_h = 0, y + row_h, 0
        boxes[i] = (x + pad // 2, y + pad // 2)
        x += w + pad
        row_h = max(row_h, h + pad)
        width = max(width, x)
    return boxes, width, y + row_h


def _face_texels(p: _Part) -> tuple[Image.Image, np.ndarray]:
    """Vertex colours as one texel per face (the face's mean colour); unshares the vertices."""
    corner = p.faces.reshape(-1)
    colors = p.colors[p.faces].astype(np.float64).mean(axis=1)[:, :3]  # F x 3
    n = len(p.faces)
    side = max(1, int(math.ceil(math.sqrt(n))))
    img = np.zeros((side * side, 3), np.uint8)
    img[:n] = np.clip(colors + 0.5, 0, 255).astype(np.uint8)
    f = np.arange(n)
    uv_face = np.stack([(f % side + 0.5) / side, 1.0 - (f // side + 0.5) / side], axis=1)
    p.vertices = p.vertices[corner]
    p.normals = p.normals[corner] if p.normals is not None else None
    p.faces = np.arange(len(corner), dtype=np.int64).reshape(-1, 3)
    return Image.fromarray(img.reshape(side, side, 3)), np.repeat(uv_face, 3, axis=0)


def _bounding_sphere_center(vertices: np.ndarray) -> np.ndarray:
    """Centre (3,) of the minimum bounding sphere of ``vertices`` (N x 3), exact.

    Pivoting: keep a support set of at most 5 points, take its exact minimal sphere (the
    smallest sphere through some <= 4 of them that holds them all), add the farthest point
    outside it and repeat. The radius grows each round, so it ends, in a few dozen rounds of one
    vectorised distance pass each (trimesh's Voronoi-based version takes seconds on spheres).
    """
    points = np.unique(np.asarray(vertices, np.float64), axis=0)
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = float(np.max(hi - lo))
    if extent == 0:
        return lo.copy()
    tol = 1e-12 * extent
    center = (lo + hi) / 2.0
    support = [points[int(np.argmax(((points - center) ** 2).sum(1)))]]
    radius = 0.0
    center = support[0]
    for _ in range(1000):
        d = np.sqrt(((points - center) ** 2).sum(axis=1))
        far = int(np.argmax(d))
        if d[far] <= radius + tol:
            break
        candidates = support + [points[far]]
        center, radius, support = _small_miniball(candidates, tol)
    return center


def _small_miniball(points: list[np.ndarray], tol: float):
    """Exact minimal sphere of <= 5 points: (centre, radius, the points on its boundary)."""
    best = None
    n = len(points)
    for k in range(1, min(4, n) + 1):
        for subset in itertools.combinations(range(n), k):
            sphere = _circumsphere([points[i] for i in subset])
            if sphere is None:
                continue
            c, r = sphere
            if best is not None and r >= best[1]:
                continue
            if all(np.linalg.norm(p - c) <= r + tol for p in points):
                best = (c, r, [points[i] for i in subset])
    assert best is not None  # the two farthest points always give a candidate
    return best


def _circumsphere(points: list[np.ndarray]):
    """Smallest sphere through all ``points`` (1-4) with its centre in their affine hull."""
    p0 = points[0]
    if len(points) == 1:
        return p0, 0.0
    a = np.stack([p - p0 for p in points[1:]])  # (k-1) x 3
    gram = a @ a.T
    rhs = 0.5 * (a * a).sum(axis=1)
    if abs(np.linalg.det(gram)) < 1e-30 * max(1.0, float(np.abs(gram).max())) ** len(a):
        return None  # collinear / coplanar points: a smaller subset covers this case
    lam = np.linalg.solve(gram, rhs)
    c = p0 + lam @ a
    return c, float(np.linalg.norm(p0 - c))
