"""synth.meshes: every layout on small fakes, scan rules, bad input, real scans."""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from synth.meshes import (
    LoadedMesh,
    MeshError,
    MeshRecord,
    _bounding_sphere_center,
    _fuel_category,
    load_mesh,
    scan_meshes,
)

# A lopsided tetrahedron far from the origin, so centring and scaling are really exercised.
TET_V = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 1.0]]) + 10.0
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TET_UV = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])


def image(color, size: int = 16) -> Image.Image:
    """``color`` everywhere but the bottom-right texel (a one-colour image is no texture)."""
    img = Image.new("RGB", (size, size), color)
    img.putpixel((size - 1, size - 1), (255, 255, 255))
    return img


def write_image(path: Path, color=(200, 30, 40), size: int = 16) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image(color, size).save(path)
    return path


def obj_text(uv: bool = True, mtllib: str | None = None, vertices=TET_V, faces=TET_F) -> str:
    lines = [f"mtllib {mtllib}", "usemtl material_0"] if mtllib else []
    lines += ["v {} {} {}".format(*v) for v in vertices]
    if uv:
        lines += ["vt {} {}".format(*t) for t in TET_UV]
        lines += ["f {0}/{0} {1}/{1} {2}/{2}".format(*(f + 1)) for f in faces]
    else:
        lines += ["f {} {} {}".format(*(f + 1)) for f in faces]
    return "\n".join(lines) + "\n"


def write_obj_mtl(folder: Path, name: str = "model", texture: str | None = "tex.png") -> Path:
    """OBJ + MTL (+ the texture unless ``texture`` is None)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.mtl").write_text(
        f"newmtl material_0\nKd 1 1 1\nmap_Kd {texture or 'tex.png'}\n"
    )
    (folder / f"{name}.obj").write_text(obj_text(mtllib=f"{name}.mtl"))
    if texture:
        write_image(folder / texture)
    return folder / f"{name}.obj"


def write_gso(folder: Path, texture: bool = True) -> Path:
    """Like the real GSO files: the OBJ names a material_0.mtl that is not shipped."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.obj").write_text(obj_text(mtllib="material_0.mtl"))
    if texture:
        write_image(folder / "texture.png", (10, 200, 30))
    return folder / "model.obj"


def write_fuel(folder: Path, metadata: str | None, texture: bool = True) -> Path:
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    (folder / "meshes" / "model.obj").write_text(obj_text(mtllib="model.mtl"))
    # Real Fuel MTLs name texture.png beside the OBJ, where it is not.
    (folder / "meshes" / "model.mtl").write_text("newmtl material_0\nmap_Kd texture.png\n")
    if texture:
        write_image(folder / "materials" / "textures" / "texture.png", (30, 30, 220))
    if metadata is not None:
        (folder / "metadata.pbtxt").write_text(metadata)
    return folder / "meshes" / "model.obj"


def textured_box(color, offset=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    box = trimesh.creation.box()
    uv = np.random.default_rng(0).uniform(0.1, 0.9, (len(box.vertices), 2))
    # glTF multiplies the texture by baseColorFactor: keep it white here.
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=image(color), baseColorFactor=[255, 255, 255, 255]
    )
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    box.apply_translation(offset)
    return box


def check_normalised(loaded: LoadedMesh, original: np.ndarray | None = None) -> None:
    v = np.asarray(loaded.mesh.vertices)
    assert abs(np.linalg.norm(v, axis=1).max() - 1.0) < 1e-6
    # Centred on the *minimum* sphere: the max distance (convex in the centre) cannot drop.
    steps = np.random.default_rng(0).normal(size=(64, 3)) * 1e-3
    assert all(np.linalg.norm(v - d, axis=1).max() > 1.0 - 1e-9 for d in steps)
    n = np.asarray(loaded.mesh.vertex_normals)
    assert n.shape == v.shape and np.allclose(np.linalg.norm(n, axis=1), 1.0)
    if original is not None:
        back = np.unique(np.round(v * loaded.scale + loaded.center, 9), axis=0)
        assert np.allclose(back, np.unique(np.round(original, 9), axis=0), atol=1e-9)


