"""synth.procedural: textures with texture, clean UV charts, deterministic demo files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from synth import procedural as P
from synth.meshes import load_mesh, scan_meshes

SHAPES = {
    "box": lambda rng: P.textured_box(rng),
    "icosphere": lambda rng: P.textured_icosphere(rng),
    "cylinder": lambda rng: P.textured_cylinder(rng),
    "torus": lambda rng: P.textured_torus(rng),
    "capsule": lambda rng: P.textured_capsule(rng),
    "mug": lambda rng: P.textured_mug(rng),
}


def files_of(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))}


def test_texture_has_many_corners_and_no_flat_areas():
    tex = P.procedural_texture(np.random.default_rng(0), 512)
    assert tex.shape == (512, 512, 3) and tex.dtype == np.uint8
    gray = cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, maxCorners=2000, qualityLevel=0.01, minDistance=5)
    assert len(corners) > 200
    fast = cv2.FastFeatureDetector_create(threshold=20).detect(gray)
    assert len(fast) > 200
    # No flat 32 x 32 window anywhere.
    windows = tex.reshape(16, 32, 16, 32, 3).astype(np.float32)
    assert windows.std(axis=(1, 3)).max(axis=-1).min() > 5.0
    # Deterministic per generator state, different across seeds.
    assert (P.procedural_texture(np.random.default_rng(0), 512) == tex).all()
    assert (P.procedural_texture(np.random.default_rng(1), 512) != tex).mean() > 0.5


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_shape_uv_charts(name):
    mesh = SHAPES[name](np.random.default_rng(0))
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 10
    visual = mesh.visual
    assert isinstance(visual, trimesh.visual.TextureVisuals)
    assert np.asarray(visual.material.image).shape == (P.TEXTURE_SIZE, P.TEXTURE_SIZE, 3)
    uv = np.asarray(visual.uv)
    assert uv.shape == (len(mesh.vertices), 2) and uv.min() >= 0.0 and uv.max() <= 1.0

    tri = mesh.vertices[mesh.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area3 = np.linalg.norm(cross, axis=1) / 2
    t = uv[mesh.faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area_uv = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / 2
    assert area3.min() > 0 and area_uv.min() > 0  # nothing degenerate
    density = area_uv / area3
    assert density.max() / density.min() < 3.0  # no strongly stretched region

    # Charts do not overlap: the union of the UV triangles is as large as their sum.
    side = 2048
    shift = 4  # sub-pixel precision of cv2's rasteriser
    mask = np.zeros((side, side), np.uint8)
    pts = np.round(t * side * (1 << shift)).astype(np.int32)
    for tri_uv in pts:
        cv2.fillConvexPoly(mask, tri_uv, 1, cv2.LINE_8, shift)
    union = mask.sum() / side**2
    assert union > 0.97 * area_uv.sum()

    # Outward winding and unit analytic normals.
    normals = np.asarray(mesh.vertex_normals)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert ((cross * normals[mesh.faces].sum(axis=1)).sum(axis=1) > 0).all()


def test_demo_mesh_rejects_unknown_kind():
    with pytest.raises(ValueError, match="box"):
        P.demo_mesh("teapot", np.random.default_rng(0))


def test_demo_meshes_layout_and_round_trip(demo_meshes):
    recs = scan_meshes(demo_meshes)
    assert [(r.mesh_id, r.category, r.layout) for r in recs] == [
        ("box/box_000", "box", "obj"),
        ("cylinder/cylinder_002", "cylinder", "obj"),
        ("sphere/sphere_001", "sphere", "obj"),
        ("torus/torus_003", "torus", "obj"),
    ]
    for rec in recs:
        assert {p.name for p in rec.path.parent.iterdir()} == {
            "model.obj",
            "model.mtl",
            "texture.png",
        }
        assert rec.texture == rec.path.parent / "texture.png"
        loaded = load_mesh(rec)
        assert loaded.units is None
        assert abs(np.linalg.norm(loaded.mesh.vertices, axis=1).max() - 1.0) < 1e-6
        assert loaded.mesh.visual.material.image.size == (P.TEXTURE_SIZE, P.TEXTURE_SIZE)
        # The analytic normals written to the OBJ survive the round trip.
        n = loaded.mesh.vertex_normals
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_write_is_deterministic_idempotent_and_independent_of_n(demo_meshes, tmp_path):
    folders = P.write_demo_meshes(tmp_path, n=2, seed=0)
    assert [f.relative_to(tmp_path).as_posix() for f in folders] == [
        "box/box_000",
        "sphere/sphere_001",
    ]
    for f in folders:  # same bytes as the n=4 fixture
        assert files_of(f) == files_of(demo_meshes / f.relative_to(tmp_path))
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    assert P.write_demo_meshes(tmp_path, n=2, seed=0) == folders
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()} == mtimes
    # An interrupted object (a file missing) is written again.
    (folders[0] / "model.obj").unlink()
    P.write_demo_meshes(tmp_path, n=1, seed=0)
    assert files_of(folders[0]) == files_of(demo_meshes / "box" / "box_000")


def test_other_seed_gives_other_files(demo_meshes, tmp_path):
    (folder,) = P.write_demo_meshes(tmp_path, n=1, seed=1)
    ref = files_of(demo_meshes / "box" / "box_000")
    new = files_of(folder)
    assert new.keys() == ref.keys() and new["texture.png"] != ref["texture.png"]
    assert new["model.obj"] != ref["model.obj"]
