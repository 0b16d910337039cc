"""The ground plane under rendered objects (synth.ground): geometry, ground truth, identity."""

from __future__ import annotations

import json

import numpy as np
import pytest
from render_variants import assert_same_pixels, render_variants

from synth.cameras import Camera, intrinsics_from_fov, look_at_origin
from synth.config import ConfigError
from synth.dataset import PairDataset
from synth.ground import GroundSampler, contact_shadow
from synth.gt import correspondence_field
from synth.pipeline import normalise_render_conf, render_identity
from synth.procedural import textured_box
from synth.render import GroundPlane, Renderer

W, H = 160, 120
CAMERA = {"width": W, "height": H, "baseline": "easy", "elevation_deg": [15, 50]}
BASE = {"pairs_per_mesh": 2, "min_correspondences": 300, "camera": CAMERA}
GROUND = {"prob": 1.0, "texture_size": 256}


@pytest.fixture(scope="module")
def renders(demo_meshes, tmp_path_factory):
    """One procedural object rendered without a ground, with a ground that is never drawn
    (other settings changed) and with one on every pair; same seed."""
    root = tmp_path_factory.mktemp("ground")
    confs = {
        "plain": BASE,
        "off": {**BASE, "ground": {"prob": 0.0, "half_extent": [1, 2]}},
        "ground": {**BASE, "ground": GROUND},
    }
    return root, render_variants(demo_meshes, root, confs)


def test_a_ground_that_is_never_drawn_changes_no_pixel_and_no_identity(renders):
    """Renders and caches made before the ground existed stay valid: prob 0 draws nothing."""
    root, confs = renders
    assert render_identity(confs["off"]) == render_identity(confs["plain"])
    assert "ground" not in render_identity(confs["plain"])
    assert render_identity(confs["ground"])["ground"]["prob"] == 1.0
    assert "ground" not in json.loads((root / "plain" / "dataset.json").read_text())["render"]
    assert_same_pixels(root / "plain", root / "off")


def test_ground_pixels_are_in_the_depth_with_exact_ground_truth(renders):
    """The ground is geometry: its pixels lie on the plane, outside the object mask, and the
    correspondences from depth map them onto the same ground texture in the other view."""
    root, _ = renders
    pairs = PairDataset(root / "ground")
    assert len(pairs) == 2
    for i in range(len(pairs)):
        p = pairs[i]
        ground = p["record"].extra["ground"]
        on_ground = (p["depth0"] > 0) & ~p["mask0"]
        assert on_ground.sum() > 0.3 * W * H and p["mask0"].sum() > 500
        ys, xs = np.nonzero(on_ground)
        rays = np.linalg.solve(p["K0"], np.stack([xs, ys, np.ones_like(xs)]).astype(float))
        T = p["record"].T_world_cam(0)
        world = T[:3, :3] @ (rays * p["depth0"][ys, xs]) + T[:3, 3:4]
        assert np.abs(world[2] - ground["height"]).max() < 1e-4  # a ground pixel is on it
        assert np.abs(world[:2]).max() <= ground["half_extent"] + 1e-4

        field, valid = correspondence_field(p["depth0"], p["K0"], p["depth1"], p["K1"], p["T_1_0"])
        both = valid & on_ground
        assert both.sum() > 0.2 * W * H
        # the warped view 1 agrees with view 0 best at zero offset (the texture is aligned)
        import cv2

        g0 = cv2.GaussianBlur(p["image0"].mean(-1).astype(np.float32), (0, 0), 1.0)
        g1 = cv2.GaussianBlur(p["image1"].mean(-1).astype(np.float32), (0, 0), 1.0)
        fx, fy = (np.nan_to_num(field[..., k]).astype(np.float32) for k in (0, 1))
        scores = []
        for dx in (-2, 0, 2):
            warped = cv2.remap(g1, fx + dx, fy, cv2.INTER_LINEAR)[both]
            scores.append(np.corrcoef(g0[both], warped)[0, 1])
        assert scores[1] > max(scores[0], scores[2]) and scores[1] > 0.5


def test_the_object_overlap_alone_meets_the_minimum(renders):
    """``n_correspondences`` counts object pixels: a ground alone never accepts a pair."""
    root, _ = renders
    for rec in PairDataset(root / "ground").records:
        assert rec.n_correspondences < 0.3 * W * H  # far below the ground's share


def test_cameras_below_the_ground_get_none():
    mesh = textured_box(np.random.default_rng(0))
    sampler = GroundSampler({"prob": 1.0, "texture_size": 32})
    K = intrinsics_from_fov(W, H, 50.0)

    def camera(elevation_deg: float) -> Camera:
        e = np.radians(elevation_deg)
        return Camera(K, look_at_origin(4.0 * np.array([np.cos(e), 0.0, np.sin(e)])), W, H)

    rng = np.random.default_rng(0)
    assert isinstance(sampler.sample(rng, mesh, "box", (camera(30), camera(60))), GroundPlane)
    assert sampler.sample(rng, mesh, "box", (camera(30), camera(-20))) is None
    never = GroundSampler({"prob": 0.0})
    state = rng.bit_generator.state
    assert never.sample(rng, mesh, "box", (camera(30), camera(60))) is None
    assert rng.bit_generator.state == state  # nothing drawn


def test_the_texture_lies_as_documented_and_the_shadow_is_under_the_object():
    """Texture row 0 is world +y and column 0 world -x; the contact shadow is dark where the
    object touches the ground and gone far from it."""
    mesh = textured_box(np.random.default_rng(0), extents=(0.6, 0.6, 0.6))
    height = float(mesh.vertices[:, 2].min())
    shadow = contact_shadow(mesh, height, 2.0, 64, softness=0.08)
    assert shadow[32, 32] > 0.8 and shadow[2, 2] < 0.05 and shadow[32, 2] < 0.05

    quadrants = np.zeros((64, 64, 3), np.uint8)
    quadrants[:32, 32:] = (255, 0, 0)  # +x +y: red
    quadrants[:32, :32] = (0, 255, 0)  # -x +y: green
    quadrants[32:, :] = (0, 0, 255)  # -y: blue
    plane = GroundPlane(height, 2.0, quadrants, roughness=1.0, key="quadrants")
    K = intrinsics_from_fov(W, H, 60.0)
    cam = Camera(K, look_at_origin(np.array([0.5, -3.0, 3.5])), W, H)
    with Renderer(W, H) as renderer:
        out = renderer.render(mesh, "box", cam, None, plane)
    assert out.mask.sum() > 0 and ((out.depth > 0) & ~out.mask).sum() > out.mask.sum()
    T = np.linalg.inv(cam.T_world_cam)
    for point, channel in (((1.5, 1.5), 0), ((-1.5, 1.5), 1), ((1.0, -1.5), 2)):
        x = T[:3, :3] @ np.array([*point, height]) + T[:3, 3]
        u, v = (K @ (x / x[2]))[:2].round().astype(int)
        assert 0 <= u < W and 0 <= v < H and not out.mask[v, u]
        colour = out.rgb[v, u].astype(int)
        assert colour[channel] > 2 * max(np.delete(colour, channel).max(), 5), (point, colour)


def test_ground_settings_are_checked():
    with pytest.raises(ConfigError, match="ground.prob"):
        normalise_render_conf({"ground": {"prob": 2.0}})
    with pytest.raises(ConfigError, match="ground.half_extent"):
        normalise_render_conf({"ground": {"half_extent": [0, 2]}})
    with pytest.raises(ConfigError, match="ground.texture.kind"):
        normalise_render_conf({"ground": {"texture": {"kind": "marble"}}})
