"""COLMAP text models: the writer of renders (synth), the reader (adapt), pixel and pose
conventions, undistortion, pair picking, and `adapt eval --photos` end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from adapt.cli import main
from adapt.pairs.colmap import (
    ColmapCamera,
    ColmapError,
    find_models,
    pick_pairs,
    read_model,
    undistort,
)
from synth.cameras import rotation_angle_deg
from synth.colmap import (
    COLMAP_PIXEL_OFFSET,
    ColmapView,
    quaternion_to_rotation,
    rotation_to_quaternion,
    write_colmap_model,
)
from synth.dataset import PairDataset

RENDER = ["--pairs-per-mesh", "3", "--baseline", "easy", "--quiet", "render.camera.width=192",
          "render.camera.height=144", "render.min_correspondences=300"]  # fmt: skip


pytestmark = pytest.mark.usefixtures("single_thread")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("seed", range(20))
def test_quaternion_round_trip(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    if seed == 0:  # 180 deg about x: the trace branch would divide by ~0
        R = np.diag([1.0, -1.0, -1.0])
    q = rotation_to_quaternion(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert np.allclose(quaternion_to_rotation(q), R, atol=1e-12)


def test_quaternion_matches_colmap_convention():
    """COLMAP's example: a 90 deg rotation about z is (w, x, y, z) = (cos 45, 0, 0, sin 45)."""
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(rotation_to_quaternion(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])


def test_principal_point_half_pixel(tmp_path):
    """A point on the optical axis lands at our (cx, cy) and at COLMAP's (cx + 0.5, cy + 0.5)."""
    K = np.array([[100.0, 0, 95.5], [0, 100.0, 71.5], [0, 0, 1]])  # centre of a 192 x 144 image
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((144, 192, 3), np.uint8))
    write_colmap_model(tmp_path / "m", [ColmapView("a.png", img, 192, 144, K, np.eye(4))])
    params = (tmp_path / "m" / "cameras.txt").read_text().splitlines()[-1].split()[4:]
    assert [float(x) for x in params] == [100.0, 100.0, 96.0, 72.0]  # COLMAP: the image centre
    assert COLMAP_PIXEL_OFFSET == 0.5
    back = read_model(tmp_path / "m")
    assert np.array_equal(back.camera(back.images[0]).K, K)


def test_opencv_camera_is_undistorted():
    """An image distorted by an OPENCV camera comes back to the pinhole image of the same K."""
    w, h = 160, 120
    cam = ColmapCamera(1, "OPENCV", w, h, np.array([150, 150, 80, 60, -0.2, 0.05, 1e-3, -1e-3]))
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pinhole = np.dstack([xs * 255 / w, ys * 255 / h, np.full_like(xs, 128)]).astype(np.uint8)
    # Distorted pixel -> where it sits in the pinhole image (OpenCV's model, our pixel centres).
    pts = np.stack([xs.ravel(), ys.ravel()], -1)[:, None].astype(np.float64)
    und = cv2.undistortPoints(pts, cam.K, cam.distortion, P=cam.K).reshape(h, w, 2)
    distorted = cv2.remap(pinhole, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32),
                          cv2.INTER_LINEAR)  # fmt: skip
    assert np.abs(distorted.astype(int) - pinhole).max() > 10  # the distortion is visible
    back = undistort(distorted, cam)
    inner = (slice(20, h - 20), slice(20, w - 20))
    assert np.median(np.abs(back[inner].astype(int) - pinhole[inner])) <= 1
    pin = ColmapCamera(2, "PINHOLE", w, h, np.array([150, 150, 80.5, 60.5]))
    assert undistort(distorted, pin) is distorted


