"""The pretraining corpus of the shipped bases: Debian photos, procedural photo-textured scenes
and their rendered stage, and the warm start from LightGlue."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.feature.lightglue import LightGlue as KorniaLightGlue
from photos import noise_photo

from adapt.cli import main
from adapt.models import get_matcher
from adapt.models.warm_start import lightglue_state, split_wqkv, warm_start_from_lightglue
from adapt.pairs.homography import ImageSource
from synth.meshes import load_mesh, scan_meshes
from synth.photos import DEBIAN_PHOTO_PACKAGES, DEBIAN_PHOTOS, debian_photos
from synth.procedural import photo_texture, scene_mesh, write_scene_meshes


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("photos")
    for k in range(6):
        cv2.imwrite(str(root / f"p{k}.png"), noise_photo(180, 240, k))
    return root


# ----------------------------------------------------------------------------- photos
def test_debian_corpus_lists_photos_of_known_packages():
    assert len(DEBIAN_PHOTOS) >= 30
    assert {p for p, _ in DEBIAN_PHOTOS} == set(DEBIAN_PHOTO_PACKAGES)
    paths = [f for _, f in DEBIAN_PHOTOS]
    assert len(set(paths)) == len(paths)
    assert all(f.startswith("/usr/share/") for f in paths)


def test_debian_corpus_missing_names_the_setup_step(monkeypatch):
    monkeypatch.setattr(
        "synth.photos.DEBIAN_PHOTOS", (("no-such-package", "/usr/share/none/x.jpg"),)
    )
    with pytest.raises(FileNotFoundError, match="make pretrain-data"):
        debian_photos(strict=True)
    assert debian_photos(strict=False) == []


@pytest.mark.skipif(not Path(DEBIAN_PHOTOS[0][1]).is_file(), reason="make pretrain-data not run")
def test_debian_source_loads_downscaled_photos():
    src = ImageSource("debian", max_side=800)
    assert len(src) == len(DEBIAN_PHOTOS)
    img = src.load(src.names[0])
    assert img.dtype == np.uint8 and img.ndim == 3 and max(img.shape[:2]) <= 800


def test_folder_images_are_downscaled_to_max_side(tmp_path):
    cv2.imwrite(str(tmp_path / "big.png"), noise_photo(600, 1000, 0))
    cv2.imwrite(str(tmp_path / "small.png"), noise_photo(90, 120, 1))
    src = ImageSource(tmp_path, max_side=500)
    assert src.load("big.png").shape == (300, 500, 3)
    assert src.load("small.png").shape == (90, 120, 3)


# ----------------------------------------------------------------------------- scenes
def test_scene_mesh_tiles_each_object_texture(photo_dir):
    photos = [cv2.imread(str(p))[..., ::-1].copy() for p in sorted(photo_dir.glob("*.png"))]
    rng = np.random.default_rng(0)
    mesh = scene_mesh(rng, photo_texture(photos), n_objects=(3, 3))
    uv = np.asarray(mesh.visual.uv)
    assert uv.min() >= 0 and uv.max() <= 1
    atlas = np.asarray(mesh.visual.material.image)
    assert atlas.shape[0] == atlas.shape[1] == 2 * 512  # 3 objects -> a 2 x 2 grid of tiles
    # every face's UVs stay inside one tile (no texture bleeds across objects)
    tile = np.floor(uv[mesh.faces] * 2 - 1e-9).astype(int)
    assert (tile == tile[:, :1]).all()
    assert len(np.unique(tile[:, 0], axis=0)) == 3
    assert np.allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1, atol=1e-5)


def test_scene_meshes_are_deterministic_and_load(photo_dir, tmp_path):
    photos = [cv2.imread(str(p))[..., ::-1].copy() for p in sorted(photo_dir.glob("*.png"))]
    a = write_scene_meshes(tmp_path / "a", photos, 2, seed=3)
    b = write_scene_meshes(tmp_path / "b", photos, 2, seed=3)
    for fa, fb in zip(a, b):
        for name in ("model.obj", "texture.png"):
            assert (fa / name).read_bytes() == (fb / name).read_bytes()
    records = scan_meshes(tmp_path / "a")
    assert [r.category for r in records] == ["scene", "scene"]
    loaded = load_mesh(records[0])
    assert len(loaded.mesh.faces) > 100


def test_scene_stage_renders_labels_and_trains(photo_dir, tmp_path, capsys):
    """`adapt scenes` then `adapt pretrain --scenes`: rendered pairs labelled from depth, the
    held-out photos of the homography split left out of textures and backgrounds."""
    out = tmp_path / "scenes"
    assert main(["scenes", "--out", str(out), "--images", str(photo_dir), "--n", "3",
                 "--val-images", "1", "--test-images", "1"]) == 0  # fmt: skip
    info = json.loads((out / "scenes.json").read_text())
    assert len(info["photos"]) == 4 and len(list((out / "backgrounds").glob("*.jpg"))) == 4
    run = tmp_path / "run"
    args = [
        "pretrain", "--scenes", str(out), "--matcher", "superglue", "--out", str(run), "--quiet",
        "--recipe", "pretrain_base_scenes",
        "data.scenes.val_scenes=1", "data.scenes.pairs={'15,45': 1, '45,60': 0, '60,90': 1}",
        "data.scenes.val_pairs={'15,45': 1, '60,90': 0}",
        "data.scenes.render.min_correspondences=100",
        "data.scenes.render.camera.width=160", "data.scenes.render.camera.height=120",
        f"data.cache_dir={tmp_path / 'cache'}", "features.extractor.max_keypoints=64",
        "matcher.size=cpu-small", "matcher.dim=32", "matcher.n_layers=1", "init.source=scratch",
        "matcher.sinkhorn_iters=10", "train.steps=2", "train.val_every=2", "train.device=cpu",
    ]  # fmt: skip
    assert main(args) == 0
    card = json.loads((run / "card.json").read_text())
    assert card["data"]["source"] == "scenes"
    assert card["data"]["pairs"] == {"train": 4, "val": 1}
    assert len(card["data"]["split"]["val"]) == 1
    assert card["data"]["render"]["background"]["kind"] == "images"
    assert "val/f1" in (run / "metrics.jsonl").read_text()


# ----------------------------------------------------------------------------- warm start
def test_split_wqkv_matches_kornia_head_layout():
    torch.manual_seed(0)
    net = KorniaLightGlue(features=None, input_dim=32, descriptor_dim=32, num_heads=4, n_layers=1)
    attn = net.transformers[0].self_attn
    x = torch.randn(1, 7, 32)
    qkv = attn.Wqkv(x).unflatten(-1, (4, -1, 3)).transpose(1, 2)  # kornia's own split
    ws = split_wqkv(attn.Wqkv.weight, 4)
    bs = split_wqkv(attn.Wqkv.bias, 4)
    for j in range(3):
        ours = F.linear(x, ws[j], bs[j]).unflatten(-1, (4, -1)).transpose(1, 2)
        assert torch.allclose(ours, qkv[..., j], atol=1e-6)


def test_warm_start_copies_lightglue_cross_attention():
    state = lightglue_state("aliked")
    model = get_matcher("omniglue", {"size": "paper", "guidance": "none", "mlp_activation": "gelu"})
    copied = warm_start_from_lightglue(model, state)
    assert "layers.8" in copied and "head.final_proj" in copied
    assert torch.equal(model.input_proj.weight, state["input_proj.weight"])
    assert model.pos_encoder[-1].weight.abs().sum() == 0  # positions start switched off
    # with LightGlue's activation, a cross-attention block computes exactly LightGlue's update
    net = KorniaLightGlue(features=None, input_dim=128)
    net.load_state_dict({**state, "confidence_thresholds": net.confidence_thresholds})
    torch.manual_seed(0)
    x0, x1 = torch.randn(1, 9, 256), torch.randn(1, 11, 256)
    ref0, ref1 = net.transformers[3].cross_attn(x0, x1)
    ca = model.layers[3].cross_attn
    ones0, ones1 = torch.ones(1, 9, dtype=torch.bool), torch.ones(1, 11, dtype=torch.bool)
    assert torch.allclose(ca(x0, x1, ones1), ref0, atol=1e-4)
    assert torch.allclose(ca(x1, x0, ones0), ref1, atol=1e-4)


def test_rotary_omniglue_warm_start_computes_lightglues_blocks():
    """pos_embed: rotary encodes positions as LightGlue does, so after the warm start all nine
    blocks (self-attention with rotary positions, then cross-attention) are LightGlue's."""
    from adapt.models.base import normalize_keypoints

    state = lightglue_state("aliked")
    model = get_matcher("omniglue", {"size": "paper", "guidance": "none", "pos_embed": "rotary",
                                     "mlp_activation": "gelu"})  # fmt: skip
    assert "pos_encoder" in warm_start_from_lightglue(model, state)
    net = KorniaLightGlue(features=None, input_dim=128)
    net.load_state_dict({**state, "confidence_thresholds": net.confidence_thresholds})
    torch.manual_seed(0)
    size = torch.tensor([[640.0, 480.0]])
    k0, k1 = torch.rand(1, 40, 2) * size, torch.rand(1, 33, 2) * size
    desc0, desc1 = torch.randn(1, 40, 128), torch.randn(1, 33, 128)
    data = {"keypoints0": k0, "keypoints1": k1, "descriptors0": desc0, "descriptors1": desc1,
            "image_size0": size, "image_size1": size}  # fmt: skip
    with torch.no_grad():
        d0, d1, r0, r1 = model.encode(data)
        ones0, ones1 = torch.ones(1, 40, dtype=torch.bool), torch.ones(1, 33, dtype=torch.bool)
        none = (None, None)
        for layer in model.layers:
            d0, d1 = layer(d0, d1, ones0, ones1, none, none, none, none, "dense", (r0, r1))
        y0, y1 = net.input_proj(desc0), net.input_proj(desc1)
        e0 = net.posenc(normalize_keypoints(k0, size))
        e1 = net.posenc(normalize_keypoints(k1, size))
        for block in net.transformers:
            y0, y1 = block(y0, y1, e0, e1)
    torch.testing.assert_close(d0, y0, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(d1, y1, atol=1e-4, rtol=1e-4)
    # the positions are used: without them (zero frequencies) the blocks give other output
    with torch.no_grad():
        model.pos_encoder.Wr.weight.zero_()
        z0, z1, r0, r1 = model.encode(data)
        for layer in model.layers:
            z0, z1 = layer(z0, z1, ones0, ones1, none, none, none, none, "dense", (r0, r1))
    assert (z0 - y0).abs().max() > 0.1


def test_omniglue_with_lightglues_head_starts_as_lightglue():
    """pos_embed: rotary with head: dual_softmax: the warm start copies every LightGlue weight
    it uses, so OmniGlue's log assignment and matches are LightGlue's (all layers, no exit)."""
    state = lightglue_state("aliked")
    model = get_matcher("omniglue", {"size": "paper", "guidance": "none", "pos_embed": "rotary",
                                     "mlp_activation": "gelu", "head": "dual_softmax",
                                     "filter_threshold": 0.05})  # fmt: skip
    assert "head.matchability" in warm_start_from_lightglue(model, state)
    lightglue = get_matcher("lightglue", {"depth_confidence": -1, "width_confidence": -1,
                                          "filter_threshold": 0.05})  # fmt: skip
    torch.manual_seed(0)
    size = torch.tensor([[640.0, 480.0]])
    k0, k1 = torch.rand(1, 40, 2) * size, torch.rand(1, 33, 2) * size
    desc0 = F.normalize(torch.randn(1, 40, 128), dim=-1)
    desc1 = torch.cat([desc0[:, :20] + 0.05 * torch.randn(1, 20, 128), torch.randn(1, 13, 128)], 1)
    k1[:, :20] = k0[:, :20] + 4.0
    data = {"keypoints0": k0, "keypoints1": k1, "descriptors0": desc0,
            "descriptors1": F.normalize(desc1, dim=-1), "image_size0": size,
            "image_size1": size}  # fmt: skip
    with torch.no_grad():
        ours, theirs = model.eval()(data), lightglue.eval()(data)
    torch.testing.assert_close(ours["log_assignment"], theirs["log_assignment"],
                               atol=1e-4, rtol=1e-4)  # fmt: skip
    assert (ours["matches0"] > -1).sum() > 5
    assert torch.equal(ours["matches0"], theirs["matches0"])
    paper_head = {"size": "paper", "guidance": "none", "pos_embed": "rotary"}
    sinkhorn = get_matcher("omniglue", {**paper_head, "mlp_activation": "gelu"})
    assert "head.matchability" not in warm_start_from_lightglue(sinkhorn, state)


def test_superglue_with_lightglues_head_starts_as_omniglue_without_positions():
    """SuperGlue's keypoint encoder starts at zero, so with head: dual_softmax its warm start is
    LightGlue's layers and head on appearance alone: OmniGlue's with pos_embed: none."""
    state = lightglue_state("aliked")
    common = {"size": "paper", "mlp_activation": "gelu", "head": "dual_softmax",
              "filter_threshold": 0.05}  # fmt: skip
    sg = get_matcher("superglue", common)
    og = get_matcher("omniglue", {**common, "guidance": "none", "pos_embed": "none"})
    assert "head.matchability" in warm_start_from_lightglue(sg, state)
    warm_start_from_lightglue(og, state)
    torch.manual_seed(1)
    size = torch.tensor([[640.0, 480.0]])
    k0, k1 = torch.rand(1, 30, 2) * size, torch.rand(1, 25, 2) * size
    desc0 = F.normalize(torch.randn(1, 30, 128), dim=-1)
    desc1 = torch.cat([desc0[:, :15] + 0.05 * torch.randn(1, 15, 128), torch.randn(1, 10, 128)], 1)
    data = {"keypoints0": k0, "keypoints1": k1, "descriptors0": desc0,
            "descriptors1": F.normalize(desc1, dim=-1), "image_size0": size,
            "image_size1": size}  # fmt: skip
    with torch.no_grad():
        a, b = sg.eval()(data), og.eval()(data)
    torch.testing.assert_close(a["log_assignment"], b["log_assignment"], atol=1e-4, rtol=1e-4)
    assert (a["matches0"] > -1).sum() > 5 and torch.equal(a["matches0"], b["matches0"])
    with pytest.raises(Exception, match="head"):
        get_matcher("superglue", {"head": "softmax"})


def test_warm_start_refuses_other_sizes():
    model = get_matcher("superglue", {"size": "cpu-small"})
    with pytest.raises(Exception, match="size: paper"):
        warm_start_from_lightglue(model, lightglue_state("aliked"))


def test_homography_pairs_keep_their_identity_when_counts_change(photo_dir):
    """A pair is (image, k): more pairs per image, or fewer images, keep the pairs both have
    (before, item i of a split drew from the global index, so changing pairs_per_image moved
    every pair and threw away the feature cache)."""
    from adapt.pairs.homography import HOMOGRAPHY_DEFAULTS, HomographyPairs, check_homography_conf

    src = ImageSource(photo_dir)
    conf = check_homography_conf({**HOMOGRAPHY_DEFAULTS, "size": [64, 48]})

    def pairs(names, per):
        return HomographyPairs(src, names, per, conf, None, None, 0, "train")

    two, three = pairs(src.names, 2), pairs(src.names, 3)
    for i, name in enumerate(src.names):
        for k in range(2):
            a, b = two.pair(2 * i + k), three.pair(3 * i + k)
            assert np.array_equal(a["H_0to1"], b["H_0to1"]), (name, k)
    fewer = pairs(src.names[2:], 2)
    assert np.array_equal(fewer.pair(0)["H_0to1"], two.pair(4)["H_0to1"])
