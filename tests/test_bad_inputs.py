"""Bad inputs of every kind (meshes, settings, paths, images, resources): each gets a named
error with its exit code (2 bad input, 1 failed run), the message names the object, key or file
and the fix, and the rest of a batch still runs. Every case builds its input in tmp_path."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from adapt.cli import main
from adapt.training import checkpoint as ckpt
from adapt.training.checkpoint_folder import MatchingPipeline, resize_long_side, to_original_pixels
from synth import dataset as ds
from synth.outputs import OutputPathError, check_output_dir, check_output_file
from synth.procedural import write_demo_meshes

#: A render of 1 small pair per object: ~0.2 s per pair on a CPU.
TINY_RENDER = ["--pairs-per-mesh", "1", "--quiet", "render.camera.width=64",
               "render.camera.height=48", "render.min_correspondences=50"]  # fmt: skip


@pytest.fixture()
def two_meshes(tmp_path) -> Path:
    """A box (good) and a sphere; tests break one of them."""
    root = tmp_path / "meshes"
    write_demo_meshes(root, n=2, seed=0)
    return root


def truncate(path: Path, size: int) -> None:
    path.write_bytes(path.read_bytes()[:size])


def render(meshes: Path, out: Path, *extra: str) -> int:
    return main(["render", "--meshes", str(meshes), "--out", str(out), *TINY_RENDER, *extra])


# ----------------------------------------------------------------------------- meshes
def test_truncated_texture_skips_that_object_and_renders_the_rest(two_meshes, tmp_path, capsys):
    truncate(two_meshes / "box" / "box_000" / "texture.png", 3000)
    assert render(two_meshes, tmp_path / "pairs") == 0
    out = capsys.readouterr().out
    assert "1 rendered" in out and "skipped objects (1)" in out
    assert "box/box_000" in out and "texture.png" in out and "truncated" in out
    assert "Fix:" in out


def test_truncated_texture_is_skipped_by_finetune_and_eval_checks(two_meshes):
    from adapt.jobs.finetune import check_loadable
    from synth.meshes import scan_meshes

    truncate(two_meshes / "box" / "box_000" / "texture.png", 3000)
    ok, errors = check_loadable(scan_meshes(two_meshes))
    assert [r.mesh_id for r in ok] == ["sphere/sphere_001"]
    assert "texture.png" in errors["box/box_000"]


def test_dangling_mesh_link_is_listed_not_silently_dropped(two_meshes, tmp_path, capsys):
    (two_meshes / "gone").mkdir()
    (two_meshes / "gone" / "model.obj").symlink_to(tmp_path / "nowhere.obj")
    assert render(two_meshes, tmp_path / "pairs") == 0
    out = capsys.readouterr().out
    assert "gone" in out and "symbolic link" in out and "2 rendered" in out


def test_meshes_given_a_file_says_so(two_meshes, tmp_path, capsys):
    mesh = two_meshes / "box" / "box_000" / "model.obj"
    assert render(mesh, tmp_path / "pairs") == 2
    err = capsys.readouterr().err
    assert err.startswith("adapt render: error: --meshes") and "is a file" in err
    assert str(mesh.parent) in err


# ----------------------------------------------------------------------------- settings
FINETUNE_BAD = [
    ("train.steps=abc", "train.steps", "an integer"),
    ("train.steps=2.5", "train.steps", "an integer"),
    ("train.lr=-1", "train.lr", "> 0"),
    ("data.val_instances=-1", "data.val_instances", ">= 0"),
    ("render.camera.width=0", "render.camera.width", ">= 8"),
    ("train.amp=maybe", "train.amp", "one of auto, off"),
]


@pytest.mark.parametrize("override,key,allowed", FINETUNE_BAD)
def test_bad_setting_fails_before_any_work(two_meshes, tmp_path, capsys, override, key, allowed):
    out = tmp_path / "ckpt"
    rc = main(["finetune", "--quiet", "--meshes", str(two_meshes), "--out", str(out),
               f"data.cache_dir={tmp_path / 'cache'}", override])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("adapt finetune: error: ")
    assert f"{key}=" in err and allowed in err and "Fix:" in err
    assert not out.exists() and not (tmp_path / "cache").exists()


RENDER_BAD = [
    # Ranges: a pair [lo, hi] with lo <= hi within bounds; one number only where it is read as
    # both ends (camera elevation and fill), never for the lighting ranges.
    ("render.lighting.num_lights=2", "render.lighting.num_lights", "of two integers, each >= 0"),
    ("render.lighting.num_lights=[3,1]", "render.lighting.num_lights", "lo <= hi"),
    ("render.lighting.ambient=[0.2,1.5]", "render.lighting.ambient", "each >= 0 and <= 1"),
    ("render.lighting.intensity=[1,2,3]", "render.lighting.intensity", "a range [lo, hi]"),
    ("render.lighting.point_distance=[a,b]", "render.lighting.point_distance", "two numbers"),
    ("render.camera.elevation_deg=abc", "render.camera.elevation_deg", "or one number for both"),
    ("render.camera.elevation_deg=[-95,10]", "render.camera.elevation_deg", ">= -90 and <= 90"),
    ("render.camera.fill_fraction=[0.9,0.1]", "render.camera.fill_fraction", "lo <= hi"),
    ("render.camera.fill_fraction=0", "render.camera.fill_fraction", "each > 0"),
    # A value where a section of settings belongs.
    ("render.camera=null", "render.camera", "render.camera.width"),
    ("render.background=noise", "render.background", "render.background.kind"),
]


@pytest.mark.parametrize("override,key,allowed", RENDER_BAD)
def test_bad_render_setting_names_key_and_form(
    two_meshes, tmp_path, capsys, override, key, allowed
):
    assert render(two_meshes, tmp_path / "p", override) == 2
    err = capsys.readouterr().err
    assert err.startswith("adapt render: error: ") and f"{key}=" in err and allowed in err
    assert "Fix:" in err and "This is a bug" not in err and not (tmp_path / "p").exists()


def test_one_number_for_both_ends_of_a_camera_range_still_renders(two_meshes, tmp_path, capsys):
    out = tmp_path / "p"
    assert render(two_meshes, out, "render.camera.fill_fraction=0.6") == 0
    assert (out / ds.DATASET_INFO).is_file()


def test_samplers_built_directly_name_the_bad_key():
    """Code that builds a sampler without the command's checks gets the same kind of error."""
    from synth.cameras import CameraSampler
    from synth.config import ConfigError
    from synth.render import LightingSampler

    with pytest.raises(ConfigError, match=r"num_lights=2 is not allowed: it must be a range"):
        LightingSampler({"num_lights": 2})
    with pytest.raises(ValueError, match=r"elevation_deg 'abc' must be a range \[lo, hi\]"):
        CameraSampler({"elevation_deg": "abc"})
    with pytest.raises(ValueError, match=r"fill_fraction \[0.5, 0.2, 0.1\] must be a range"):
        CameraSampler({"fill_fraction": [0.5, 0.2, 0.1]})