def texture_of(loaded: LoadedMesh) -> Image.Image:
    visual = loaded.mesh.visual
    assert isinstance(visual, trimesh.visual.TextureVisuals)
    assert visual.uv is not None and len(visual.uv) == len(loaded.mesh.vertices)
    image = visual.material.image
    assert isinstance(image, Image.Image) and image.mode == "RGB"
    return image


def sample(image: Image.Image, uv: np.ndarray) -> np.ndarray:
    """Nearest texel colours (N x 3) at UVs (v up)."""
    a = np.asarray(image)
    h, w = a.shape[:2]
    x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    y = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return a[y, x]


# ---------------------------------------------------------------------------------------------
# Layouts
# ---------------------------------------------------------------------------------------------


def test_gso_attaches_texture_png(tmp_path):
    write_gso(tmp_path / "mugs" / "Red_Mug")
    (rec,) = scan_meshes(tmp_path)
    assert (rec.mesh_id, rec.category, rec.layout) == ("mugs/Red_Mug", "mugs", "gso")
    assert rec.texture == tmp_path / "mugs" / "Red_Mug" / "texture.png"
    loaded = load_mesh(rec)
    assert loaded.units == "m"
    image = texture_of(loaded)
    assert image.size == (16, 16) and image.getpixel((3, 3)) == (10, 200, 30)
    check_normalised(loaded, TET_V)


def test_a_folder_named_like_a_mesh_is_listed_not_lost(tmp_path):
    """An unpacked archive that nested model.obj/ as a folder: the object is scanned and fails
    to load with what to do, so it is listed among the skipped ones."""
    write_gso(tmp_path / "mugs" / "Red_Mug")
    write_gso(tmp_path / "mugs" / "Blue_Mug")
    mesh = tmp_path / "mugs" / "Blue_Mug" / "model.obj"
    mesh.unlink()
    mesh.mkdir()
    recs = {r.mesh_id: r for r in scan_meshes(tmp_path)}
    assert set(recs) == {"mugs/Red_Mug", "mugs/Blue_Mug"}
    with pytest.raises(MeshError, match="is a folder"):
        load_mesh(recs["mugs/Blue_Mug"])


def test_gso_fuel_category_from_metadata(tmp_path):
    write_fuel(tmp_path / "Nike_Air", 'name: "Nike_Air"\ncategories {\n  first: "Shoe"\n}\n')
    write_fuel(tmp_path / "toys" / "Robot", 'name: "Robot"\n')  # no category: parent folder
    recs = scan_meshes(tmp_path)
    assert [(r.mesh_id, r.category, r.layout) for r in recs] == [
        ("Nike_Air", "Shoe", "gso_fuel"),
        ("toys/Robot", "toys", "gso_fuel"),
    ]
    loaded = load_mesh(recs[0])
    assert loaded.units == "m" and texture_of(loaded).getpixel((0, 0)) == (30, 30, 220)
    check_normalised(loaded)


@pytest.mark.parametrize(
    "text, expected",
    [
        ('categories {\n  first: "Shoe"\n  second: ""\n}', "Shoe"),
        ('categories { first: "" }\ncategories { first: "Bag" }', "Bag"),
        ('annotations {\n key: "category"\n value: "Toys"\n}', "Toys"),
        ('category: "Board Games"', "Board Games"),
        ('name: "x"\ndescription: "no category here"', None),
    ],
)
def test_fuel_metadata_variants(tmp_path, text, expected):
    (tmp_path / "metadata.pbtxt").write_text(text)
    assert _fuel_category(tmp_path / "metadata.pbtxt") == expected


