"""DINOv2 guidance: official checkpoint layout, preprocessing, keypoint sampling, weight lookup.

The official weights cannot be downloaded here; a ViT-S/14 checkpoint with random weights in the
exact official key layout stands in for them.
"""

from __future__ import annotations

import pytest
import torch

from adapt.core.weights import WeightsNotFound
from adapt.features import dino as dino_mod
from adapt.features.dino import DINOV2_SPECS, DinoV2, DinoViT, spec_from_state_dict

H, W = 120, 160


def official_layout(model: str) -> dict[str, tuple[int, ...]]:
    """Keys and shapes of ``dinov2_<model>_pretrain.pth`` as released by Meta."""
    dim, depth = {
        "vits14": (384, 12),
        "vitb14": (768, 12),
        "vitl14": (1024, 24),
        "vitg14": (1536, 40),
    }[model]
    out = {
        "cls_token": (1, 1, dim),
        "pos_embed": (1, 1 + 37 * 37, dim),
        "mask_token": (1, dim),
        "patch_embed.proj.weight": (dim, 3, 14, 14),
        "patch_embed.proj.bias": (dim,),
        "norm.weight": (dim,),
        "norm.bias": (dim,),
    }
    for i in range(depth):
        p = f"blocks.{i}."
        out.update(
            {
                p + "norm1.weight": (dim,),
                p + "norm1.bias": (dim,),
                p + "attn.qkv.weight": (3 * dim, dim),
                p + "attn.qkv.bias": (3 * dim,),
                p + "attn.proj.weight": (dim, dim),
                p + "attn.proj.bias": (dim,),
                p + "ls1.gamma": (dim,),
                p + "norm2.weight": (dim,),
                p + "norm2.bias": (dim,),
                p + "ls2.gamma": (dim,),
            }
        )
        if model == "vitg14":  # SwiGLU, hidden 4096
            out.update(
                {
                    p + "mlp.w12.weight": (8192, dim),
                    p + "mlp.w12.bias": (8192,),
                    p + "mlp.w3.weight": (dim, 4096),
                    p + "mlp.w3.bias": (dim,),
                }
            )
        else:
            out.update(
                {
                    p + "mlp.fc1.weight": (4 * dim, dim),
                    p + "mlp.fc1.bias": (4 * dim,),
                    p + "mlp.fc2.weight": (dim, 4 * dim),
                    p + "mlp.fc2.bias": (dim,),
                }
            )
    return out


