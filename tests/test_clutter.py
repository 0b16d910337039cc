"""Clutter beside and in front of rendered objects (synth.clutter): masks, ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from render_variants import assert_same_pixels, render_variants

from synth.cameras import Camera, intrinsics_from_fov, look_at_origin
from synth.clutter import ClutterSampler, textured_piece
from synth.config import ConfigError
from synth.dataset import PairDataset
from synth.gt import correspondence_field
from synth.pipeline import normalise_render_conf, render_identity, run_render
from synth.procedural import textured_box
from synth.render import Clutter, GroundPlane, Renderer

W, H = 160, 120
CAMERA = {"width": W, "height": H, "baseline": "easy", "elevation_deg": [15, 50]}
# ambient light alone: both views show the same colours, so the warp test below is photometric
FLAT = {"num_lights": [0, 0], "ambient": [1.0, 1.0], "color_temp_jitter": 0.0}
BASE = {"pairs_per_mesh": 2, "min_correspondences": 300, "camera": CAMERA, "lighting": FLAT}
CLUTTER = {"prob": 1.0, "count": [2, 3], "front": 0.5, "texture_size": 64}


@pytest.fixture(scope="module")
def renders(demo_meshes, tmp_path_factory):
    """One procedural object rendered without clutter, with clutter that is never drawn (other
    settings changed) and with clutter on every pair; same seed."""
    root = tmp_path_factory.mktemp("clutter")
    confs = {
        "plain": BASE,
        "off": {**BASE, "clutter": {"prob": 0.0, "count": [4, 5]}},
        "clutter": {**BASE, "clutter": CLUTTER},
    }
    return root, render_variants(demo_meshes, root, confs)


def test_clutter_that_is_never_drawn_changes_no_pixel_and_no_identity(renders):
    root, confs = renders
    assert render_identity(confs["off"]) == render_identity(confs["plain"])
    assert "clutter" not in render_identity(confs["plain"])
    assert render_identity(confs["clutter"])["clutter"]["prob"] == 1.0
    assert "clutter" not in json.loads((root / "plain" / "dataset.json").read_text())["render"]
    assert_same_pixels(root / "plain", root / "off")


def test_clutter_pixels_get_ground_truth_that_aligns_the_views(renders):
    """The pieces are static geometry: in the depth, out of the mask, and the correspondences
    from depth warp the other view onto their pixels (best at zero offset)."""
    import cv2

    root, _ = renders
    pairs = PairDataset(root / "clutter")
    seen = 0
    for i in range(len(pairs)):
        p = pairs[i]
        pieces = p["record"].extra["clutter"]["pieces"]
        assert 1 <= len(pieces) <= 3 and all(len(s) == 4 for s in pieces)
        assert p["record"].n_correspondences >= 300
        field, valid = correspondence_field(p["depth0"], p["K0"], p["depth1"], p["K1"], p["T_1_0"])
        on_pieces = valid & ~p["mask0"]
        seen += int(on_pieces.sum())
        g0, g1 = (p[f"image{v}"].mean(-1).astype(np.float32) for v in (0, 1))
        fx, fy = (np.nan_to_num(field[..., k]).astype(np.float32) for k in (0, 1))
        scores = []
        for dx, dy in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)):
            warped = cv2.remap(g1, fx + dx, fy + dy, cv2.INTER_LINEAR)[on_pieces]
            scores.append(np.corrcoef(g0[on_pieces], warped)[0, 1])
        if on_pieces.sum() > 100:
            assert scores[0] > max(scores[1:]) and scores[0] > 0.8, scores
    assert seen > 200  # some pieces are seen by both views


def test_an_occluder_hides_the_object_from_the_mask_and_the_depth():
    """A box between the camera and the object: the object's pixels behind it leave the mask,
    take the box's (nearer) depth, and the pixels off the object where the box is are not
    object pixels either."""
    mesh = textured_box(np.random.default_rng(0), extents=(0.8, 0.8, 0.8))
    K = intrinsics_from_fov(W, H, 50.0)
    centre = np.array([0.0, -3.5, 1.0])
    cam = Camera(K, look_at_origin(centre), W, H)
    texture = np.full((32, 32, 3), 200, np.uint8)
    piece = textured_piece("box", 0.3, texture, np.random.default_rng(1))
    # half-way to the object's right edge: it covers part of the object, not all of it
    piece.apply_translation(0.5 * centre + 0.5 * np.array([0.3, 0.0, 0.0]))
    clutter = Clutter([piece], roughness=1.0, key="one box")
    with Renderer(W, H) as renderer:
        plain = renderer.render(mesh, "box", cam)
        hidden = renderer.render(mesh, "box", cam, clutter=clutter)
        again = renderer.render(mesh, "box", cam)  # the pieces leave with the next draw
    assert np.array_equal(again.mask, plain.mask) and np.array_equal(again.depth, plain.depth)
    assert not (hidden.mask & ~plain.mask).any()  # the mask only loses pixels
    lost = plain.mask & ~hidden.mask
    assert 0.05 * plain.mask.sum() < lost.sum() < 0.9 * plain.mask.sum()
    assert (hidden.depth[lost] < plain.depth[lost] - 0.5).all()  # the box is nearer
    kept = hidden.mask
    assert np.allclose(hidden.depth[kept], plain.depth[kept], rtol=1e-5)
    beside = (hidden.depth > 0) & ~plain.mask
    assert beside.sum() > 20 and not hidden.mask[beside].any()


def _cameras(rng: np.random.Generator, K: np.ndarray) -> tuple[Camera, Camera]:
    out = []
    for _ in range(2):
        a, e = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 0.9)
        direction = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        out.append(Camera(K, look_at_origin(rng.uniform(3.5, 6.0) * direction), W, H))
    return out[0], out[1]


@pytest.mark.parametrize("with_ground", [False, True])
def test_pieces_keep_clear_of_the_object_the_cameras_and_each_other(with_ground):
    mesh = textured_box(np.random.default_rng(0))
    sampler = ClutterSampler({"prob": 1.0, "count": [3, 4], "texture_size": 16})
    K = intrinsics_from_fov(W, H, 50.0)
    rng = np.random.default_rng(0)
    height = float(mesh.vertices[:, 2].min())
    ground = GroundPlane(height, 4.0, np.zeros((4, 4, 3), np.uint8)) if with_ground else None
    standing = 0
    for _ in range(20):
        cameras = _cameras(rng, K)
        clutter = sampler.sample(rng, mesh, "box", cameras, ground)
        assert clutter is not None and clutter.key.startswith("box:")
        spheres = clutter.spheres()
        assert 1 <= len(spheres) <= 4
        for i, (c, r) in enumerate(zip(spheres[:, :3], spheres[:, 3])):
            assert np.linalg.norm(c) >= 1.0 + r - 1e-6  # out of the object's bounding sphere
            for cam in cameras:
                assert np.linalg.norm(c - cam.center) >= 2 * r + 0.2 - 1e-6
            for c2, r2 in zip(spheres[i + 1 :, :3], spheres[i + 1 :, 3]):
                assert np.linalg.norm(c - c2) >= r + r2 - 1e-6
        if with_ground:
            for piece in clutter.meshes:
                lowest = float(piece.vertices[:, 2].min())
                assert lowest >= height - 1e-6  # nothing under the ground
                standing += abs(lowest - height) < 1e-6
    if with_ground:
        assert standing > 10  # the pieces beside the object stand on the ground


def test_clutter_off_draws_nothing_and_settings_are_checked():
    mesh = textured_box(np.random.default_rng(0))
    rng = np.random.default_rng(0)
    cameras = _cameras(rng, intrinsics_from_fov(W, H, 50.0))
    state = rng.bit_generator.state
    assert ClutterSampler({"prob": 0.0}).sample(rng, mesh, "box", cameras) is None
    assert rng.bit_generator.state == state
    with pytest.raises(ConfigError, match="clutter.prob"):
        normalise_render_conf({"clutter": {"prob": 2.0}})
    with pytest.raises(ConfigError, match="clutter.front_position"):
        normalise_render_conf({"clutter": {"front_position": [0.5, 1.0]}})
    with pytest.raises(ConfigError, match="clutter.texture.kind"):
        normalise_render_conf({"clutter": {"texture": {"kind": "marble"}}})
    with pytest.raises(ValueError, match="shape 'cone'"):
        textured_piece("cone", 0.3, np.zeros((4, 4, 3), np.uint8), rng)


def test_a_pair_that_clutter_keeps_from_its_overlap_says_what_to_lower(demo_meshes, tmp_path):
    """The overlap minimum counts visible object pixels: with clutter on, the failure names
    the clutter settings beside the usual ones."""
    conf = {**BASE, "min_correspondences": W * H, "max_attempts": 1, "pairs_per_mesh": 1}
    root = tmp_path / "strict"
    render_variants(demo_meshes, root, {"clutter": {**conf, "clutter": CLUTTER}})
    summary = run_render(
        root / "meshes",
        root / "again",
        normalise_render_conf({**conf, "clutter": CLUTTER}),
        progress=False,
    )
    reasons = [reason for _, reason in summary.failed_pairs]
    assert reasons and all("render.clutter.front" in r for r in reasons)
    plain = run_render(root / "meshes", root / "plain", normalise_render_conf(conf), progress=False)
    assert plain.failed_pairs and not any("clutter" in r for _, r in plain.failed_pairs)
