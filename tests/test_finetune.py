"""`adapt finetune` end to end on procedural meshes, and its fail-fast input checks."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from adapt.cli import main
from adapt.jobs.finetune import FinetuneJob
from synth.dataset import PairDataset, read_image

TINY = [
    "data.instances=1", "data.val_instances=1",
    "data.pairs.easy=1", "data.pairs.hard=1", "data.val_pairs.easy=1", "data.val_pairs.hard=0",
    "render.camera.width=192", "render.camera.height=144", "render.min_correspondences=300",
    "features.extractor.max_keypoints=96", "data.train_keypoints=64",
    "train.steps=4", "train.batch_size=2", "train.val_every=2", "train.num_workers=0",
]  # fmt: skip


def tiny_conf(tmp: Path) -> dict:
    from adapt.jobs.recipe import build_config

    conf = build_config("quick", TINY + [f"data.cache_dir={tmp / 'cache'}"])
    return conf


@pytest.fixture(scope="module")
def meshes(demo_meshes, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ft_meshes")
    for folder in sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[:3]:
        shutil.copytree(folder, root / folder.relative_to(demo_meshes))
    return root


@pytest.fixture(scope="module")
def finished(meshes, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ft")
    job = FinetuneJob(meshes, tiny_conf(tmp), tmp / "ckpt", progress=False)
    frozen_before = {k: v.clone() for k, v in job.features.extractor.state_dict().items()}
    matcher_before = {k: v.clone() for k, v in job.model.state_dict().items()}
    job.prepare()
    summary = job.fit()
    return tmp, job, summary, frozen_before, matcher_before


def test_checkpoint_folder_and_card(finished):
    tmp, job, summary, _, _ = finished
    out = tmp / "ckpt"
    for name in ("best.safetensors", "last.safetensors", "card.json", "metrics.jsonl"):
        assert (out / name).is_file(), name
    card = json.loads((out / "card.json").read_text())
    assert card["matcher"]["name"] == "lightglue"
    assert card["base"]["kind"] == "pretrained" and len(card["base"]["sha256"]) == 64
    assert card["guidance"] == "none"
    assert len(card["features_identity"]["local"]["weights_sha256"]) == 64
    assert len(card["instances"]["train"]) == 1 and len(card["instances"]["val"]) == 1
    assert not set(card["instances"]["train"]) & set(card["instances"]["val"])
    assert card["steps"] == 4 and "acc@10" in json.dumps(card)
    assert summary["steps"] == 4
    # the validation that chose `best` is scored under a recorded protocol
    protocol = card["protocol"]
    point = protocol["operating_point"]["match_threshold"]  # each checkpoint at its own
    assert point["chosen_on_validation"] and point["val_objects"] == card["instances"]["val"]
    assert protocol["test_set"]["seed_offset"] == 1000
    assert protocol["pose"]["backend"].startswith("opencv")
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("val/acc@5" in r for r in rows)


def test_only_the_matcher_trains(finished):
    _, job, _, frozen_before, matcher_before = finished
    after = job.features.extractor.state_dict()
    assert all(torch.equal(frozen_before[k], after[k]) for k in frozen_before)
    assert not job.features.extractor.training
    assert all(not p.requires_grad for p in job.features.extractor.parameters())
    # the last weights moved (job.model holds `best`, which may be the base: do no harm)
    from safetensors.torch import load_file

    last = load_file(str(job.out / "last.safetensors"))
    changed = [k for k, v in last.items() if not torch.equal(v, matcher_before[k])]
    assert changed, "the matcher did not change"
    item = job.train_pairs[0]
    assert item["keypoints0"].shape == (64, 2) and item["gt_matches0"].shape == (64,)
    assert len(job.val_pairs[0]["keypoints0"]) == 96  # validation sees every keypoint


def test_renders_are_cached_and_reused(finished, meshes):
    tmp, job, _, _, _ = finished
    renders = sorted((tmp / "cache" / "renders").iterdir())
    assert len(renders) == 3  # train easy, train hard, val easy
    before = {p: p.stat().st_mtime_ns for p in (tmp / "cache").rglob("*.png")}
    again = FinetuneJob(meshes, tiny_conf(tmp), tmp / "ckpt2", progress=False)
    again.prepare()
    assert {p: p.stat().st_mtime_ns for p in (tmp / "cache").rglob("*.png")} == before
    assert len(again.train_pairs) == len(job.train_pairs) == 2


def test_match_command_draws_matches(finished, tmp_path, capsys):
    tmp, job, _, _, _ = finished
    ds = PairDataset(job.train_pairs.items[0][0])
    rec = ds.records[0]
    img0, img1 = (str(ds.root / rec.files[f"image{v}"]) for v in (0, 1))
    out = tmp_path / "viz.png"
    assert main(["match", img0, img1, "--ckpt", str(tmp / "ckpt"), "--out", str(out)]) == 0
    printed = re.fullmatch(
        r"(\d+) matches, (\d+) inliers; picture: (.+)", capsys.readouterr().out.strip()
    )
    assert printed is not None and printed.group(3) == str(out)
    n = int(printed.group(1))
    # The checkpoint run the way `adapt eval` runs it (its own feature cache and loader) on the
    # same pair: the command must print and draw exactly these matches.
    from adapt.evaluation.pose import PoseEstimator
    from adapt.evaluation.viz import epipolar_inliers, match_canvas, pose_title, with_title_band
    from adapt.jobs.evaluate import build_eval_config, load_eval_model
    from adapt.pairs.rendered import MatchingPairs, collate

    conf = build_eval_config(None, [f"data.cache_dir={tmp_path / 'cache'}", "eval.device=cpu"])
    model = load_eval_model(str(tmp / "ckpt"), conf)
    item = MatchingPairs([ds], model.features)[0]
    m0 = np.asarray(model.match(collate([item])))
    k0, k1 = item["keypoints0"].numpy(), item["keypoints1"].numpy()
    assert n == int((m0 >= 0).sum()) > 0
    p0, p1 = k0[m0 >= 0], k1[m0[m0 >= 0]]
    # inliers of a fundamental matrix (no cameras known) green, outliers red
    inliers = epipolar_inliers(p0, p1, PoseEstimator.default_conf["ransac_th_px"])
    assert int(printed.group(2)) == int(inliers.sum()) > 0
    canvas = match_canvas(read_image(Path(img0)), read_image(Path(img1)), p0, p1, inliers)
    expected = with_title_band(canvas, pose_title("ckpt", n, inliers, None))
    np.testing.assert_array_equal(read_image(out), expected)


# ----------------------------------------------------------------------------- bad input
def run_cli(args, capsys) -> tuple[int, str]:
    rc = main(["finetune", "--quiet", *args, *TINY])
    return rc, capsys.readouterr().err


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, err = run_cli(["--meshes", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "no meshes" in err


def test_more_instances_than_meshes(meshes, tmp_path, capsys):
    rc, err = run_cli(
        ["--meshes", str(meshes), "--out", str(tmp_path / "o"), "--instances", "7"], capsys
    )
    assert rc == 2 and "only 3 loadable meshes" in err


def test_all_meshes_fail_to_load(tmp_path, capsys):
    bad = tmp_path / "bad" / "thing"
    bad.mkdir(parents=True)
    (bad / "model.obj").write_text("this is not an obj\n")
    rc, err = run_cli(["--meshes", str(tmp_path / "bad"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and ("could be loaded" in err or "no meshes" in err)


def test_unwritable_output(meshes, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc, err = run_cli(["--meshes", str(meshes), "--out", str(blocker / "sub")], capsys)
    assert rc == 2 and "--out" in err and "lies under" in err


def test_base_of_another_matcher(meshes, tmp_path, capsys):
    base = tmp_path / "sg"
    base.mkdir()
    (base / "card.json").write_text(json.dumps({"matcher": {"name": "superglue", "conf": {}}}))
    (base / "best.safetensors").write_bytes(b"")
    rc, err = run_cli(
        ["--meshes", str(meshes), "--out", str(tmp_path / "o"), "--base", str(base)], capsys
    )
    assert rc == 2 and "superglue checkpoint, not lightglue" in err


def test_base_trained_on_other_features(meshes, tmp_path, capsys):
    """ALIKED and DISK descriptors are both 128-d: a LightGlue checkpoint of DISK features loads
    into an ALIKED run, so the card's features are checked, before any rendering."""
    base = tmp_path / "lg-disk"
    base.mkdir()
    card = {
        "matcher": {"name": "lightglue", "conf": {}},
        "features": {"extractor": {"name": "disk", "model": "depth", "max_keypoints": 512}},
    }
    (base / "card.json").write_text(json.dumps(card))
    (base / "best.safetensors").write_bytes(b"")
    rc, err = run_cli(
        ["--meshes", str(meshes), "--out", str(tmp_path / "o"), "--base", str(base)], capsys
    )
    assert rc == 2 and "trained on disk (depth) features" in err
    assert "features.extractor.name=disk features.extractor.model=depth" in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_explicit_objects_obey_exclude_ids_and_category():
    """Drawn objects skip data.exclude_ids (often the test objects) and other categories;
    explicit train_ids / val_ids may not slip past either."""
    from adapt.jobs.finetune import FinetuneError, select_instances
    from adapt.jobs.recipe import DATA_DEFAULTS
    from synth.meshes import MeshRecord

    records = [MeshRecord(f"m{i}", "Shoe" if i % 2 else "Mug", Path(f"m{i}.obj"), None, "obj")
               for i in range(8)]  # fmt: skip
    data = {**DATA_DEFAULTS, "instances": 2, "val_instances": 1, "exclude_ids": ["m1"]}
    train, val = select_instances(records, data)
    assert "m1" not in {r.mesh_id for r in train + val}
    with pytest.raises(FinetuneError, match="exclude_ids excludes.*m1"):
        select_instances(records, {**data, "train_ids": ["m3", "m1"]})
    with pytest.raises(FinetuneError, match="val_ids.*exclude_ids excludes"):
        select_instances(records, {**data, "train_ids": ["m3"], "val_ids": ["m1"]})
    with pytest.raises(FinetuneError, match=r"outside data.category='Shoe': m2 \(Mug\)"):
        select_instances(records, {**data, "category": "Shoe", "train_ids": ["m3", "m2"]})
    train, val = select_instances(records, {**data, "category": "Shoe", "train_ids": ["m3"]})
    assert [r.mesh_id for r in train] == ["m3"] and all(r.category == "Shoe" for r in val)