def test_ycb_nested_and_flat(tmp_path):
    nested = tmp_path / "002_master_chef_can" / "google_16k"
    write_obj_mtl(nested, "textured", "texture_map.png")
    (nested / "nontextured.ply").write_bytes(b"not read")  # other YCB files are ignored
    write_obj_mtl(tmp_path / "002_master_chef_can" / "poisson", "textured", "texture_map.png")
    write_obj_mtl(tmp_path / "011_banana", "textured", "texture_map.jpg")
    recs = scan_meshes(tmp_path)
    assert [(r.mesh_id, r.category, r.layout) for r in recs] == [
        ("002_master_chef_can", "002_master_chef_can", "ycb"),
        ("011_banana", "011_banana", "ycb"),
    ]
    assert recs[0].path == nested / "textured.obj"
    assert recs[0].texture == nested / "texture_map.png"
    loaded = load_mesh(recs[1])
    assert loaded.units == "m"
    texture_of(loaded)
    check_normalised(loaded, TET_V)


def test_glb_scene_merged_keeping_textures(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(textured_box((255, 0, 0)), node_name="a")
    # The second part sits in a translated node: its transform must be applied.
    scene.add_geometry(
        textured_box((0, 0, 255)),
        node_name="b",
        transform=trimesh.transformations.translation_matrix([4, 0, 0]),
    )
    (tmp_path / "props" / "pair").mkdir(parents=True)
    scene.export(tmp_path / "props" / "pair" / "scene.glb")
    (rec,) = scan_meshes(tmp_path)
    assert (rec.mesh_id, rec.category, rec.layout) == ("props/pair", "props", "gltf")
    loaded = load_mesh(rec)
    assert loaded.units == "m" and len(loaded.mesh.faces) == 24  # glTF is metric by its spec
    image = texture_of(loaded)
    # Each part samples its own texture out of the atlas.
    v = loaded.mesh.vertices * loaded.scale + loaded.center
    colors = sample(image, loaded.mesh.visual.uv)
    right = v[:, 0] > 2.0
    assert (colors[right] == (0, 0, 255)).all() and (colors[~right] == (255, 0, 0)).all()
    assert abs(loaded.scale - np.linalg.norm([2.5, 0.5, 0.5])) < 1e-9
    check_normalised(loaded)


def test_glb_is_turned_from_y_up_to_z_up(tmp_path):
    """glTF is +Y up, the cameras take +Z as up: a GLB object tall along Y loads tall along Z,
    its normals turned with it, so that renders show it standing instead of lying down."""
    tall = textured_box((90, 160, 40))
    tall.apply_transform(np.diag([0.2, 1.0, 0.4, 1.0]))  # metres: 1 m tall along glTF's +Y
    tall.apply_translation((0.0, 0.5, 0.0))  # standing on the y = 0 ground plane
    tall.export(tmp_path / "tall.glb")
    loaded = load_mesh(scan_meshes(tmp_path)[0])
    v = loaded.mesh.vertices * loaded.scale + loaded.center
    assert np.allclose(v.max(axis=0) - v.min(axis=0), (0.2, 0.4, 1.0), atol=1e-6)
    # +90 deg about x: glTF (x, y, z) -> (x, -z, y), so it stands on the z = 0 plane.
    assert np.isclose(v[:, 2].min(), 0.0, atol=1e-6) and np.isclose(v[:, 2].max(), 1.0)
    # The corner normals still point out of the box (not turned, they would not in y and z).
    mid = (v.max(axis=0) + v.min(axis=0)) / 2
    assert (np.sign(loaded.mesh.vertex_normals) == np.sign(v - mid)).all()
    assert loaded.units == "m" and abs(loaded.scale - np.linalg.norm((0.1, 0.5, 0.2))) < 1e-6
    check_normalised(loaded)


def test_glb_mixed_texture_and_plain_colour(tmp_path):
    plain = trimesh.creation.box()
    plain.apply_translation((3, 0, 0))
    plain.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(baseColorFactor=[0, 255, 0, 255])
    )
    trimesh.Scene([textured_box((255, 0, 0)), plain]).export(tmp_path / "mixed.glb")
    (rec,) = scan_meshes(tmp_path)
    assert (rec.mesh_id, rec.category) == ("mixed", "mixed")  # loose file in the root
    loaded = load_mesh(rec)
    colors = sample(texture_of(loaded), loaded.mesh.visual.uv)
    right = (loaded.mesh.vertices * loaded.scale + loaded.center)[:, 0] > 1.5
    assert (colors[right] == (0, 255, 0)).all() and (colors[~right] == (255, 0, 0)).all()


