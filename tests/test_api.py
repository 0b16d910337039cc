"""The Python API (`adapt.finetune`, `adapt.evaluate`, `adapt.load`) against the CLI, and the
pictures of `adapt match` / `adapt eval --draw` (RANSAC inliers green, outliers red)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import adapt
from adapt.cli import main
from adapt.viz import GREEN, RED, draw_pose_matches, pose_title
from synth.config import ConfigError
from synth.dataset import read_image

TINY = {
    "data.instances": 1, "data.val_instances": 1, "data.pairs.easy": 1, "data.pairs.hard": 1,
    "data.val_pairs.easy": 1, "data.val_pairs.hard": 0, "render.camera.width": 192,
    "render.camera.height": 144, "render.min_correspondences": 300,
    "features.extractor.max_keypoints": 96, "data.train_keypoints": 64, "train.steps": 2,
    "train.batch_size": 2, "train.val_every": 2, "train.num_workers": 0,
}  # fmt: skip


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def meshes(demo_meshes) -> Path:
    return demo_meshes  # read only: 1 training, 1 validation and 2 test objects


@pytest.fixture(scope="module")
def trained(meshes, tmp_path_factory) -> tuple[Path, Path, dict]:
    tmp = tmp_path_factory.mktemp("api")
    cache = tmp / "cache"
    summary = adapt.finetune(meshes=meshes, out=tmp / "ckpt", progress=False,
                             data={"cache_dir": str(cache)}, **TINY)  # fmt: skip
    return tmp / "ckpt", cache, summary


def test_finetune_from_python_uses_the_cli_config(trained):
    from adapt.recipe import build_config

    ckpt, cache, summary = trained
    assert summary["steps"] == 2 and summary["out"] == str(ckpt)
    card = json.loads((ckpt / "card.json").read_text())
    words = [f"{k}={v}" for k, v in {**TINY, "data.cache_dir": cache}.items()]
    cli = build_config("quick", words)  # what `adapt finetune ... key=value` builds
    assert card["steps"] == 2 and card["recipe"]["train"]["steps"] == 2
    assert {s: card["recipe"][s] for s in ("data", "render", "train")} == {
        s: cli[s] for s in ("data", "render", "train")}  # fmt: skip


def test_unknown_override_is_an_error(meshes, tmp_path):
    with pytest.raises(ConfigError, match="stepz"):
        adapt.finetune(meshes=meshes, out=tmp_path, progress=False, **{"train.stepz": 1})


def test_evaluate_from_python_equals_the_cli(trained, meshes, tmp_path, monkeypatch):
    ckpt, cache, _ = trained
    ev = {k: v for k, v in TINY.items() if k.startswith(("render.", "features."))}
    ev.update({"eval.pairs_per_object": 1, "data.cache_dir": str(cache)})
    drawn = []

    def spy(image0, image1, p0, p1, inliers, rot_err, out, label=""):
        drawn.append((Path(out).name.split("_")[0], label, len(p0), inliers, rot_err))
        return draw_pose_matches(image0, image1, p0, p1, inliers, rot_err, out, label)

    monkeypatch.setattr("adapt.viz.draw_pose_matches", spy)
    res = adapt.evaluate(ckpt, out=tmp_path / "py", meshes=meshes, progress=False, draw=1, **ev)
    args = ["eval", "--meshes", str(meshes), "--ckpt", str(ckpt), "--out", str(tmp_path / "cli"),
            "--quiet", *(f"{k}={v}" for k, v in ev.items())]  # fmt: skip
    assert main(args) == 0
    cli = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert res["pairs"] == cli["pairs"] and res["config"] == cli["config"]
    # one picture per subset, showing the outcome that results.json scores
    assert sorted(p.name for p in (tmp_path / "py" / "matches").iterdir()) == [
        "easy_01.png", "hard_01.png"]  # fmt: skip
    rot = {(r["subset"], r["pair_id"]): r["rot_err"] for r in res["pairs"]}
    assert len(drawn) == 2
    for subset, label, n, inliers, rot_err in drawn:
        expected = rot[(subset, label.split(" ")[0])]
        assert rot_err == (np.inf if expected is None else pytest.approx(expected))
        assert inliers is None or (len(inliers) == n and inliers.sum() <= n)


def test_match_command_draws_inliers(trained, tmp_path, capsys):
    ckpt, cache, _ = trained
    img = next(cache.rglob("image0.png"))
    out = tmp_path / "m.png"
    assert main(["match", str(img), str(img.with_name("image1.png")), "--ckpt", str(ckpt),
                 "--out", str(out)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "matches" in printed and ("inliers" in printed or "no epipolar model" in printed)
    assert read_image(out).shape[0] > read_image(img).shape[0]  # the pair below a title band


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