def test_existing_run_needs_resume(finished, meshes, capsys):
    tmp = finished[0]
    rc, err = run_cli(["--meshes", str(meshes), "--out", str(tmp / "ckpt")], capsys)
    assert rc == 2 and "--resume" in err


def test_resuming_a_finished_run_says_there_is_nothing_to_train(finished, meshes, tmp_path, capsys):
    tmp = finished[0]
    shutil.copytree(tmp / "ckpt", tmp_path / "ckpt")
    before = (tmp_path / "ckpt" / "last.safetensors").read_bytes()
    args = ["finetune", "--quiet", "--resume", "--meshes", str(meshes), "--out"]
    rc = main([*args, str(tmp_path / "ckpt"), *TINY, f"data.cache_dir={tmp / 'cache'}"])
    assert rc == 0
    assert "nothing to train: the run already has its 4 steps" in capsys.readouterr().out
    assert (tmp_path / "ckpt" / "last.safetensors").read_bytes() == before


def test_matcher_retargets_the_recipe_file_and_keeps_command_line_overrides(tmp_path, caplog):
    from adapt.jobs.recipe import build_config
    from synth.config import resolve_recipe

    late = tmp_path / "late.yaml"
    late.write_text(
        f"extends: {resolve_recipe('quick')}\ntrain:\n  train_params: [transformers.8]\n"
    )
    own = build_config(str(late))
    assert own["matcher"]["name"] == "lightglue" and own["train"]["train_params"] == [
        "transformers.8"
    ]
    with caplog.at_level("WARNING", logger="adapt.jobs.recipe"):
        other = build_config(str(late), matcher="omniglue")
    # the recipe's matcher options and layer names are LightGlue's: neither carries over
    assert other["matcher"] == {"name": "omniglue"} and other["train"]["train_params"] == "all"
    assert "reset to 'all'" in caplog.text
    explicit = build_config(
        str(late),
        ["train.train_params=[layers.5,head]", "matcher.size=cpu-small"],
        matcher="omniglue",
    )
    assert explicit["train"]["train_params"] == ["layers.5", "head"]
    assert explicit["matcher"] == {"name": "omniglue", "size": "cpu-small"}
    assert build_config(str(late), matcher="lightglue") == own