def test_glb_base_color_factor_tints_texture(tmp_path):
    box = textured_box((200, 100, 50))
    box.visual.material.baseColorFactor = np.array([128, 255, 255, 255], np.uint8)
    box.export(tmp_path / "tinted.glb")
    loaded = load_mesh(scan_meshes(tmp_path)[0])
    assert texture_of(loaded).getpixel((2, 2)) == (100, 100, 50)


def test_one_colour_texture_is_no_texture(tmp_path):
    write_gso(tmp_path / "obj")
    Image.new("RGB", (8, 8), (5, 5, 5)).save(tmp_path / "obj" / "texture.png")
    with pytest.raises(MeshError, match="UVs but no texture image"):
        load_mesh(scan_meshes(tmp_path)[0])


def test_ply_vertex_and_face_colours(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    box.apply_translation((5, 5, 5))
    rgba = np.random.default_rng(0).integers(0, 256, (len(box.vertices), 4), dtype=np.uint8)
    rgba[:, 3] = 255
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=rgba)
    (tmp_path / "cols").mkdir()
    box.export(tmp_path / "cols" / "vert.ply")
    faced = trimesh.creation.box()
    faced.visual = trimesh.visual.ColorVisuals(
        faced, face_colors=[[255, 0, 0, 255]] * 6 + [[0, 0, 255, 255]] * 6
    )
    faced.export(tmp_path / "cols" / "face.ply")
    recs = scan_meshes(tmp_path)
    # Two meshes in one folder: each is a loose object named by its path without suffix.
    assert [(r.mesh_id, r.category, r.layout) for r in recs] == [
        ("cols/face", "cols", "ply"),
        ("cols/vert", "cols", "ply"),
    ]
    face, vert = (load_mesh(r) for r in recs)
    assert isinstance(vert.mesh.visual, trimesh.visual.ColorVisuals)
    # Same colour at the same corner as in the file.
    back = vert.mesh.vertices * vert.scale + vert.center
    for p, c in zip(box.vertices, rgba):
        i = np.argmin(np.linalg.norm(back - p, axis=1))
        assert (vert.mesh.visual.vertex_colors[i] == c).all()
    check_normalised(vert, np.asarray(box.vertices))
    # Face colours become exact (unshared) vertex colours.
    fc = face.mesh.visual.vertex_colors[face.mesh.faces]
    assert (fc == fc[:, :1]).all() and len(np.unique(fc.reshape(-1, 4), axis=0)) == 2
    # Box corners stay sharp: normals of unshared vertices are their face normals.
    assert np.allclose(np.abs(face.mesh.vertex_normals).max(axis=1), 1.0)


def test_obj_with_mtl(tmp_path):
    path = write_obj_mtl(tmp_path / "chairs" / "chair_01", "thing")
    (rec,) = scan_meshes(tmp_path)
    assert (rec.mesh_id, rec.category, rec.layout) == ("chairs/chair_01", "chairs", "obj")
    assert rec.path == path and rec.texture == path.parent / "tex.png"
    loaded = load_mesh(rec)
    assert loaded.units is None
    assert texture_of(loaded).getpixel((5, 5)) == (200, 30, 40)
    # Diffuse white, so renderers do not darken the texture.
    assert tuple(loaded.mesh.visual.material.diffuse[:3]) == (255, 255, 255)
    check_normalised(loaded, TET_V)


