"""Photo-like renders: camera effects (synth.effects) and Debian photo backgrounds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from synth.config import ConfigError
from synth.dataset import PairDataset, read_depth, read_image
from synth.effects import CameraEffects, apply_effects, motion_kernel
from synth.photos import DEBIAN_PHOTOS
from synth.pipeline import normalise_render_conf, render_identity, run_render
from synth.render import BackgroundSampler

ALL_ON = {name: {"prob": 1.0} for name in CameraEffects.default_conf}


def textured(h: int = 96, w: int = 128) -> np.ndarray:
    """A sharp, mid-grey checkerboard with colour (every effect changes it measurably)."""
    y, x = np.mgrid[0:h, 0:w]
    board = ((x // 8 + y // 8) % 2).astype(np.float32)
    img = np.stack([0.3 + 0.4 * board, 0.5 * np.ones_like(board), 0.7 - 0.4 * board], -1)
    return (img * 255).astype(np.uint8)


def test_effects_are_off_by_default_and_return_the_view_itself():
    fx = CameraEffects()
    assert not fx.enabled
    img = textured()
    assert fx.apply(np.random.default_rng(0), img) is img
    assert apply_effects(img, {}) is img


def edge_energy(img: np.ndarray, axis: int = 1) -> float:
    """Mean squared step of the red channel along ``axis`` (blur spreads a step: it drops)."""
    return float((np.diff(img[..., 0].astype(float), axis=axis) ** 2).mean())


@pytest.mark.parametrize(
    "name, value, check",
    [
        ("exposure", 1.0, lambda a, b: b.mean() > a.mean() + 20),  # one stop brighter
        ("exposure", -1.0, lambda a, b: b.mean() < a.mean() - 20),
        ("white_balance", 0.2, lambda a, b: b[..., 0].mean() > a[..., 0].mean() + 5
         and b[..., 2].mean() < a[..., 2].mean() - 5),  # warmer
        ("vignetting", 0.4, lambda a, b: abs(int(b[48, 64, 1]) - int(a[48, 64, 1])) <= 1
         and b[0, 0, 1] < a[0, 0, 1] - 10),  # centre kept, corners darker
        ("defocus", 1.5, lambda a, b: edge_energy(b) < 0.6 * edge_energy(a)),
        ("motion_blur", (7.0, 0.0), lambda a, b: edge_energy(b) < 0.6 * edge_energy(a)),
        ("motion_blur", (7.0, 90.0), lambda a, b: edge_energy(b, 0) / edge_energy(a, 0)
         < 0.8 * edge_energy(b, 1) / edge_energy(a, 1)),  # vertical: blurs along y the most
        ("noise", (4.0, 0.3, 0), lambda a, b: 3 < (b.astype(float) - a).std() < 8
         and abs((b.astype(float) - a).mean()) < 0.5),  # zero-mean noise of about that std
        ("jpeg", 30, lambda a, b: 0 < np.abs(b.astype(float) - a).mean() < 25),
    ],
)  # fmt: skip
def test_each_effect_does_what_it_says(name, value, check):
    img = textured()
    out = apply_effects(img, {name: value})
    assert out.shape == img.shape and out.dtype == np.uint8
    assert check(img, out), name


def test_motion_kernel_is_a_normalised_line():
    k = motion_kernel(7.0, 0.0)
    assert k.shape == (7, 7) and k.sum() == pytest.approx(1.0)
    assert np.allclose(k[3], 1 / 7) and k[3].sum() == pytest.approx(1.0)  # one row, even
    diagonal = motion_kernel(7.0, 45.0)
    assert np.trace(diagonal) > 0.6  # mostly on the diagonal


def test_draws_are_independent_of_the_other_probabilities():
    """Switching one effect on draws its parameters the same way as with all on, so an
    ablation changes one thing."""
    alone = CameraEffects({"defocus": {"prob": 1.0}}).draw(np.random.default_rng(3))
    together = CameraEffects(ALL_ON).draw(np.random.default_rng(3))
    assert set(alone) == {"defocus"} and alone["defocus"] == together["defocus"]
    assert set(together) == set(CameraEffects.default_conf)


@pytest.mark.parametrize(
    "override",
    [{"noise": {"prob": 1.5}}, {"jpeg": {"quality": [90, 50]}}, {"defocus": {"sigma": [0, 1]}},
     {"blur": {"prob": 1}}],
)  # fmt: skip
def test_bad_effect_settings_are_config_errors(override):
    with pytest.raises(ConfigError):
        CameraEffects(override)


@pytest.fixture(scope="module")
def two_renders(demo_meshes, tmp_path_factory):
    """One mesh rendered without and with every effect, same seed."""
    import shutil
    from pathlib import Path

    root = tmp_path_factory.mktemp("effects")
    meshes = root / "meshes"
    folder = sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[0]
    shutil.copytree(folder, meshes / folder.relative_to(demo_meshes))
    base = {"pairs_per_mesh": 2, "camera": {"width": 160, "height": 120, "baseline": "easy"},
            "min_correspondences": 300}  # fmt: skip
    plain = normalise_render_conf(base)
    effects = normalise_render_conf({**base, "effects": ALL_ON})
    run_render(meshes, root / "plain", plain, progress=False)
    run_render(meshes, root / "fx", effects, progress=False)
    return root, plain, effects


def test_effects_change_the_images_and_nothing_else(two_renders):
    """Same cameras, depth, masks and records: the ground truth stays exact."""
    root, _, _ = two_renders
    a, b = PairDataset(root / "plain"), PairDataset(root / "fx")
    assert len(a) == len(b) == 2
    for ra, rb in zip(a.records, b.records):
        assert ra.T_1_0 == rb.T_1_0 and ra.K0 == rb.K0 and ra.angle_deg == rb.angle_deg
        for v in (0, 1):
            da = read_depth(root / "plain" / ra.files[f"depth{v}"])
            db = read_depth(root / "fx" / rb.files[f"depth{v}"])
            assert np.array_equal(da, db)
            ia = read_image(root / "plain" / ra.files[f"image{v}"]).astype(float)
            ib = read_image(root / "fx" / rb.files[f"image{v}"]).astype(float)
            assert np.abs(ia - ib).mean() > 1.0


def test_effects_off_leave_the_render_identity_unchanged(two_renders):
    """Renders and caches made before the effects existed stay valid; effects on are another
    identity (another cache folder)."""
    root, plain, effects = two_renders
    assert "effects" not in render_identity(plain)
    assert render_identity(effects)["effects"]["noise"]["prob"] == 1.0
    info = json.loads((root / "plain" / "dataset.json").read_text())
    assert "effects" not in json.dumps(info)
    tweaked = normalise_render_conf({"effects": {"noise": {"std": [2, 3]}}})  # still off
    assert render_identity(tweaked) == render_identity(normalise_render_conf({}))


def test_debian_backgrounds_are_shrunk_photos():
    installed = [f for _, f in DEBIAN_PHOTOS if __import__("os").path.isfile(f)]
    if len(installed) < len(DEBIAN_PHOTOS):
        pytest.skip("Debian photo packages not installed (make pretrain-data)")
    sampler = BackgroundSampler({"kind": "images", "image_dir": "debian"})
    assert len(sampler.images) == len(DEBIAN_PHOTOS)
    rng = np.random.default_rng(0)
    bg = sampler.sample(rng, 120, 160)
    assert bg.shape == (120, 160, 3) and bg.std() > 5
    assert all(max(im.shape[:2]) <= sampler.MAX_SIDE for im in sampler._decoded.values())
    again = BackgroundSampler({"kind": "images", "image_dir": "debian"})
    assert np.array_equal(again.sample(np.random.default_rng(0), 120, 160), bg)