def test_finetune_command_keeps_an_explicit_train_params_for_another_matcher(
    meshes, tmp_path, capsys, monkeypatch
):
    import adapt.jobs.finetune

    seen = {}

    def fake_run(meshes, conf, out, **kw):
        seen.update(conf)
        return {"steps_this_run": 0, "steps": 4, "seconds": 0.0, "best": {}}

    monkeypatch.setattr(adapt.jobs.finetune, "run_finetune", fake_run)
    rc = main(["finetune", "--quiet", "--meshes", str(meshes), "--out", str(tmp_path / "o"),
               "--matcher", "superglue", "train.train_params=[layers.5,head]"])  # fmt: skip
    assert rc == 0 and seen["matcher"]["name"] == "superglue"
    assert seen["train"]["train_params"] == ["layers.5", "head"]


@pytest.mark.parametrize("name", ["omniglue", "superglue"])
def test_shipped_bases_are_the_default(meshes, tmp_path, name):
    from adapt.training.checkpoint_folder import BASE_DIR

    if not (BASE_DIR / name / "best.safetensors").is_file():
        pytest.skip(f"no shipped base for {name} in {BASE_DIR}")
    conf = tiny_conf(tmp_path)
    conf["matcher"] = {"name": name}
    conf["train"]["train_params"] = "all"
    job = FinetuneJob(meshes, conf, tmp_path / "o", progress=False)
    assert job.base_entry["kind"] == "checkpoint" and name in job.base_entry["path"]
    assert job.model.conf["size"] == job.base_entry["matcher"]["conf"]["size"]