def test_obj_with_two_textured_materials(tmp_path):
    folder = tmp_path / "two"
    folder.mkdir()
    (folder / "m.mtl").write_text("newmtl a\nmap_Kd a.png\nnewmtl b\nmap_Kd b.png\n")
    write_image(folder / "a.png", (255, 0, 0))
    write_image(folder / "b.png", (0, 0, 255))
    lines = ["mtllib m.mtl", *("v {} {} {}".format(*v) for v in TET_V)]
    lines += ["vt {} {}".format(*t) for t in TET_UV]
    lines += ["usemtl a", "f 1/1 3/3 2/2", "usemtl b", "f 1/1 2/2 4/4", "f 1/1 4/4 3/3"]
    lines += ["f 2/2 3/3 4/4"]
    (folder / "m.obj").write_text("\n".join(lines) + "\n")
    (rec,) = scan_meshes(tmp_path)
    assert rec.texture is None  # two textures: none is *the* texture
    loaded = load_mesh(rec)
    # One atlas; the first face (material a) samples red, the others blue.
    colors = sample(texture_of(loaded), loaded.mesh.visual.uv)[loaded.mesh.faces]
    red = (colors == (255, 0, 0)).all(axis=(1, 2))
    blue = (colors == (0, 0, 255)).all(axis=(1, 2))
    assert red.sum() == 1 and blue.sum() == 3
    check_normalised(loaded, TET_V)


def test_seam_vertices_get_smooth_normals(tmp_path):
    # Every vertex split (as at UV seams in scans, no vn in the file): normals must still be
    # the smooth sphere normals, not per-face ones.
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.unmerge_vertices()
    uv = np.random.default_rng(0).random((len(sphere.vertices), 2))
    sphere.visual = trimesh.visual.TextureVisuals(uv=uv, image=image((9, 9, 9)))
    sphere.export(tmp_path / "ball.obj", include_normals=False)
    assert "vn " not in (tmp_path / "ball.obj").read_text()
    loaded = load_mesh(scan_meshes(tmp_path)[0])
    v, n = loaded.mesh.vertices, loaded.mesh.vertex_normals
    assert ((v * n).sum(axis=1) > 0.99).all()


# ---------------------------------------------------------------------------------------------
# Scan rules
# ---------------------------------------------------------------------------------------------


def test_scan_rules(tmp_path):
    write_obj_mtl(tmp_path / "a" / "b" / "obj1")
    # A mesh below an object folder is part of that object, not another object.
    write_obj_mtl(tmp_path / "a" / "b" / "obj1" / "lod" / "extra")
    write_gso(tmp_path / "top")  # directly under the root: category = object name
    write_image(tmp_path / "loose.png")
    (tmp_path / "loose.obj").write_text(obj_text(uv=False))  # loose file in the root
    (tmp_path / ".hidden").mkdir()
    write_gso(tmp_path / ".hidden" / "x")
    recs = scan_meshes(tmp_path)
    assert [(r.mesh_id, r.category) for r in recs] == [
        ("a/b/obj1", "b"),
        ("loose", "loose"),
        ("top", "top"),
    ]
    assert recs == scan_meshes(str(tmp_path))  # deterministic, str accepted


def test_categories_csv(tmp_path):
    write_gso(tmp_path / "x" / "one")
    write_gso(tmp_path / "x" / "two")
    csv = tmp_path / "cats.csv"
    csv.write_text("mesh_id,category\nx/one,mug\n\n")
    assert [r.category for r in scan_meshes(tmp_path, csv)] == ["mug", "x"]
    # root/categories.csv is picked up by itself.
    (tmp_path / "categories.csv").write_text("mesh_id,category,notes\nx/two,box,hi\n")
    assert [r.category for r in scan_meshes(tmp_path)] == ["x", "box"]
    csv.write_text("mesh_id,category\nx/three,mug\n")
    with pytest.warns(UserWarning, match="x/three"):
        scan_meshes(tmp_path, csv)
    csv.write_text("id,cat\nx/one,mug\n")
    with pytest.raises(ValueError, match="mesh_id,category"):
        scan_meshes(tmp_path, csv)


