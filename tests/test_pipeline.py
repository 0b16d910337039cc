"""The render job: determinism, resume, shards, workers, bad input, CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from adapt.cli import main
from synth import dataset as ds
from synth.pipeline import RenderJobError, run_render

SMALL = {
    "pairs_per_mesh": 2,
    "camera": {"width": 160, "height": 120},
    "min_correspondences": 200,
}


def files_of(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted((root / ds.PAIRS_DIR).rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def meshes(demo_meshes, tmp_path_factory) -> Path:
    """Two demo objects (keeps the module fast)."""
    root = tmp_path_factory.mktemp("two_meshes")
    for folder in sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[:2]:
        shutil.copytree(folder, root / folder.relative_to(demo_meshes))
    return root


@pytest.fixture(scope="module")
def reference(meshes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref")
    summary = run_render(meshes, out, SMALL, progress=False)
    assert summary.rendered == 4 and not summary.failed_pairs and not summary.skipped_objects
    return out


def test_dataset_reads_back(reference):
    data = ds.PairDataset(reference)
    assert len(data) == 4
    pair = data[0]
    assert pair["image0"].shape == (120, 160, 3) and pair["depth0"].dtype.name == "float32"
    assert pair["mask0"].any() and (pair["depth0"][pair["mask0"]] > 0).all()
    r = pair["record"]
    lo, hi = r.baseline
    assert lo <= r.angle_deg <= hi
    assert r.n_correspondences >= SMALL["min_correspondences"]


def test_same_seed_is_byte_identical(meshes, reference, tmp_path):
    run_render(meshes, tmp_path, SMALL, progress=False)
    assert (tmp_path / ds.MANIFEST).read_bytes() == (reference / ds.MANIFEST).read_bytes()
    assert files_of(tmp_path) == files_of(reference)


def test_other_seed_differs(meshes, reference, tmp_path):
    run_render(meshes, tmp_path, {**SMALL, "seed": 1}, progress=False)
    assert files_of(tmp_path) != files_of(reference)


def test_subsets_draw_independent_views(meshes, tmp_path):
    """An Easy and a Hard render share pair ids ("mesh/index") but not their views: before the
    subset entered the pair seed, pairs with the same index had the same view 0 and image0."""
    renders = {}
    for name in ("easy", "hard"):
        conf = {**SMALL, "camera": {**SMALL["camera"], "baseline": name}}
        run_render(meshes, tmp_path / name, conf, progress=False)
        data = ds.PairDataset(tmp_path / name)
        renders[name] = {r.pair_id: r for r in data.records}
    easy, hard = renders["easy"], renders["hard"]
    assert set(easy) == set(hard) and len(easy) == 4
    for pid in easy:
        assert easy[pid].T_world_cam0 != hard[pid].T_world_cam0, pid
        assert easy[pid].seed != hard[pid].seed
    images = {
        name: {(p.parent.name, p.read_bytes()) for p in (tmp_path / name).rglob("image0.png")}
        for name in renders
    }
    assert len(images["easy"]) == 4
    assert not {b for _, b in images["easy"]} & {b for _, b in images["hard"]}


def test_resume_skips_finished_pairs(meshes, reference, tmp_path):
    shutil.copytree(reference, tmp_path / "d")
    out = tmp_path / "d"
    victim = next((out / ds.PAIRS_DIR).rglob(ds.PAIR_RECORD))
    victim.unlink()
    summary = run_render(meshes, out, SMALL, progress=False)
    assert summary.rendered == 1 and summary.reused == 3
    assert files_of(out) == files_of(reference)


def test_changed_settings_are_refused(meshes, reference, tmp_path):
    shutil.copytree(reference, tmp_path / "d")
    with pytest.raises(ds.DatasetError, match="other settings"):
        run_render(meshes, tmp_path / "d", {**SMALL, "seed": 5}, progress=False)


def test_shards_merge_to_single_run(meshes, reference, tmp_path):
    for i in range(3):
        run_render(meshes, tmp_path, SMALL, shard=(i, 3), progress=False)
    assert not (tmp_path / ds.MANIFEST).exists()
    assert main(["merge", str(tmp_path)]) == 0
    assert (tmp_path / ds.MANIFEST).read_bytes() == (reference / ds.MANIFEST).read_bytes()
    assert files_of(tmp_path) == files_of(reference)


@pytest.mark.slow
def test_two_workers_equal_one(meshes, reference, tmp_path):
    run_render(meshes, tmp_path, SMALL, workers=2, progress=False)
    assert files_of(tmp_path) == files_of(reference)


def test_upright_pairs_render_and_are_their_own_dataset(meshes, reference, tmp_path):
    from synth.cameras import roll_deg

    upright = {**SMALL, "camera": {**SMALL["camera"], "view1": "upright", "roll_deg": 5.0}}
    summary = run_render(meshes, tmp_path, upright, progress=False)
    assert summary.rendered == 4
    info = json.loads((tmp_path / ds.DATASET_INFO).read_text())
    assert info["render"]["camera"]["view1"] == "upright"
    for pair in ds.PairDataset(tmp_path):
        assert abs(roll_deg(np.asarray(pair["record"].T_world_cam1))) <= 5.0 + 1e-6
    with pytest.raises(ds.DatasetError, match="other settings"):
        run_render(meshes, reference, upright, progress=False)


def test_a_renderer_that_cannot_be_built_fails_at_once_with_workers(meshes, tmp_path):
    """A pool respawns a worker whose initializer raises, forever: the parent builds one renderer
    first, and a worker that still fails hands its error to the first task."""
    from synth import pipeline

    bad = {**SMALL, "background": {"kind": "images", "image_dir": str(tmp_path / "none")}}
    with pytest.raises(FileNotFoundError, match="does not exist"):
        run_render(meshes, tmp_path / "out", bad, workers=2, progress=False)
    pipeline._init_worker(pipeline.normalise_render_conf(bad), str(tmp_path / "out"))
    try:
        with pytest.raises(FileNotFoundError, match="does not exist"):
            pipeline._run_task((None, 0))
    finally:
        pipeline._worker = None


def test_bad_object_is_skipped_and_listed(meshes, tmp_path):
    root = tmp_path / "meshes"
    shutil.copytree(meshes, root)
    broken = root / "broken" / "cube"
    broken.mkdir(parents=True)
    (broken / "model.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n garbage\n")
    summary = run_render(root, tmp_path / "out", SMALL, progress=False)
    assert summary.rendered == 4
    assert list(summary.skipped_objects) == ["broken/cube"]
    assert "broken/cube" in summary.format()
    with pytest.raises(RenderJobError, match="strict"):
        run_render(root, tmp_path / "out2", SMALL, progress=False, strict=True)


def test_empty_folder_fails_fast(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(RenderJobError, match="no meshes"):
        run_render(tmp_path / "empty", tmp_path / "out", SMALL, progress=False)
    with pytest.raises(RenderJobError, match="does not exist"):
        run_render(tmp_path / "missing", tmp_path / "out", SMALL, progress=False)


def test_low_overlap_pairs_are_reported(meshes, tmp_path):
    conf = {**SMALL, "pairs_per_mesh": 1, "min_correspondences": 10**9, "max_attempts": 2}
    summary = run_render(meshes, tmp_path, conf, progress=False)
    assert summary.rendered == 0 and len(summary.failed_pairs) == 2
    assert "min_correspondences" in summary.failed_pairs[0][1]


def test_cli_render_with_preview_and_overrides(meshes, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(
        [
            "render", "--meshes", str(meshes), "--out", str(out), "--pairs-per-mesh", "1",
            "--baseline", "hard", "--preview", "--quiet",
            "render.camera.width=160", "render.camera.height=120",
            "render.min_correspondences=100",
        ]
    )  # fmt: skip
    assert rc == 0
    assert (out / "preview.png").stat().st_size > 1000
    info = json.loads((out / ds.DATASET_INFO).read_text())
    assert info["render"]["camera"]["baseline"] == [60.0, 90.0]
    for r in ds.PairDataset(out).records:
        assert 60.0 <= r.angle_deg <= 90.0
    assert "pairs: 2 rendered" in capsys.readouterr().out


def test_cli_unknown_key_lists_valid_keys(meshes, tmp_path, capsys):
    rc = main(["render", "--meshes", str(meshes), "--out", str(tmp_path), "render.nope=1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown config key 'render.nope'" in err and "render.pairs_per_mesh" in err


def test_cli_bad_baseline_is_a_clear_error(meshes, tmp_path, capsys):
    rc = main(["render", "--meshes", str(meshes), "--out", str(tmp_path), "--baseline", "wide"])
    assert rc != 0
    assert "baseline" in capsys.readouterr().err


def test_a_folder_with_gltf_objects_records_how_gltf_is_loaded(meshes, tmp_path):
    """glTF meshes are turned to +Z up since GLTF_LOADER 2: renders of a folder holding any are
    told apart from those made before (their identity says so); other folders are unchanged."""
    import trimesh

    from adapt.pairs.rendered import render_dir
    from synth.pipeline import GLTF_LOADER, normalise_render_conf, render_identity

    conf = normalise_render_conf(SMALL)
    assert "gltf_loader" not in render_identity(conf, ["obj", "ycb"])
    assert render_identity(conf, ["obj", "gltf"])["gltf_loader"] == GLTF_LOADER
    mixed = tmp_path / "mixed"
    shutil.copytree(meshes, mixed)
    (mixed / "glb").mkdir()
    trimesh.creation.box(extents=(1.0, 2.0, 0.5)).export(mixed / "glb" / "tall.glb")
    assert render_dir(tmp_path, mixed, conf) != render_dir(tmp_path, meshes, conf)
    some = sorted(p.parent.relative_to(meshes).as_posix() for p in meshes.rglob("model.obj"))[:1]
    run_render(mixed, tmp_path / "out", SMALL, progress=False, mesh_ids=some)
    info = json.loads((tmp_path / "out" / ds.DATASET_INFO).read_text())
    assert info["render"]["gltf_loader"] == GLTF_LOADER  # the folder's, not the objects'