def test_operating_point_is_chosen_on_validation_and_used_by_eval(finished):
    """The card's threshold is the grid value the rule picks on the validation pairs, each
    grid score is what the model gets when run at that threshold the ordinary way, and `adapt
    eval` scores the checkpoint at it unless eval.match_threshold fixes another."""
    from adapt.evaluation.evaluate import THRESHOLDS, evaluate_pairs, matcher_fn
    from adapt.evaluation.operating_point import (
        grid_results,
        lowest_within_se,
        pair_hits,
        rule_text,
    )
    from adapt.evaluation.pose import PoseEstimator
    from adapt.jobs.evaluate import load_eval_model, model_protocol

    tmp, job, summary, _, _ = finished
    ckpt = tmp / "ckpt"
    op = json.loads((ckpt / "card.json").read_text())["operating_point"]
    assert summary["operating_point"] == op
    assert op["match_threshold"] in op["grid"] and op["pairs"] == len(job.val_pairs)
    assert op["val_objects"] == sorted(r.mesh_id for r in job.val_objs)
    estimator = PoseEstimator(job.conf["eval"]["pose"])
    per_threshold = grid_results(job.model, job.val_pairs, job.device, estimator)
    hits = np.stack([pair_hits(per_threshold[t].pairs) for t in op["grid"]])
    n_se = job.conf["eval"]["threshold_se"]
    assert op["rule"] == rule_text(n_se)
    assert op["match_threshold"] == op["grid"][lowest_within_se(hits, n_se)]
    np.testing.assert_allclose(
        100 * hits.mean(axis=1), [op["acc_mean"][str(t)] for t in op["grid"]]
    )
    for th in (op["grid"][0], op["grid"][-1]):
        job.model.set_filter_threshold(th)
        ordinary = evaluate_pairs(job.val_pairs, matcher_fn(job.model, job.device), estimator,
                                  progress=False)  # fmt: skip
        s = ordinary.summary()
        assert np.mean([s[f"acc@{t}"] for t in THRESHOLDS]) == pytest.approx(
            op["acc_mean"][str(th)]
        )
        assert [r["n_matches"] for r in per_threshold[th].pairs] == [
            r["n_matches"] for r in ordinary.pairs
        ]
    conf = tiny_conf(tmp)
    conf["eval"]["match_threshold"] = None
    model = load_eval_model(str(ckpt), conf)
    assert model.matcher_conf["filter_threshold"] == op["match_threshold"]
    point = model_protocol(model, conf).operating_point["match_threshold"]
    assert point["chosen_on_validation"] and point["val_objects"] == op["val_objects"]
    conf["eval"]["match_threshold"] = 0.3
    fixed = load_eval_model(str(ckpt), conf)
    assert fixed.matcher_conf["filter_threshold"] == 0.3 and fixed.validated is None