def test_bad_setting_of_render_and_eval_is_the_same_error(two_meshes, tmp_path, capsys):
    assert render(two_meshes, tmp_path / "p", "render.camera.fov_deg=0") == 2
    assert "render.camera.fov_deg=0" in capsys.readouterr().err
    rc = main(["eval", "--meshes", str(two_meshes), "--ckpt", "sift+mnn", "--out",
               str(tmp_path / "e"), "eval.pairs_per_object=0"])  # fmt: skip
    assert rc == 2 and "eval.pairs_per_object=0" in capsys.readouterr().err


def test_a_baseline_yaml_reads_as_a_number_is_a_usage_error(two_meshes, tmp_path, capsys):
    rc = main(["eval", "--meshes", str(two_meshes), "--ckpt", "sift+mnn", "--out",
               str(tmp_path / "e"), "--baseline", "30",
               f"data.cache_dir={tmp_path / 'c'}"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "baseline '30'" in err and "--baseline easy,30,50" in err
    assert "This is a bug" not in err and not (tmp_path / "e").exists()


def test_a_misspelt_matcher_in_match_threshold_fails_a_sweep_before_work(
    two_meshes, tmp_path, capsys
):
    rc = main(["sweep", "--meshes", str(two_meshes), "--out", str(tmp_path / "s"), "--quiet",
               "sweep.matchers=[lightglue]", "eval.match_threshold={lightglu: 0.02}",
               f"data.cache_dir={tmp_path / 'c'}"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "eval.match_threshold" in err and "lightglu;" in err
    assert not (tmp_path / "s").exists() and not (tmp_path / "c").exists()


@pytest.mark.parametrize("workers", ["0", "-2"])
def test_render_needs_a_worker(two_meshes, tmp_path, capsys, workers):
    assert render(two_meshes, tmp_path / "p", "--workers", workers) == 2
    assert f"--workers {workers}" in capsys.readouterr().err


def test_all_meshes_for_training_leaves_no_validation(two_meshes, tmp_path, capsys):
    out = tmp_path / "ckpt"
    rc = main(["finetune", "--quiet", "--meshes", str(two_meshes), "--out", str(out),
               "data.instances=2", "data.val_instances=1"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "none is left for validation" in err and "data.val_instances=0" in err
    assert not out.exists()  # failed early: no empty --out left behind


# ----------------------------------------------------------------------------- paths
def test_render_out_under_a_file_or_equal_to_one(two_meshes, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert render(two_meshes, blocker / "sub") == 2
    assert "lies under" in capsys.readouterr().err
    assert render(two_meshes, blocker) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_out_in_proc_and_cache_dir_in_proc_name_the_flag(two_meshes, tmp_path, capsys):
    assert render(two_meshes, Path("/proc/omniglue-adapt-test")) == 2
    err = capsys.readouterr().err
    assert "cannot write to --out /proc/omniglue-adapt-test" in err and "Errno" not in err
    rc = main(["finetune", "--quiet", "--meshes", str(two_meshes), "--out", str(tmp_path / "o"),
               "data.cache_dir=/proc/x"])  # fmt: skip
    assert rc == 2 and "cannot write to data.cache_dir /proc/x" in capsys.readouterr().err


def test_match_checks_its_out_before_matching(tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((64, 64, 3), np.uint8))
    # the checkpoint does not exist: the --out check must come first
    rc = main(["match", str(img), str(img), "--ckpt", str(tmp_path / "none"),
               "--out", "/proc/m.png"])  # fmt: skip
    assert rc == 2 and "--out" in capsys.readouterr().err


def test_output_check_leaves_nothing_behind(tmp_path):
    check_output_dir(tmp_path / "a" / "b" / "c")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OutputPathError, match="data.cache_dir"):
        check_output_dir("/proc/nope/deeper", "data.cache_dir")


def test_full_disk_during_render_is_a_named_run_failure(two_meshes, tmp_path, capsys, monkeypatch):
    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ds, "atomic_write_bytes", full)
    assert render(two_meshes, tmp_path / "p") == 1
    err = capsys.readouterr().err
    assert err.startswith("adapt render: error: the disk is full") and "rerun" in err
    assert "Traceback" not in err


def test_full_disk_during_a_checkpoint_names_step_and_next_step(tmp_path, monkeypatch):
    weights = {"w": torch.zeros(2)}
    ckpt.save_checkpoint(tmp_path, 1, weights, {"step": 1}, True)

    def full(path, obj, sync_dir=True):
        raise RuntimeError("[enforce fail at inline_container.cc:783] . unexpected pos 64")

    monkeypatch.setattr(ckpt, "atomic_torch_save", full)
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.save_checkpoint(tmp_path, 2, weights, {"step": 2}, True)
    msg = str(info.value)
    assert (
        "step 2" in msg and "disk full" in msg and "step 1 is intact" in msg and "--resume" in msg
    )
    assert ckpt.read_pointer(tmp_path)["step"] == 1
    assert sorted(p.name for p in (tmp_path / ckpt.SUBDIR).iterdir() if "00000002" in p.name) == []


# ----------------------------------------------------------------------------- render state
def test_failed_render_leaves_nothing_that_blocks_a_corrected_rerun(two_meshes, tmp_path, capsys):
    out = tmp_path / "p"
    # every pair fails (needs more overlap than a 64x48 image has): nothing is finished
    assert render(two_meshes, out, "render.min_correspondences=100000") == 1
    assert not (out / ds.DATASET_INFO).exists()
    capsys.readouterr()
    assert render(two_meshes, out) == 0
    assert "2 rendered" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["truncate_image0", "remove_depth1"])
def test_damaged_finished_pair_is_rendered_again(two_meshes, tmp_path, capsys, damage):
    out = tmp_path / "p"
    assert render(two_meshes, out) == 0
    pair = ds.pair_dir(out, ds.pair_id("box/box_000", 0))
    before = (pair / "image0.png").read_bytes()
    if damage == "truncate_image0":
        truncate(pair / "image0.png", 100)
    else:
        (pair / "depth1.npz").unlink()
    capsys.readouterr()
    assert render(two_meshes, out) == 0
    assert "1 rendered, 1 already on disk" in capsys.readouterr().out
    assert (pair / "image0.png").read_bytes() == before and (pair / "depth1.npz").is_file()


# ----------------------------------------------------------------------------- checkpoints
def test_resume_falls_back_to_the_previous_checkpoint(tmp_path):
    weights = {"w": torch.zeros(2)}
    ckpt.save_checkpoint(tmp_path, 1, weights, {"step": 1}, True)
    ptr = ckpt.save_checkpoint(tmp_path, 2, {"w": torch.ones(2)}, {"step": 2}, True)
    truncate(tmp_path / ptr["last"], 10)
    loaded_ptr, model_state, state = ckpt.load_checkpoint(tmp_path)
    assert state["step"] == 1 and loaded_ptr["step"] == 1
    assert torch.equal(model_state["w"], torch.zeros(2))


def test_unreadable_only_checkpoint_says_what_to_do(tmp_path):
    ptr = ckpt.save_checkpoint(tmp_path, 1, {"w": torch.zeros(2)}, {"step": 1}, True)
    truncate(tmp_path / ptr["state"], 10)
    with pytest.raises(ckpt.CheckpointError, match="new --out"):
        ckpt.load_checkpoint(tmp_path)


# ----------------------------------------------------------------------------- images
class _GridFeatures:
    """Stands in for FrozenFeatures: keypoints on a fixed grid of the image it gets."""

    def __init__(self):
        self.sizes: list[tuple[int, int]] = []

    def __call__(self, image: np.ndarray) -> dict[str, torch.Tensor]:
        h, w = image.shape[:2]
        self.sizes.append((w, h))
        kpts = torch.tensor([[0.0, 0.0], [w - 1.0, h - 1.0], [w / 2, h / 4]])
        return {"keypoints": kpts, "keypoint_scores": torch.ones(3),
                "descriptors": torch.eye(3), "mask": torch.ones(3, dtype=torch.bool)}  # fmt: skip


class _Identity(torch.nn.Module):
    def forward(self, batch):
        n = batch["keypoints0"].shape[1]
        return {"matches0": torch.arange(n)[None], "matching_scores0": torch.ones(1, n)}


def test_match_resizes_large_images_and_maps_keypoints_back():
    features = _GridFeatures()
    pipe = MatchingPipeline(features, _Identity(), {}, torch.device("cpu"))
    big, small = np.zeros((3000, 4000, 3), np.uint8), np.zeros((480, 640, 3), np.uint8)
    res = pipe.match(big, small, long_side=800)
    assert features.sizes == [(800, 600), (640, 480)]  # the photo was shrunk, the view not
    # image corners map to image corners of the original (pixel centres at integers)
    np.testing.assert_allclose(res["keypoints0"][0], [2.0, 2.0], atol=1e-4)
    np.testing.assert_allclose(res["keypoints0"][1], [3997.0, 2997.0], atol=1e-3)
    np.testing.assert_allclose(res["keypoints1"][1], [639.0, 479.0])


def test_resize_round_trip_of_pixel_centres():
    img, scale = resize_long_side(np.zeros((1500, 2000, 3), np.uint8), 500)
    assert img.shape[:2] == (375, 500) and scale == (0.25, 0.25)
    # pixel 0 of the small image covers original pixels 0..3, whose centre is 1.5
    np.testing.assert_allclose(to_original_pixels(np.array([[0.0, 0.0]]), scale), [[1.5, 1.5]])
    assert resize_long_side(img, 0)[0] is img and resize_long_side(img, 900)[0] is img


def test_tiny_image_warns(tmp_path, capsys):
    img = tmp_path / "dot.png"
    cv2.imwrite(str(img), np.zeros((1, 1, 3), np.uint8))
    main(["match", str(img), str(img), "--ckpt", str(tmp_path / "none"),
          "--out", str(tmp_path / "m.png")])  # fmt: skip
    assert "warning: image0" in capsys.readouterr().err


# ----------------------------------------------------------------------------- error style
def test_unexpected_errors_are_one_line_and_debug_shows_the_traceback(monkeypatch, capsys):
    import adapt.cli as cli

    def boom(args):
        raise KeyError("surprise")

    parser = cli.build_parser

    def patched():
        p = parser()
        p._subparsers._group_actions[0].choices["weights"].set_defaults(func=boom)
        return p

    monkeypatch.setattr(cli, "build_parser", patched)
    assert cli.main(["weights"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("adapt weights: error: unexpected KeyError") and "--debug" in err
    with pytest.raises(KeyError):
        cli.main(["weights", "--debug"])
    with pytest.raises(KeyError):
        cli.main(["--debug", "weights"])


def test_overrides_go_anywhere_on_the_command_line(tmp_path, capsys):
    """key=value after an option is an override, as before it; a stray word is an error that
    names it."""
    from adapt.cli import main

    out = tmp_path / "meshes"
    assert main(["demo-meshes", "--out", str(out), "--n", "1"]) == 0
    pairs = tmp_path / "pairs"
    args = ["render", "--meshes", str(out), "--out", str(pairs), "render.camera.width=96",
            "--pairs-per-mesh", "1", "render.camera.height=72", "--quiet",
            "render.min_correspondences=100"]  # fmt: skip
    assert main(args) == 0
    info = json.loads((pairs / "dataset.json").read_text())
    assert json.dumps(info).count('"width": 96') and json.dumps(info).count('"height": 72')
    capsys.readouterr()
    for words in (["stray", "a=1"], ["--quiet", "stray"]):
        assert main(["render", "--meshes", str(out), "--out", str(pairs), *words]) == 2
        assert "override 'stray' is not of the form key=value" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["render", "--meshes", str(out), "--out", str(pairs), "--quiet", "--nope"])
    assert e.value.code == 2 and "unrecognized arguments: --nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["weights", "a=1"])  # a command without overrides


def test_an_output_never_replaces_an_input_or_a_run_file(tmp_path, capsys):
    """`adapt match a b --out b` would overwrite the photo; an export into a checkpoint folder
    would replace its weights: both are refused before any work, naming why."""
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.full((64, 64, 3), 90, np.uint8))
    other = tmp_path / "b.png"
    cv2.imwrite(str(other), np.full((64, 64, 3), 20, np.uint8))
    before = other.read_bytes()
    rc = main(["match", str(img), str(other), "--ckpt", "lightglue", "--out", str(other)])
    assert rc == 2 and "also an input of this command" in capsys.readouterr().err
    assert other.read_bytes() == before
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "card.json").write_text("{}")
    (ckpt / "last.safetensors").write_bytes(b"weights")
    rc = main(["export", str(ckpt), "--format", "safetensors", "--out",
               str(ckpt / "last.safetensors")])  # fmt: skip
    assert rc == 2 and "lies in the checkpoint folder" in capsys.readouterr().err
    assert (ckpt / "last.safetensors").read_bytes() == b"weights"
    with pytest.raises(OutputPathError, match="rendered dataset folder"):
        (tmp_path / "pairs" / "x").mkdir(parents=True)
        (tmp_path / "pairs" / "dataset.json").write_text("{}")
        check_output_file(tmp_path / "pairs" / "x" / "m.png")


def test_checkpoint_messages_name_what_the_user_gave(tmp_path, capsys):
    """A missing checkpoint is named as typed (not its parent folder); a broken card names
    its file."""
    missing = tmp_path / "runs" / "ckpt-10"
    assert main(["export", str(missing), "--format", "safetensors", "--out",
                 str(tmp_path / "x.safetensors")]) == 2  # fmt: skip
    assert f"checkpoint {missing} does not exist" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "card.json").write_text("{")
    assert main(["export", str(broken), "--format", "safetensors", "--out",
                 str(tmp_path / "y.safetensors")]) == 2  # fmt: skip
    assert f"{broken / 'card.json'} is not a readable card" in capsys.readouterr().err


def test_a_render_whose_every_object_is_skipped_exits_2_and_leaves_nothing(tmp_path, capsys):
    meshes = tmp_path / "meshes" / "thing"
    meshes.mkdir(parents=True)
    (meshes / "model.obj").write_text("garbage\n")
    out = tmp_path / "pairs"
    assert main(["render", "--meshes", str(meshes.parent), "--out", str(out), "--quiet"]) == 2
    assert "none of the 1 objects under --meshes" in capsys.readouterr().err
    assert not out.exists()


def test_an_image_beyond_opencvs_pixel_limit_is_named(tmp_path):
    """A PNG whose header claims 40000 x 40000 px: a one-line error naming the file and the
    limit, not OpenCV's assertion text alone."""
    import struct
    import zlib

    import cv2

    from synth.dataset import DatasetError, read_image

    ok, buf = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    data = bytearray(buf.tobytes())
    ihdr = data[12:29]  # type + payload of the first chunk
    ihdr[4:12] = struct.pack(">II", 40000, 40000)
    data[12:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(ihdr)) & 0xFFFFFFFF)
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="bomb.png: OpenCV refused it.*2\\^30 pixels"):
        read_image(bomb)
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(DatasetError, match="junk.png: not an image OpenCV can decode"):
        read_image(junk)