def test_scan_missing_empty_and_clashing(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        scan_meshes(tmp_path / "nope")
    assert scan_meshes(tmp_path) == []
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "readme.txt").write_text("no meshes")
    assert scan_meshes(tmp_path) == []
    write_gso(tmp_path / "chair")
    trimesh.creation.box().export(tmp_path / "chair.ply")
    with pytest.raises(MeshError, match="rename one"):
        scan_meshes(tmp_path)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def _corrupt_glb(root: Path) -> None:
    (root / "obj").mkdir()
    (root / "obj" / "broken.glb").write_bytes(b"\x00garbage\xff" * 50)


def _corrupt_ply(root: Path) -> None:
    (root / "obj").mkdir()
    (root / "obj" / "broken.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"
    )


def _binary_obj(root: Path) -> None:
    (root / "obj").mkdir()
    (root / "obj" / "model.obj").write_bytes(bytes(range(256)) * 20)


def _no_uv_no_colours(root: Path) -> None:
    (root / "obj").mkdir()
    (root / "obj" / "model.obj").write_text(obj_text(uv=False))


def _mtl_missing_texture(root: Path) -> None:
    write_obj_mtl(root / "obj", texture=None)


def _mtl_texture_case(root: Path) -> None:
    write_obj_mtl(root / "obj", texture=None)
    write_image(root / "obj" / "TEX.PNG")


def _gso_without_texture(root: Path) -> None:
    write_gso(root / "obj", texture=False)


def _fuel_without_texture(root: Path) -> None:
    write_fuel(root / "obj", None, texture=False)