def test_resuming_with_another_best_tolerance_picks_best_again_without_training(
    finished, meshes, tmp_path, capsys
):
    """`adapt finetune --resume train.best_tolerance=...` on a finished run: no step is trained,
    best becomes the kept weights of the step the new rule picks, and the card says so."""
    tmp = finished[0]
    folder = tmp_path / "ckpt"
    shutil.copytree(tmp / "ckpt", folder)
    last = load_file(str(folder / "last.safetensors"))
    args = ["finetune", "--quiet", "--resume", "--meshes", str(meshes), "--out", str(folder)]
    rc = main([*args, *TINY, f"data.cache_dir={tmp / 'cache'}", "train.best_tolerance=100"])
    assert rc == 0 and "nothing to train" in capsys.readouterr().out
    card = json.loads((folder / "card.json").read_text())
    assert "chosen again: best_tolerance 6.0 -> 100.0" in card["best"]["source"]
    assert card["trainer_conf"]["best_tolerance"] == 100.0 and card["operating_point"]
    pointer = json.loads((folder / "checkpoint.json").read_text())
    kept = folder / pointer["validated"][str(card["best"]["step"])]
    assert (folder / "best.safetensors").read_bytes() == kept.read_bytes()
    now = load_file(str(folder / "last.safetensors"))  # rewritten with the new trainer state
    assert now.keys() == last.keys() and all(torch.equal(now[k], last[k]) for k in last)


def test_the_operating_point_is_chosen_on_data_threshold_pairs(finished, meshes, tmp_path):
    """With more threshold pairs than validation pairs, the final threshold is chosen on the
    larger set (rendered once, after training), and resuming a finished run re-chooses it
    without training: the kept weights stay as they were."""
    tmp, job, _, _, _ = finished
    folder = tmp_path / "ckpt"
    shutil.copytree(tmp / "ckpt", folder)
    before = (folder / "best.safetensors").read_bytes()
    conf = tiny_conf(tmp)
    conf["data"]["threshold_pairs"] = {"easy": 2, "hard": 1}
    resumed = FinetuneJob(meshes, conf, folder, resume=True, progress=False)
    summary = resumed.fit()
    card = json.loads((folder / "card.json").read_text())
    op = card["operating_point"]
    assert summary["operating_point"] == op
    assert op["pairs_per_object"] == {"easy": 2, "hard": 1}
    assert len(job.val_pairs) < op["pairs"] <= 3 * len(job.val_objs)
    assert card["steps"] == job.conf["train"]["steps"]
    assert (folder / "best.safetensors").read_bytes() == before