def test_unsupported_model_and_missing_model(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 FULL_OPENCV 10 10 1 1 1 1 0 0 0 0 0 0 0 0\n")
    (tmp_path / "images.txt").write_text("")
    (tmp_path / "images").mkdir()
    with pytest.raises(ColmapError, match="image_undistorter"):
        read_model(tmp_path)
    with pytest.raises(ColmapError, match="model_converter"):
        find_models(tmp_path / "images")


@pytest.fixture(scope="module")
def rendered(demo_meshes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("colmap_renders")
    meshes = out / "meshes"
    for folder in sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[:2]:
        shutil.copytree(folder, meshes / folder.relative_to(demo_meshes))
    assert main(["render", "--meshes", str(meshes), "--out", str(out / "pairs"), "--colmap",
                 *RENDER]) == 0  # fmt: skip
    return out / "pairs"


def test_render_poses_come_back(rendered):
    ds = PairDataset(rendered)
    models = find_models(rendered / "colmap")
    assert sorted(models) == ds.mesh_ids()
    for rec in ds.records:
        model = read_model(models[rec.mesh_id])
        by_name = {im.name: im for im in model.images}
        for v in (0, 1):
            im = by_name[f"{rec.index:04d}_{v}.png"]
            assert np.allclose(im.T_world_cam, rec.T_world_cam(v), rtol=0, atol=1e-12)
            assert np.allclose(model.camera(im).K, rec.K(v), rtol=0, atol=1e-12)
            assert im.path.read_bytes() == (rendered / rec.files[f"image{v}"]).read_bytes()


def test_pick_pairs_by_rotation(rendered):
    model = read_model(find_models(rendered / "colmap")[PairDataset(rendered).mesh_ids()[0]])
    easy = pick_pairs(model, (15.0, 45.0), 100, np.random.default_rng(0))
    assert easy and all(15 <= a <= 45 and i < j for i, j, a in easy)
    i, j, a = easy[0]
    R0, R1 = model.images[i].T_world_cam[:3, :3], model.images[j].T_world_cam[:3, :3]
    assert abs(rotation_angle_deg(R1.T @ R0) - a) < 1e-9
    two = pick_pairs(model, (15.0, 45.0), 2, np.random.default_rng(0))
    assert len(two) == min(2, len(easy)) and set(two) <= set(easy)
    assert two == pick_pairs(model, (15.0, 45.0), 2, np.random.default_rng(0))


def test_eval_photos_matches_rendered_eval(rendered, tmp_path, capsys):
    """`adapt eval --photos` on the COLMAP models of renders scores a render's own pair (its two
    views) exactly as the rendered-pair evaluation does."""
    from adapt.evaluation.evaluate import evaluate_pairs, mnn_fn
    from adapt.pairs.rendered import FrozenFeatures, MatchingPairs

    out = tmp_path / "photos"
    args = ["eval", "--photos", str(rendered / "colmap"), "--ckpt", "sift+mnn", "--out", str(out),
            "--quiet", "--baseline", "easy", "--pairs-per-object", "50", "--draw", "1",
            f"data.cache_dir={tmp_path / 'cache'}",
            "features.extractor.max_keypoints=256"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    assert res["background"]["kind"] == "photos" and "acc@10" in res["summary"]["subsets"]["easy"]
    assert res["summary"]["all"]["precision"] is None  # no depth: undefined, not 0
    assert len(res["protocol_hash"]) > 8 and set(res["protocol"]["test_set"]["photos"]) == set(
        find_models(rendered / "colmap"))  # fmt: skip
    assert (out / "matches" / "easy_01.png").is_file() and "pictures:" in printed
    rows = {r["pair_id"]: r for r in res["pairs"]}

    ds = PairDataset(rendered)
    feats = FrozenFeatures({"extractor": {"name": "sift", "max_keypoints": 256}, "cache_dir": None})
    ref = evaluate_pairs(MatchingPairs([ds], feats), mnn_fn(None), progress=False)
    compared = 0
    for r in ref.pairs:
        idx = r["pair_id"].rsplit("/", 1)[1]
        key = f"{r['mesh_id']}/{idx}_0.png+{idx}_1.png"
        if key in rows:
            compared += 1
            assert rows[key]["rot_err"] == pytest.approx(r["rot_err"], abs=1e-6)
            assert rows[key]["n_matches"] == r["n_matches"]
    assert compared >= 2


def test_eval_needs_meshes_or_photos(tmp_path, capsys):
    assert main(["eval", "--ckpt", "sift+mnn", "--out", str(tmp_path)]) == 2
    assert "--photos" in capsys.readouterr().err


def test_eval_photos_validates_a_zero_shot_threshold_on_rendered_objects(rendered, tmp_path,
                                                                         capsys):  # fmt: skip
    """A zero-shot photo evaluation chooses its threshold on rendered eval.val_ids as a
    fine-tune's was chosen (so `adapt compare` accepts the two); the keys of rendered test
    pairs are refused with --photos instead of being ignored."""
    meshes = rendered.parent / "meshes"
    val = PairDataset(rendered).mesh_ids()[0]
    base = ["eval", "--photos", str(rendered / "colmap"), "--ckpt", "lightglue", "--quiet",
            "--baseline", "easy", "--pairs-per-object", "2"]  # fmt: skip
    keys = [f"data.cache_dir={tmp_path / 'c'}", "features.extractor.max_keypoints=128",
            "data.threshold_pairs.easy=1", "data.threshold_pairs.hard=1",
            "render.camera.width=160", "render.camera.height=120",
            "render.min_correspondences=200"]  # fmt: skip
    out = tmp_path / "zero"
    args = base + ["--out", str(out), "--meshes", str(meshes)] + keys + [f"eval.val_ids=[{val}]"]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    point = res["protocol"]["operating_point"]["match_threshold"]
    assert isinstance(point, dict) and "chosen_on_validation" in point
    capsys.readouterr()
    for flags, extra, message in (
        ([], [f"eval.val_ids=[{val}]"], "pass --meshes"),
        (["--meshes", str(meshes)], [], "only serves eval.val_ids"),
        ([], [f"eval.test_ids=[{val}]"], "drop eval.test_ids"),
    ):
        assert main(base + ["--out", str(tmp_path / "bad")] + flags + keys + extra) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()  # refused before any folder or model


def test_photo_pairs_score_as_the_photo_eval_does(rendered):
    """PhotoPairs items carry the rendered pairs' layout, so evaluate_pairs scores photos: no
    labels (precision undefined), COLMAP's relative pose, intrinsics of the matched photo."""
    from adapt.evaluation.evaluate import evaluate_pairs, mnn_fn
    from adapt.pairs.photos import PhotoPairs
    from adapt.pairs.rendered import FrozenFeatures, collate

    feats = FrozenFeatures({"extractor": {"name": "sift", "max_keypoints": 128}, "cache_dir": None})
    pairs = PhotoPairs(rendered / "colmap", feats, ["easy", "hard"], {"easy": 2, "hard": 0})
    assert 0 < len(pairs) <= 2 * len(pairs.objects)
    assert {r.baseline for r in pairs.records} == {(15.0, 45.0)}
    item = pairs[0]
    assert (item["gt_matches0"] == -2).all() and item["keypoints0"].shape[-1] == 2
    assert np.allclose(item["K0"].numpy(), pairs.records[0].K(0), atol=1e-5)
    batch = collate([pairs[i] for i in range(len(pairs))])  # pads as rendered pairs do
    assert batch["keypoints0"].shape[0] == len(pairs)
    rows = evaluate_pairs(pairs, mnn_fn(None), progress=False).pairs
    assert all(r["n_gt"] == 0 and r["subset"] == "easy" for r in rows)
    assert all(np.isfinite(r["rot_err"]) for r in rows)
    again = PhotoPairs(rendered / "colmap", feats, ["easy"], 2)
    assert [r.pair_id for r in again.records] == [r.pair_id for r in pairs.records]


def test_finetune_validates_on_photos(rendered, tmp_path, capsys):
    """`adapt finetune --val-photos DIR`: best and the operating point are chosen on posed
    photos (no rendered validation object), and the card and protocol say so."""
    meshes = rendered.parent / "meshes"
    photos = rendered / "colmap"
    out = tmp_path / "ckpt"
    tiny = ["data.instances=1", "data.pairs.easy=1", "data.pairs.hard=1",
            "data.val_photo_pairs.easy=2", "data.val_photo_pairs.hard=0",
            "render.camera.width=160", "render.camera.height=120",
            "render.min_correspondences=200", "features.extractor.max_keypoints=96",
            "train.steps=2", "train.val_every=2", "train.num_workers=0",
            f"data.cache_dir={tmp_path / 'cache'}"]  # fmt: skip
    rc = main(["finetune", "--quiet", "--meshes", str(meshes), "--out", str(out),
               "--val-photos", str(photos), *tiny])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    card = json.loads((out / "card.json").read_text())
    assert card["validation"]["source"] == "photos"
    assert card["validation"]["objects"] == sorted(find_models(photos))
    assert card["instances"]["val"] == [] and card["pairs"]["val"] >= 1
    assert card["operating_point"]["source"] == "photos"
    assert card["operating_point"]["val_objects"] == sorted(find_models(photos))
    assert set(card["protocol"]["test_set"]["photos"]) == set(find_models(photos))
    validated = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in validated if "val/acc_mean" in m] == [0, 2]  # on the photos
    assert (
        validated[0]["val/n_pairs"] == card["pairs"]["val"]
        and validated[0]["val/precision"] is None
    )
    rendered_pairs = sum(len(PairDataset(p.parent)) for p in
                         (tmp_path / "cache" / "renders").rglob("dataset.json"))  # fmt: skip
    assert rendered_pairs == card["pairs"]["train"]  # no rendered validation pair

    capsys.readouterr()
    bad = main(["finetune", "--quiet", "--meshes", str(meshes), "--out", str(tmp_path / "bad"),
                "--val-photos", str(tmp_path / "nowhere"), *tiny])  # fmt: skip
    assert bad == 2 and "--val-photos" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_images_txt_follows_the_two_line_rule(tmp_path):
    """Each image takes two lines, the second its 2D points (empty when none): a file without
    those empty lines is an error naming file and line, not three of four images lost."""
    (tmp_path / "images").mkdir()
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 31.5 23.5\n")
    poses = [f"{k} 1 0 0 0 0 0 {k} 1 im{k}.png" for k in range(1, 5)]
    good = "# comment\n" + "".join(f"{p}\n\n" for p in poses) + "\n\n"
    (tmp_path / "images.txt").write_text(good)
    model = read_model(tmp_path)
    assert [im.name for im in model.images] == ["im1.png", "im2.png", "im3.png", "im4.png"]
    with_points = "".join(f"{p}\n10.5 3 -1 2 2 7\n" for p in poses)
    (tmp_path / "images.txt").write_text(with_points)
    assert len(read_model(tmp_path).images) == 4
    (tmp_path / "images.txt").write_text("# c\n" + "\n".join(poses) + "\n")
    with pytest.raises(ColmapError, match=r"images.txt, line 3: expected the 2D points of image 1"):
        read_model(tmp_path)
    (tmp_path / "images.txt").write_text(f"{poses[0]}\n\n1 x 0 0 0 0 0 1 1 bad.png\n\n")
    with pytest.raises(ColmapError, match="line 3: expected IMAGE_ID"):
        read_model(tmp_path)
    (tmp_path / "images.txt").write_text(f"{poses[0]}\n\n\n{poses[1]}\n\n")
    with pytest.raises(ColmapError, match="line 3: an empty line where an image line belongs"):
        read_model(tmp_path)


def test_eval_out_holding_another_evaluation_is_refused(rendered, tmp_path, capsys):
    """A rerun of the same evaluation replaces its results; another model's is not
    overwritten."""
    out = tmp_path / "ev"
    base = ["eval", "--photos", str(rendered / "colmap"), "--out", str(out), "--quiet",
            "--baseline", "easy", "--pairs-per-object", "2", f"data.cache_dir={tmp_path / 'c'}",
            "features.extractor.max_keypoints=128"]  # fmt: skip
    assert main(base + ["--ckpt", "sift+mnn"]) == 0
    first = (out / "results.json").read_text()
    assert main(base + ["--ckpt", "sift+mnn"]) == 0  # the same evaluation again
    capsys.readouterr()
    assert main(base + ["--ckpt", "aliked+mnn"]) == 2
    err = capsys.readouterr().err
    assert "already holds an evaluation of another model" in err
    assert json.loads((out / "results.json").read_text())["model"] == json.loads(first)["model"]


def test_eval_out_in_a_checkpoint_or_dataset_folder_is_refused(rendered, tmp_path, capsys):
    """An evaluation never writes into a checkpoint's or a rendered dataset's folder (its
    results.json, lock and pictures would mix with that folder's own files)."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "card.json").write_text("{}")
    for out in (ckpt, ckpt / "eval", rendered):
        before = sorted(p.name for p in Path(out).iterdir()) if Path(out).is_dir() else None
        rc = main(["eval", "--photos", str(rendered / "colmap"), "--ckpt", "sift+mnn",
                   "--out", str(out), "--quiet"])  # fmt: skip
        assert rc == 2
        err = capsys.readouterr().err
        assert f"--out {out} " in err and "folder" in err and "Choose a --out outside it" in err
        after = sorted(p.name for p in Path(out).iterdir()) if Path(out).is_dir() else None
        assert after == before