def _zero_faces(root: Path) -> None:
    (root / "obj").mkdir()
    (root / "obj" / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")


def _non_finite(root: Path) -> None:
    write_gso(root / "obj")
    text = (root / "obj" / "model.obj").read_text().replace("v 10.0 10.0 10.0", "v nan 10 10")
    (root / "obj" / "model.obj").write_text(text)


def _corrupt_texture(root: Path) -> None:
    write_gso(root / "obj")
    (root / "obj" / "texture.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")


@pytest.mark.parametrize(
    "make, problem",
    [
        (_corrupt_glb, "corrupt"),
        (_corrupt_ply, "corrupt"),
        (_binary_obj, "not an OBJ file"),
        (_no_uv_no_colours, "no UVs and no vertex colours"),
        (_mtl_missing_texture, "names texture 'tex.png' which is missing"),
        (_mtl_texture_case, "case-sensitive"),
        (_gso_without_texture, "material library 'material_0.mtl' is missing"),
        (_fuel_without_texture, "GSO texture image is missing"),
        (_zero_faces, "no triangle faces"),
        (_non_finite, "non-finite"),
        (_corrupt_texture, "cannot read texture image texture.png"),
    ],
)
def test_bad_input_names_object_and_fix(tmp_path, make, problem):
    make(tmp_path)
    (rec,) = scan_meshes(tmp_path)
    with pytest.raises(MeshError) as info:
        load_mesh(rec)
    e = info.value
    assert e.mesh_id == rec.mesh_id and e.path == rec.path
    assert problem in e.problem and e.fix
    assert str(e) == f"{rec.mesh_id} ({rec.path}): {e.problem}. Fix: {e.fix}"
    assert str(pickle.loads(pickle.dumps(e))) == str(e)  # crosses worker processes


def test_gso_without_texture_fix_mentions_texture_png(tmp_path):
    _gso_without_texture(tmp_path)
    with pytest.raises(MeshError, match="texture.png beside model.obj"):
        load_mesh(scan_meshes(tmp_path)[0])


def test_missing_file_after_scan(tmp_path):
    rec = MeshRecord("gone", "gone", tmp_path / "gone.obj", None, "obj")
    with pytest.raises(MeshError, match="does not exist") as e:
        load_mesh(rec)
    # The fix is one a CLI user can act on, not the name of a Python function.
    assert "moved or deleted" in str(e.value) and "re-run the command" in e.value.fix
    assert "scan_meshes" not in str(e.value)


def test_bounding_sphere_is_minimal():
    rng = np.random.default_rng(0)
    for i in range(30):
        pts = rng.normal(size=(int(rng.integers(1, 40)), 3)) * rng.random(3)
        if i % 3 == 0:
            pts[:, 2] = 0.0  # planar: trimesh's own fails here
        c = _bounding_sphere_center(pts)
        r = np.linalg.norm(pts - c, axis=1).max()
        for _ in range(20):
            nearby = c + rng.normal(size=3) * 1e-4
            assert np.linalg.norm(pts - nearby, axis=1).max() >= r - 1e-12


# ---------------------------------------------------------------------------------------------
# Real scans (../shared/meshes)
# ---------------------------------------------------------------------------------------------


@pytest.mark.shared
def test_real_ycb_and_gso(shared_meshes):
    recs = {r.mesh_id: r for r in scan_meshes(shared_meshes)}
    ycb = next(r for k, r in recs.items() if k.startswith("ycb/"))
    gso = next(r for k, r in recs.items() if k.startswith("gso/"))
    assert ycb.layout == "ycb" and ycb.category == ycb.mesh_id.split("/")[1]
    assert gso.layout == "gso" and gso.texture.name == "texture.png"
    for rec in (ycb, gso):
        t = time.perf_counter()
        loaded = load_mesh(rec)
        assert time.perf_counter() - t < 5.0
        assert loaded.units == "m" and 0.005 < loaded.scale < 1.0  # metres: a few cm to 1 m
        image = texture_of(loaded)
        assert min(image.size) >= 512
        assert len(loaded.mesh.faces) > 1000
        check_normalised(loaded)


@pytest.mark.parametrize(
    "mode, pixels, expected",
    [
        ("I;16", np.full((16, 16), 32896, np.uint16), (128, 128, 128)),  # 16-bit grey: scaled
        ("L", np.full((16, 16), 77, np.uint8), (77, 77, 77)),
        ("RGBA", np.full((16, 16, 4), (10, 200, 30, 0), np.uint8), (10, 200, 30)),  # alpha
        ("P", None, (10, 200, 30)),
        ("CMYK", None, (10, 200, 30)),
    ],
)  # fmt: skip
def test_textures_of_every_mode_become_8_bit_rgb(tmp_path, mode, pixels, expected):
    """A 16-bit PNG is not a white object, and other modes keep their colours."""
    obj = write_gso(tmp_path / "o", texture=False)
    if pixels is None:
        img = image((10, 200, 30))
        img = (
            img.convert(mode, palette=Image.Palette.ADAPTIVE) if mode == "P" else img.convert(mode)
        )
    else:
        pixels = pixels.copy()
        img = Image.fromarray(pixels)
        img.putpixel((15, 15), 0 if pixels.ndim == 2 else (0, 0, 0, 255))  # not one colour
    img.save(obj.parent / ("texture.png" if mode != "CMYK" else "texture.jpg"))
    if mode == "CMYK":  # PNG holds no CMYK: a JPEG renamed as GSO's texture.png
        (obj.parent / "texture.jpg").rename(obj.parent / "texture.png")
    (rec,) = scan_meshes(tmp_path)
    got = texture_of(load_mesh(rec)).getpixel((3, 3))
    assert all(abs(a - b) <= 3 for a, b in zip(got, expected)), (mode, got)


def test_an_mtl_path_written_on_another_machine_falls_back_to_the_file_beside_it(tmp_path):
    folder = tmp_path / "thing"
    write_obj_mtl(folder)  # tex.png beside the OBJ
    (folder / "model.mtl").write_text(
        "newmtl material_0\nKd 1 1 1\nmap_Kd C:\\Users\\me\\scans\\tex.png\n"
    )
    (rec,) = scan_meshes(tmp_path)
    assert texture_of(load_mesh(rec)).getpixel((3, 3)) == (200, 30, 40)
    (folder / "model.mtl").write_text("newmtl material_0\nmap_Kd -s 1 1 1 /home/u/tex.png\n")
    assert texture_of(load_mesh(scan_meshes(tmp_path)[0])).getpixel((3, 3)) == (200, 30, 40)