def test_each_checkpoint_is_validated_at_its_own_operating_point(finished, meshes, tmp_path):
    """eval.val_threshold=grid: a validation scores the checkpoint at the grid threshold that
    suits it best (so the best checkpoint's row is its final operating point); model: at the
    matcher's filter_threshold."""
    tmp, job, _, _, _ = finished
    card = json.loads((tmp / "ckpt" / "card.json").read_text())
    op, best = card["operating_point"], card["best"]
    rows = [json.loads(x) for x in (tmp / "ckpt" / "metrics.jsonl").read_text().splitlines()]
    val = {r["step"]: r for r in rows if "val/acc_mean" in r}
    assert set(val) == {0, 2, 4}
    assert val[best["step"]]["val/threshold"] == op["match_threshold"]
    # the score at the chosen threshold (the rule may take a lower one than the best score's)
    chosen = op["acc_mean"][str(float(op["match_threshold"]))]
    assert val[best["step"]]["val/acc_mean"] == pytest.approx(chosen)

    conf = tiny_conf(tmp)  # the same cache: nothing is rendered again
    conf["eval"]["val_threshold"] = "model"
    fixed = FinetuneJob(meshes, conf, tmp_path / "fixed", progress=False)
    fixed.prepare()
    fixed.fit()
    rows = [json.loads(x) for x in (tmp_path / "fixed" / "metrics.jsonl").read_text().splitlines()]
    start = next(r for r in rows if r["step"] == 0 and "val/acc_mean" in r)
    assert "val/threshold" not in start
    fixed_card = json.loads((tmp_path / "fixed" / "card.json").read_text())
    # the kept step's validation ran at the matcher's own threshold, which the card's grid
    # (scored on the same pairs for the kept weights) holds
    grid = fixed_card["operating_point"]["acc_mean"]
    th = str(float(fixed.model.conf["filter_threshold"]))
    assert th in grid
    kept = next(r for r in rows if r["step"] == fixed_card["best"]["step"] and "val/acc_mean" in r)
    assert kept["val/acc_mean"] == pytest.approx(grid[th])
    assert fixed_card["protocol"]["operating_point"]["match_threshold"] == float(th)


def test_focus_counts_repeat_the_pairs_the_base_gets_wrong_in_the_focused_subsets():
    from adapt.jobs.finetune import focus_counts

    rows = [
        {"subset": "easy", "rot_err": 3.0},
        {"subset": "easy", "rot_err": 20.0},  # at the bound: wrong
        {"subset": "easy", "rot_err": float("inf")},  # no pose
        {"subset": "hard", "rot_err": 40.0},
        {"subset": "hard", "rot_err": 1.0},
    ]
    focus = {"factor": 3, "min_err_deg": 20.0, "subsets": ["easy"]}
    assert focus_counts(rows, focus) == [1, 3, 3, 1, 1]
    assert focus_counts(rows, {**focus, "subsets": None}) == [1, 3, 3, 3, 1]
    assert focus_counts(rows, {**focus, "factor": 1}) == [1] * 5


def test_matching_pairs_repeat_keeps_the_order_and_checks_the_counts(finished):
    _, job, _, _, _ = finished
    pairs = job.train_pairs
    ids = [r.pair_id for r in pairs.records]
    counts = [2] + [0] * (len(ids) - 1)
    assert [r.pair_id for r in pairs.repeat(counts).records] == [ids[0], ids[0]]
    assert len(pairs.repeat([1] * len(ids))) == len(pairs)
    with pytest.raises(ValueError, match="counts"):
        pairs.repeat([1])


def test_focus_trains_on_the_base_failures_more_often_and_caches_the_base_outcome(
    meshes, tmp_path, monkeypatch
):
    """data.focus: the base is scored once on the training pairs; the pairs it gets wrong
    (here every pair off by more than 1e-6 deg, so the focus is not empty) are sampled factor
    times per epoch; the card says how many; a second job reads the outcome from the cache."""
    import adapt.jobs.finetune as ft

    conf = tiny_conf(tmp_path)
    conf["data"]["pairs"] = {"easy": 2, "hard": 1}
    conf["data"]["focus"] = {"factor": 3, "min_err_deg": 1e-6, "subsets": ["easy"]}
    job = FinetuneJob(meshes, conf, tmp_path / "ckpt", progress=False)
    job.prepare()
    rows = json.loads(next((tmp_path / "cache" / "focus").glob("*.json")).read_text())["pairs"]
    assert [r["pair_id"] for r in rows] == [r.pair_id for r in job.train_pairs.records]
    counts = ft.focus_counts(rows, conf["data"]["focus"])
    assert counts.count(3) == sum(r["subset"] == "easy" for r in rows) > 0
    assert len(job.train_set) == sum(counts) == len(job.train_pairs) + 2 * counts.count(3)
    job.fit()
    card = json.loads((tmp_path / "ckpt" / "card.json").read_text())
    assert card["focus"]["focused_pairs"] == {"easy": counts.count(3), "hard": 0}
    assert card["focus"]["samples_per_epoch"] == sum(counts)
    assert card["pairs"]["train"] == len(job.train_pairs)

    def no_scoring(*args, **kwargs):
        raise AssertionError("the base outcome should come from the cache")

    monkeypatch.setattr(ft, "evaluate_pairs", no_scoring)
    again = FinetuneJob(meshes, conf, tmp_path / "again", progress=False)
    again.prepare()
    assert [r.pair_id for r in again.train_set.records] == [
        r.pair_id for r in job.train_set.records
    ]