def random_checkpoint(model: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, shape in official_layout(model).items():
        if k.endswith(("norm1.weight", "norm2.weight")) or k == "norm.weight":
            sd[k] = 1 + 0.1 * torch.randn(shape, generator=g)
        elif k.endswith("gamma"):
            sd[k] = 0.1 + 0.05 * torch.randn(shape, generator=g)
        else:
            sd[k] = 0.02 * torch.randn(shape, generator=g)
    return sd


@pytest.fixture(scope="module")
def vits_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("dino") / "dinov2_vits14_pretrain.pth"
    sd = random_checkpoint("vits14")
    torch.save(sd, path)
    return path, sd


@pytest.fixture(scope="module")
def dino(vits_ckpt):
    return DinoV2({"model": "vits14", "weights": str(vits_ckpt[0])})


@pytest.mark.parametrize("model", ["vits14", "vitb14", "vitl14", "vitg14"])
def test_architecture_matches_official_layout(model):
    with torch.device("meta"):  # shapes only: ViT-g would need 4.4 GB
        vit = DinoViT(DINOV2_SPECS[model])
    got = {k: tuple(v.shape) for k, v in vit.state_dict().items()}
    assert got == official_layout(model)


def test_loads_strictly_and_infers_architecture(vits_ckpt, dino):
    path, sd = vits_ckpt
    assert spec_from_state_dict(sd) == DINOV2_SPECS["vits14"]
    own = dino.vit.state_dict()
    assert set(own) == set(sd) and all(torch.equal(own[k], sd[k]) for k in sd)
    assert dino.feature_dim == 384
    with pytest.raises(ValueError, match="width 384"):
        DinoV2({"model": "vitb14", "weights": str(path)})


def test_forward_shape_and_frozen(dino):
    torch.manual_seed(0)
    img = torch.rand(2, 3, H, W)
    kp = torch.rand(2, 7, 2) * torch.tensor([W - 1, H - 1])
    out = dino(img, kp)
    assert out.shape == (2, 7, 384) and torch.isfinite(out).all()
    assert not any(p.requires_grad for p in dino.parameters())
    dino.train()
    assert not dino.training


def test_resize_rule_matches_omniglue(dino):
    # release: shrink the long side to 630 (never enlarge), floor both sides to multiples of 14
    assert dino.resized_size(480, 640) == (462, 630)  # 45 x 33 patches
    assert dino.resized_size(640, 480) == (630, 462)
    assert dino.resized_size(120, 160) == (112, 154)
    up = DinoV2({"model": "vits14", "weights": str(dino.weights_path), "upscale": True})
    assert up.resized_size(120, 160) == (462, 630)


def test_patch_centre_samples_its_token(dino):
    torch.manual_seed(1)
    img = torch.rand(1, 3, H, W)
    feats = dino.patch_features(img)
    h, w = feats.shape[-2:]
    assert (h, w) == (8, 11)
    ij = [(0, 0), (3, 5), (7, 10), (2, 9)]
    # patch (i, j) centre in original pixels: x = (j + 0.5) W / w - 0.5
    kp = torch.tensor([[[(j + 0.5) * W / w - 0.5, (i + 0.5) * H / h - 0.5] for i, j in ij]])
    got = dino.sample(feats, kp, (H, W))[0]
    want = torch.stack([feats[0, :, i, j] for i, j in ij])
    assert torch.allclose(got, want, atol=1e-5)
    # halfway between two horizontal neighbours: their mean
    mid = torch.tensor([[[(3 + 1.0) * W / w - 0.5, (2 + 0.5) * H / h - 0.5]]])
    avg = (feats[0, :, 2, 3] + feats[0, :, 2, 4]) / 2
    assert torch.allclose(dino.sample(feats, mid, (H, W))[0, 0], avg, atol=1e-5)
    # the full forward samples the same map
    assert torch.allclose(dino(img, kp)[0], want, atol=1e-5)


def test_omniglue_grid_convention(vits_ckpt):
    og = DinoV2({"model": "vits14", "weights": str(vits_ckpt[0]), "grid": "omniglue"})
    torch.manual_seed(2)
    feats = torch.randn(1, 5, 8, 11)
    # release: patch j at x = j W / w, clamped at the last patch
    kp = torch.tensor([[[0.0, 0.0], [3 * W / 11, 2 * H / 8], [W - 1.0, H - 1.0]]])
    got = og.sample(feats, kp, (H, W))[0]
    want = torch.stack([feats[0, :, 0, 0], feats[0, :, 2, 3], feats[0, :, 7, 10]])
    assert torch.allclose(got, want, atol=1e-5)


def test_pos_embed_unchanged_at_pretrain_grid(dino):
    assert dino.vit.interpolate_pos_encoding(37, 37) is dino.vit.pos_embed
    assert dino.vit.interpolate_pos_encoding(33, 45).shape == (1, 1 + 33 * 45, 384)


def test_equals_kornia_vendored_dinov2(vits_ckpt, dino, monkeypatch):
    """Same numbers as the official DINOv2 code (kornia's copy inside DeDoDe)."""
    ref_mod = pytest.importorskip("kornia.feature.dedode.transformer.dinov2")
    # its truncated-normal init is slow on CPU and overwritten anyway
    monkeypatch.setattr(ref_mod.DinoVisionTransformer, "init_weights", lambda self: None)
    ref = ref_mod.vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0)
    ref.load_state_dict(vits_ckpt[1])
    ref.eval()
    torch.manual_seed(3)
    x = torch.randn(1, 3, 112, 154)
    with torch.no_grad():
        want = ref.get_intermediate_layers(x, n=1, reshape=True, norm=True)[0]
        got = dino.vit(x)
    assert torch.allclose(got, want, atol=1e-5)


def test_missing_weights_message(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def no_network(url, timeout=3.0):
        raise AssertionError("a download was attempted")

    monkeypatch.setattr(dino_mod, "_network_allows", no_network)
    with pytest.raises(WeightsNotFound) as e:
        DinoV2({"download": False})
    msg = str(e.value)
    place = str(tmp_path / "hub" / "checkpoints" / "dinov2_vitb14_pretrain.pth")
    assert "dinov2_vitb14_pretrain.pth" in msg and place in msg
    assert "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth" in msg
    assert "Put it at" in msg
    # an explicit path is the only place looked at, and never triggers a download
    with pytest.raises(WeightsNotFound, match="nope.pth"):
        DinoV2({"model": "vitl14", "weights": str(tmp_path / "nope.pth")})


def test_download_gives_up_without_network(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(dino_mod, "_network_allows", lambda url, timeout=3.0: False)
    with pytest.raises(WeightsNotFound, match="no network"):
        DinoV2({"model": "vits14"})


def test_found_in_hub_cache(vits_ckpt, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    d = tmp_path / "hub" / "checkpoints"
    d.mkdir(parents=True)
    (d / "dinov2_vits14_pretrain.pth").symlink_to(vits_ckpt[0])
    assert DinoV2({"model": "vits14", "download": False}).weights_path.parent == d


def test_a_download_lands_in_the_hub_cache_and_is_used(vits_ckpt, tmp_path, monkeypatch):
    """The official file is fetched into torch hub's checkpoint folder (created if missing),
    not deserialised there, and the model then loads it from that folder."""
    import shutil

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(dino_mod, "_network_allows", lambda url, timeout=3.0: True)
    fetched = []

    def fake_download(url, dst, progress=True):
        fetched.append((url, dst))
        shutil.copy(vits_ckpt[0], dst)

    monkeypatch.setattr(torch.hub, "download_url_to_file", fake_download)
    model = DinoV2({"model": "vits14"})
    dest = tmp_path / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth"
    assert fetched == [(dino_mod.dinov2_url("vits14"), str(dest))]
    assert model.weights_path == dest
