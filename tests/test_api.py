"""The Python API (`adapt.finetune`, `adapt.evaluate`, `adapt.load`) against the CLI, and the
pictures of `adapt match` / `adapt eval --draw` (RANSAC inliers green, outliers red)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import adapt
from adapt.cli import main
from adapt.evaluation.viz import GREEN, RED, draw_pose_matches, pose_title
from synth.config import ConfigError
from synth.dataset import read_image

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def meshes(demo_meshes) -> Path:
    return demo_meshes  # read only: 1 training, 1 validation and 2 test objects


@pytest.fixture(scope="module")
def trained(tiny_finetune) -> tuple[Path, Path, dict, dict]:
    return tiny_finetune  # adapt.finetune(meshes=..., out=..., **dotted overrides)


def test_finetune_from_python_uses_the_cli_config(trained):
    from adapt.jobs.recipe import build_config

    ckpt, cache, summary, tiny = trained
    assert summary["steps"] == 2 and summary["out"] == str(ckpt)
    card = json.loads((ckpt / "card.json").read_text())
    words = [f"{k}={v}" for k, v in {**tiny, "data.cache_dir": cache}.items()]
    cli = build_config("quick", words)  # what `adapt finetune ... key=value` builds
    assert card["steps"] == 2 and card["recipe"]["train"]["steps"] == 2
    assert {s: card["recipe"][s] for s in ("data", "render", "train")} == {
        s: cli[s] for s in ("data", "render", "train")}  # fmt: skip


def test_unknown_override_is_an_error(meshes, tmp_path):
    with pytest.raises(ConfigError, match="stepz"):
        adapt.finetune(meshes=meshes, out=tmp_path, progress=False, **{"train.stepz": 1})


def test_evaluate_from_python_equals_the_cli(trained, meshes, tmp_path, monkeypatch):
    ckpt, cache, _, tiny = trained
    ev = {k: v for k, v in tiny.items() if k.startswith(("render.", "features."))}
    ev.update({"eval.pairs_per_object": 1, "data.cache_dir": str(cache)})
    drawn = []

    def spy(image0, image1, p0, p1, inliers, rot_err, out, label=""):
        drawn.append((Path(out).name.split("_")[0], label, len(p0), inliers, rot_err))
        return draw_pose_matches(image0, image1, p0, p1, inliers, rot_err, out, label)

    monkeypatch.setattr("adapt.evaluation.viz.draw_pose_matches", spy)
    res = adapt.evaluate(ckpt, out=tmp_path / "py", meshes=meshes, progress=False, draw=1, **ev)
    args = ["eval", "--meshes", str(meshes), "--ckpt", str(ckpt), "--out", str(tmp_path / "cli"),
            "--quiet", *(f"{k}={v}" for k, v in ev.items())]  # fmt: skip
    assert main(args) == 0
    cli = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert res["pairs"] == cli["pairs"] and res["config"] == cli["config"]
    # one picture per subset, showing the outcome that results.json scores
    assert sorted(p.name for p in (tmp_path / "py" / "matches").iterdir()) == [
        "easy_01.png", "hard_01.png"]  # fmt: skip
    rows = {(r["subset"], r["pair_id"]): r for r in res["pairs"]}
    assert len(drawn) == 2
    for subset, label, n, inliers, rot_err in drawn:
        row = rows[(subset, label.split(" ")[0])]
        expected = row["rot_err"]
        assert rot_err == (np.inf if expected is None else pytest.approx(expected))
        assert n == row["n_matches"]
        if inliers is None:  # no pose, no inliers
            assert expected is None
        else:
            assert len(inliers) == n and int(inliers.sum()) == row["n_inliers"]


def test_match_command_draws_inliers(trained, tmp_path, capsys):
    ckpt, cache, _, _ = trained
    img = next(cache.rglob("image0.png"))
    out = tmp_path / "m.png"
    assert main(["match", str(img), str(img.with_name("image1.png")), "--ckpt", str(ckpt),
                 "--out", str(out)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "matches" in printed and ("inliers" in printed or "no epipolar model" in printed)
    assert read_image(out).shape[0] > read_image(img).shape[0]  # the pair below a title band


def test_match_takes_what_load_takes_and_names_what_it_was_given(trained, tmp_path, capsys):
    """`adapt match --ckpt` reads a safetensors export and a matcher name as adapt.load does
    (the same matches), and a file that is neither is named as typed."""
    ckpt, cache, _, _ = trained
    img0 = next(cache.rglob("image0.png"))
    img1 = img0.with_name("image1.png")
    export = tmp_path / "m.safetensors"
    assert main(["export", str(ckpt), "--format", "safetensors", "--out", str(export)]) == 0
    a = adapt.load(ckpt).match(img0, img1)["matches"]
    assert torch.equal(adapt.load(export).match(img0, img1)["matches"], a)
    capsys.readouterr()
    assert main(["match", str(img0), str(img1), "--ckpt", str(export),
                 "--out", str(tmp_path / "e.png")]) == 0  # fmt: skip
    assert capsys.readouterr().out.startswith(f"{len(a)} matches")
    zero = adapt.load("lightglue").match(img0, img1)
    assert zero["matches"].shape[1] == 2 and len(zero["matches"]) > 0
    assert main(["match", str(img0), str(img1), "--ckpt", str(img0),
                 "--out", str(tmp_path / "x.png")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert f"{img0} (a file) has no card.json beside it" in err


def test_pose_pictures_colour_inliers_and_outliers(tmp_path):
    img = np.zeros((40, 40, 3), np.uint8)
    p = np.array([[5.0, 5.0], [30.0, 30.0]])
    path = draw_pose_matches(img, img, p, p, np.array([True, False]), 3.25, tmp_path / "a.png")
    pic = read_image(path)
    assert (pic == GREEN).all(-1).any() and (pic == RED).all(-1).any()
    pic = read_image(draw_pose_matches(img, img, p, p, None, np.inf, tmp_path / "b.png"))
    assert not (pic == GREEN).all(-1).any() and (pic == RED).all(-1).any()
    assert pose_title("x", 2, np.array([True, False]), 3.25) == (
        "x: 2 matches, 1 inliers, rot. err 3.2 deg")  # fmt: skip
    assert pose_title("x", 2, None, np.inf) == "x: 2 matches, pose failed"


def test_every_listed_image_form_reads_the_same_pixels():
    """Paths aside, the forms the README lists give the same H x W x 3 uint8 image; an
    ambiguous or out-of-range one is refused with what to pass."""
    from adapt.api import as_rgb

    rng = np.random.default_rng(0)
    hwc = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    chw = torch.from_numpy(hwc).permute(2, 0, 1).contiguous()  # torchvision's read_image
    forms = {
        "HxWx3 uint8": hwc,
        "HxWx3 uint8 tensor": torch.from_numpy(hwc),
        "CxHxW uint8 tensor": chw,
        "1xCxHxW uint8 tensor": chw[None],
        "CxHxW float tensor": chw.float() / 255.0,  # LightGlue's load_image
        "HxWx3 float array": hwc.astype(np.float32) / 255.0,
    }
    for name, form in forms.items():
        assert np.array_equal(as_rgb(form), hwc), name
    grey = hwc[..., 0]
    assert np.array_equal(as_rgb(grey), np.repeat(grey[..., None], 3, axis=2))
    assert np.array_equal(as_rgb(torch.from_numpy(grey)[None]), as_rgb(grey))
    for bad, message in (
        (chw.float(), "float pixels must lie in \\[0, 1\\]"),  # 0..255 floats: not clipped
        (np.zeros((3, 8, 3), np.uint8), "could be the first or the last"),
        (np.zeros((8, 8, 4), np.uint8), "drop an alpha channel"),
        (hwc.astype(np.uint16), "expected uint8 pixels"),
    ):
        with pytest.raises(ValueError, match=message):
            as_rgb(bad)