def test_focus_on_an_unknown_subset_fails_before_any_work(meshes, tmp_path):
    from synth.config import ConfigError

    conf = tiny_conf(tmp_path)
    conf["data"]["focus"]["subsets"] = ["medium"]
    with pytest.raises(ConfigError, match="data.focus.subsets"):
        FinetuneJob(meshes, conf, tmp_path / "ckpt", progress=False)
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize(
    "train, message",
    [
        ({"lr_factors": {"decoder": 10}}, "lr_factors entry 'decoder' matches no trained"),
        ({"lr_factors": {"log_assignment": -1}}, "must be a positive number"),
        ({"train_params": ["decoder"]}, "train_params entry 'decoder' matches no parameter"),
    ],
)
def test_misnamed_parameters_fail_before_any_work(meshes, tmp_path, train, message):
    from synth.config import ConfigError

    conf = tiny_conf(tmp_path)
    conf["train"].update(train)
    with pytest.raises(ConfigError, match=message):
        FinetuneJob(meshes, conf, tmp_path / "ckpt", progress=False)
    assert not (tmp_path / "cache").exists()


def test_resume_continues_the_run_as_it_was_configured(finished, meshes, tmp_path, capsys):
    """`--resume` reuses the run's stored settings (no overrides repeated), refuses one that
    changes its data or model, naming each, and records the changes it allows."""
    tmp = finished[0]
    run = tmp_path / "ckpt"
    shutil.copytree(tmp / "ckpt", run)
    cache = f"data.cache_dir={tmp / 'cache'}"
    base = ["finetune", "--quiet", "--resume", "--meshes", str(meshes), "--out", str(run)]
    assert main([*base, cache]) == 0  # the recipe's defaults would be another run
    assert "nothing to train: the run already has its 4 steps" in capsys.readouterr().out
    rc = main([*base, cache, "data.pairs.easy=3", "train.lr=1e-3"])
    err = capsys.readouterr().err
    assert rc == 2 and "data.pairs.easy: 1 -> 3" in err and "train.lr: 3e-05 -> 0.001" in err
    assert main([*base, cache, "--instances", "2"]) == 2
    assert "data.instances: 1 -> 2" in capsys.readouterr().err
    assert main([*base, cache, "train.steps=6"]) == 0
    card = json.loads((run / "card.json").read_text())
    assert card["steps"] == 6 and card["resumes"] == [{"changed": {"train.steps": [4, 6]}}]
    assert card["instances"] == json.loads((tmp / "ckpt" / "card.json").read_text())["instances"]


def test_before_after_compares_the_fine_tune_with_its_base_on_objects_it_never_saw(
    finished, meshes, tmp_path, capsys
):
    """`adapt before-after CKPT`: base and fine-tune on the same held-out pairs, pictures of
    the same pairs, a paired comparison and a one-line verdict."""
    tmp = finished[0]
    card = json.loads((tmp / "ckpt" / "card.json").read_text())
    out = tmp_path / "ba"
    args = [
        "before-after",
        str(tmp / "ckpt"),
        "--meshes",
        str(meshes),
        "--out",
        str(out),
        "--quiet",
        "eval.pairs_per_object=2",
        f"data.cache_dir={tmp / 'cache'}",
    ]
    rc = main(args)
    printed = capsys.readouterr().out
    assert rc == 0
    ids = {p.parent.relative_to(meshes).as_posix() for p in meshes.rglob("model.obj")}
    held = ids - set(card["instances"]["train"] + card["instances"]["val"])
    zero = json.loads((out / "zero-shot" / "results.json").read_text())
    tuned = json.loads((out / "fine-tuned" / "results.json").read_text())
    assert sorted(zero["test_objects"]) == sorted(tuned["test_objects"])
    assert set(zero["test_objects"]) == held and held
    assert [r["pair_id"] for r in zero["pairs"]] == [r["pair_id"] for r in tuned["pairs"]]
    point = zero["protocol"]["operating_point"]["match_threshold"]
    assert point["val_objects"] == card["instances"]["val"]  # the fine-tune's rule and objects
    assert sorted(p.name for p in (out / "zero-shot" / "matches").iterdir()) == sorted(
        p.name for p in (out / "fine-tuned" / "matches").iterdir())  # fmt: skip
    assert "| fine-tuned |" in (out / "compare.md").read_text()
    last = printed.strip().splitlines()[-1]
    assert last.startswith(("fine-tuning gained", "fine-tuning LOST", "no gain could be shown"))