def test_battery_findings_fail_with_what_was_given(tmp_path, capsys):
    """Inputs of bench/bad_inputs_battery.py that gave a wrong result or replaced a file: each
    now fails in one line naming what was given, and the files are as they were."""
    from adapt.api import as_rgb
    from adapt.cli import main
    from adapt.jobs.recipe import build_config
    from adapt.pairs.colmap import ColmapError, read_cameras, read_images
    from synth.config import ConfigError

    # demo-meshes never replaces a mesh it did not write; a count below 1 is refused
    user = tmp_path / "meshes" / "box" / "box_000" / "model.obj"
    user.parent.mkdir(parents=True)
    user.write_text("v 0 0 0\n")
    assert main(["demo-meshes", "--out", str(tmp_path / "meshes"), "--n", "2"]) == 2
    assert "is not the demo mesh" in capsys.readouterr().err and user.read_text() == "v 0 0 0\n"
    assert main(["demo-meshes", "--out", str(tmp_path / "dm"), "--n", "-2"]) == 2
    assert "--n -2" in capsys.readouterr().err
    # no infinite setting; a recipe section written as text is named, not replaced
    with pytest.raises(ConfigError, match="train.lr"):
        build_config("quick", ["train.lr=.inf"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("render: fast\n")
    with pytest.raises(ConfigError, match="'render' is 'fast', not a section"):
        build_config(str(bad), ["render.camera.fov_deg=60"])
    # a resume keeps its model
    out = tmp_path / "run"
    out.mkdir()
    (out / "card.json").write_text(json.dumps({"recipe": build_config("quick")}))
    rc = main(["finetune", "--meshes", str(tmp_path / "meshes"), "--out", str(out), "--resume",
               "--matcher", "omniglue"])  # fmt: skip
    assert rc == 2 and "--matcher omniglue would change its model" in capsys.readouterr().err
    # COLMAP text models: a short line, a zero focal length, a zero quaternion
    cams = tmp_path / "cameras.txt"
    for line, what in (("1\n", "line 1: expected CAMERA_ID"),
                       ("1 PINHOLE 64 48 0 0 32 24\n", "positive size and focal"),
                       ("1 PINHOLE 64.5 48 50 50 32 24\n", "are integers")):  # fmt: skip
        cams.write_text(line)
        with pytest.raises(ColmapError, match=what):
            read_cameras(cams)
    ims = tmp_path / "images.txt"
    ims.write_text("1 0 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(ColmapError, match="line 1: .*a unit quaternion"):
        read_images(ims, tmp_path)
    # images without pixels or with NaN pixels
    with pytest.raises(ValueError, match="has no pixels"):
        as_rgb(np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(ValueError, match="NaN or infinite"):
        as_rgb(np.full((4, 5, 3), np.nan, np.float32))


def test_compare_out_never_replaces_a_source(tmp_path, capsys):
    from adapt.cli import main
    from adapt.jobs.evaluate import RESULTS_FORMAT

    src = tmp_path / "a" / "results.json"
    src.parent.mkdir()
    pairs = [{"subset": "easy", "pair_id": "o/0000", "mesh_id": "o", "rot_err": 1.0,
              "failed": False}]  # fmt: skip
    text = json.dumps({"format": RESULTS_FORMAT, "config": {}, "pairs": pairs})
    src.write_text(text)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "results.json").write_text(text)
    rc = main(["compare", f"a={src}", f"b={tmp_path / 'b'}", "--out", str(src)])
    assert rc == 2 and "is also an input" in capsys.readouterr().err
    assert src.read_text() == text


def test_battery_findings_that_were_internal_errors(tmp_path, capsys):
    """Inputs that ended in 'unexpected ...: this is a bug': a recipe that extends itself or is
    no text, a card without a known matcher, a confidence run of 0 steps, a compare source
    without a path, and a fine-tune asked for no training pairs."""
    from adapt.cli import main
    from adapt.jobs.confidence import train_confidence
    from adapt.jobs.recipe import build_config
    from synth.config import ConfigError

    loop = tmp_path / "my.yaml"
    loop.write_text("extends: my\n")
    with pytest.raises(ConfigError, match="extends itself"):
        build_config(str(loop))
    binary = tmp_path / "r.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(ConfigError, match="r.yaml is not a text file"):
        build_config(str(binary))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "best.safetensors").write_bytes(b"")
    cards = [({}, "names no known matcher"), ({"matcher": {"name": "foo"}}, "'foo'"),
             ({"matcher": {"name": "lightglue"}}, "has no features section")]  # fmt: skip
    for card, what in cards:
        (ckpt / "card.json").write_text(json.dumps(card))
        rc = main(["export", str(ckpt), "--format", "safetensors", "--out", str(tmp_path / "x.st")])
        err = capsys.readouterr().err
        assert rc == 2 and what in err and "card.json" in err and "bug" not in err
    with pytest.raises(ConfigError, match="steps"):
        train_confidence(ckpt, tmp_path, tmp_path / "cf", conf={"steps": 0})
    for flag, value in (("--steps", "0"), ("--lr", "-1"), ("--lr", "nan")):
        rc = main(["confidence", str(ckpt), "--meshes", str(tmp_path), "--out",
                   str(tmp_path / "cf"), flag, value])  # fmt: skip
        assert rc == 2 and f"{flag} " in capsys.readouterr().err
    assert main(["compare", "a=", f"b={tmp_path}"]) == 2
    assert "no path after '='" in capsys.readouterr().err
    with pytest.raises(Exception, match="asks for no training pairs"):
        adapt_finetune_conf = build_config("quick", ["data.pairs={easy: 0, hard: 0}"])
        from adapt.jobs.finetune import FinetuneJob

        FinetuneJob(tmp_path, adapt_finetune_conf, tmp_path / "run")