def test_before_after_verdict_says_which_gain_is_shown():
    """Pose accuracy decides; where it resolves nothing, a resolved precision gain is named as
    such, and neither resolved reads 'no gain could be shown'."""
    from adapt.studies.before_after import verdict
    from adapt.studies.compare import precision_gain

    def pairs(correct):  # two objects, two pairs each, 10 predicted matches per pair
        return [{"mesh_id": f"o{i // 2}", "pair_id": f"o{i // 2}/{i}", "n_predicted": 10,
                 "n_correct": c} for i, c in enumerate(correct)]  # fmt: skip

    prec = precision_gain(pairs([5, 5, 6, 6]), pairs([8, 8, 8, 9]))
    assert prec["gain"] == pytest.approx(27.5) and prec["better"] == 2
    assert prec["se"] == pytest.approx(2.5)  # object diffs 30 and 25 points
    row = {"mean_gain": 1.0, "object_se": 4.0, "n": 4, "objects": 2, "precision_gain": prec}
    text, shown = verdict(row)
    assert shown and text.startswith("fine-tuning gained match precision +27.5 +- 2.5")
    assert "pose accuracy +1.0 +- 4.0" in text
    weak = {**row, "precision_gain": {**prec, "gain": 4.0}}
    text, shown = verdict(weak)
    assert not shown and text.startswith("no gain could be shown") and "+4.0 +- 2.5" in text
    text, shown = verdict({**row, "mean_gain": 9.0})
    assert shown and text.startswith("fine-tuning gained +9.0 +- 4.0 points of mean rot acc")
    text, shown = verdict({**row, "mean_gain": -9.0})
    assert not shown and text.startswith("fine-tuning LOST")
    assert precision_gain([{"pair_id": "p", "n_predicted": 3}], [])["gain"] is None  # photos


def test_resume_from_another_folder_reads_the_paths_as_the_run_did(tmp_path, monkeypatch):
    """A run started in A with data.cache_dir=cache resumed from B reads A/cache (not B/cache),
    and the same relative paths given again in A are no change."""
    from adapt.jobs.finetune import FinetuneError, check_resume, resume_config

    start, elsewhere, out = tmp_path / "A", tmp_path / "B", tmp_path / "A" / "run"
    out.mkdir(parents=True)
    elsewhere.mkdir()
    recipe = {"data": {"cache_dir": "cache", "val_photos": "photos", "seed": 0},
              "render": {"background": {"image_dir": "debian"}}, "train": {"steps": 4}}  # fmt: skip
    (out / "card.json").write_text(json.dumps({"recipe": recipe, "cwd": str(start)}))
    monkeypatch.chdir(elsewhere)
    conf = resume_config(out, ["train.steps=8"])
    assert conf["data"]["cache_dir"] == str(start / "cache")
    assert conf["data"]["val_photos"] == str(start / "photos")
    assert conf["render"]["background"]["image_dir"] == "debian"  # a name, not a path
    card = json.loads((out / "card.json").read_text())
    assert check_resume(card, conf, out) == {"train.steps": [4, 8]}
    monkeypatch.chdir(start)
    assert check_resume(card, {**recipe, "train": {"steps": 4}}, out) == {}
    monkeypatch.chdir(elsewhere)  # the photos given again, relative, from B: other photos
    with pytest.raises(FinetuneError, match="data.val_photos"):
        check_resume(card, {**recipe, "train": {"steps": 4}}, out)
