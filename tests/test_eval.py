"""`adapt eval` on procedural meshes: determinism, baseline rows, held-out selection, errors."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch

from adapt.cli import main
from adapt.jobs.evaluate import EvalError, held_out_objects, parse_baselines
from synth.meshes import scan_meshes

TINY = [
    "render.camera.width=192", "render.camera.height=144", "render.min_correspondences=300",
    "features.extractor.max_keypoints=96",
]  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def meshes(demo_meshes, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval_meshes")
    for folder in sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[:3]:
        shutil.copytree(folder, root / folder.relative_to(demo_meshes))
    return root


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("eval_cache")


def run_eval_cli(
    meshes: Path, cache: Path, ckpt: str, out: Path, *flags: str, overrides: tuple = ()
) -> int:
    """``adapt eval`` with the tiny settings (flags first: overrides are the trailing words)."""
    args = ["eval", "--meshes", str(meshes), "--ckpt", ckpt, "--out", str(out), "--quiet",
            "--pairs-per-object", "1", *flags, *TINY, f"data.cache_dir={cache}",
            f"features.cache_dir={cache / 'features'}", *overrides]  # fmt: skip
    return main(args)


#: Views and keypoints enough for SIFT to find ~60-110 matches per Easy pair (with the TINY
#: settings ~35, and the pose of 2 of the 3 Easy pairs is off by 30-40 deg).
SIFT_VIEW = (
    "render.camera.width=320", "render.camera.height=240", "features.extractor.max_keypoints=256"
)  # fmt: skip


def test_sift_mnn_is_deterministic(meshes, cache, tmp_path, capsys):
    assert run_eval_cli(meshes, cache, "sift+mnn", tmp_path / "a", overrides=SIFT_VIEW) == 0
    printed = capsys.readouterr().out
    pngs = {p: p.stat().st_mtime_ns for p in cache.rglob("image0.png")}
    assert run_eval_cli(meshes, cache, "sift+mnn", tmp_path / "b", overrides=SIFT_VIEW) == 0
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("image0.png")} == pngs  # renders reused
    a = json.loads((tmp_path / "a" / "results.json").read_text())
    b = json.loads((tmp_path / "b" / "results.json").read_text())
    assert a["pairs"] == b["pairs"] and a["summary"] == b["summary"]
    assert len(a["pairs"]) == 6  # 3 objects x (1 easy + 1 hard)
    assert set(a["summary"]["subsets"]) == {"easy", "hard"}
    assert set(a["summary"]["categories"]["hard"]) == {"box", "cylinder", "sphere"}
    for key in ("acc@5", "acc@10", "acc@20", "auc@5", "auc@20", "precision", "recall",
                "failures", "near_identity"):  # fmt: skip
        assert key in a["summary"]["all"], key
    assert a["estimator"].startswith(("opencv", "poselib"))
    assert a["background"]["kind"] == "black" and a["model"]["kind"] == "baseline"
    assert a["config"]["eval"]["pairs_per_object"] == 1
    assert f"pose estimator: {a['estimator']}" in printed and "near_identity" in printed
    # Easy pairs (15-45 deg) of textured objects are solvable by SIFT+MNN: measured rotation
    # errors 4.7 / 1.8 / 2.8 deg (acc@20 100 %); a wrong pose, intrinsics or matching step
    # leaves them tens of degrees off. Floor: 2 of the 3 pairs within 20 deg.
    easy = [p for p in a["pairs"] if p["subset"] == "easy"]
    assert sum(p["rot_err"] is not None and p["rot_err"] < 20 for p in easy) >= 2
    assert a["summary"]["subsets"]["easy"]["acc@20"] >= 60
    assert a["summary"]["subsets"]["easy"]["precision"] >= 50  # measured 69 %


def test_aliked_mnn_with_ratio_and_random_background(meshes, cache, tmp_path, capsys):
    out = tmp_path / "aliked"
    rc = run_eval_cli(
        meshes, cache, "aliked+mnn", out, "--background", "noise", "--baseline", "easy",
        overrides=("eval.mnn_ratio=0.9",),
    )  # fmt: skip
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["background"]["kind"] == "noise"
    assert {p["subset"] for p in res["pairs"]} == {"easy"} and len(res["pairs"]) == 3
    assert res["model"]["identity"]["mnn_ratio"] == 0.9
    assert res["model"]["identity"]["features"]["local"]["extractor"] == "aliked"


def fake_checkpoint(folder: Path, train: list[str], val: list[str]) -> Path:
    """A checkpoint folder with the bundled LightGlue weights and a card naming instances."""
    from adapt.models import get_matcher
    from adapt.training import save_weights

    model = get_matcher("lightglue", {"features": "aliked"})
    folder.mkdir(parents=True)
    save_weights(folder / "best.safetensors", model.state_dict())
    card = {
        "matcher": {"name": "lightglue", "conf": model.conf},
        "features": {
            "extractor": {"name": "aliked", "model": "aliked-n16", "max_keypoints": 96},
            "guidance": {"name": "none"},
        },
        "instances": {"train": train, "val": val},
    }
    (folder / "card.json").write_text(json.dumps(card))
    return folder


def test_held_out_excludes_the_cards_objects(meshes, cache, tmp_path, capsys):
    ids = sorted(r.mesh_id for r in scan_meshes(meshes))
    ckpt = fake_checkpoint(tmp_path / "ckpt", [ids[0]], [ids[1]])
    out = tmp_path / "out"
    assert run_eval_cli(meshes, cache, str(ckpt), out, "--baseline", "hard") == 0
    res = json.loads((out / "results.json").read_text())
    assert res["test_objects"] == [ids[2]]
    assert res["held_out"]["excluded"] == ids[:2]
    assert {p["mesh_id"] for p in res["pairs"]} == {ids[2]}
    assert (
        res["model"]["matcher"] == "lightglue"
        and len(res["model"]["identity"]["weights_sha256"]) == 64
    )
    capsys.readouterr()
    # Explicit test ids may not include the card's training objects.
    rc = run_eval_cli(
        meshes, cache, str(ckpt), tmp_path / "o2", overrides=(f"eval.test_ids=[{ids[0]}]",)
    )
    assert rc == 2 and "trained or validated on" in capsys.readouterr().err


def test_held_out_selection_rules():
    class Rec:
        def __init__(self, mesh_id: str):
            self.mesh_id = mesh_id

    recs = [Rec(i) for i in ("a", "b", "c", "d")]
    card = {"instances": {"train": ["a"], "val": ["b"]}}
    objs, how = held_out_objects(recs, None, card)
    assert [r.mesh_id for r in objs] == ["c", "d"] and how["excluded"] == ["a", "b"]
    objs, _ = held_out_objects(recs, ["d"], card)
    assert [r.mesh_id for r in objs] == ["d"]
    assert [r.mesh_id for r in held_out_objects(recs, None, None)[0]] == ["a", "b", "c", "d"]
    with pytest.raises(EvalError, match="not found"):
        held_out_objects(recs, ["zzz"], card)
    with pytest.raises(EvalError, match="no held-out objects"):
        held_out_objects(recs[:2], None, card)


def test_parse_baselines():
    assert parse_baselines("easy,hard") == ["easy", "hard"]
    assert parse_baselines("easy,30,50") == ["easy", "30,50"]
    assert parse_baselines(["hard", [10, 20]]) == ["hard", "10,20"]
    with pytest.raises(EvalError):
        parse_baselines("easy,30")
    with pytest.raises(EvalError, match="twice"):
        parse_baselines("easy,easy")
    # YAML reads `eval.baselines=30` (and `--baseline 30`) as a number: a usage error, and
    # numbers in a list are a range
    with pytest.raises(EvalError, match="baseline '30': expected easy, hard or a LO,HI range"):
        parse_baselines(30)
    assert parse_baselines([30, 50]) == ["30,50"]
    assert parse_baselines(["easy", 30, 50.5]) == ["easy", "30,50.5"]


def test_unknown_checkpoint(meshes, cache, tmp_path, capsys):
    rc = run_eval_cli(meshes, cache, str(tmp_path / "nope"), tmp_path / "o")
    assert rc == 2 and "sift+mnn" in capsys.readouterr().err


def test_match_threshold_and_keypoints_apply_to_every_learned_matcher(tmp_path):
    from adapt.jobs.evaluate import build_eval_config, load_eval_model

    conf = build_eval_config("quick", [f"data.cache_dir={tmp_path}", "eval.match_threshold=0.02"])
    card_kpts = load_eval_model("superglue", conf).features.conf["extractor"]["max_keypoints"]
    conf["eval"]["max_keypoints"] = card_kpts + 64
    for name in ("lightglue", "superglue", "aliked+mnn"):
        model = load_eval_model(name, conf)
        assert model.features.conf["extractor"]["max_keypoints"] == card_kpts + 64, name
    lightglue = load_eval_model("lightglue", conf)
    assert lightglue.identity["matcher"]["conf"]["filter_threshold"] == 0.02
    superglue = load_eval_model("superglue", conf)  # our base: a checkpoint folder with a card
    assert superglue.identity["filter_threshold"] == 0.02
    assert superglue.card["matcher"]["conf"]["filter_threshold"] != 0.02  # the card is unchanged
    conf["eval"]["match_threshold"] = {"superglue": 0.3}
    assert load_eval_model("superglue", conf).identity["filter_threshold"] == 0.3
    lightglue = load_eval_model("lightglue", conf)  # not named: keeps its own threshold
    assert lightglue.identity["matcher"]["conf"]["filter_threshold"] == conf["matcher"].get(
        "filter_threshold", 0.1
    )
    conf["eval"]["match_threshold"] = 2.0
    with pytest.raises(EvalError, match="match_threshold"):
        load_eval_model("lightglue", conf)
    conf["eval"]["match_threshold"], conf["eval"]["max_keypoints"] = None, 0
    with pytest.raises(EvalError, match="max_keypoints"):
        load_eval_model("lightglue", conf)


def test_a_misspelt_matcher_in_match_threshold_is_refused(tmp_path):
    """`eval.match_threshold={lightglu: 0.02}` would leave lightglue at its own threshold."""
    from adapt.jobs.evaluate import build_eval_config, fixed_match_threshold, load_eval_model
    from adapt.models import MATCHERS
    from synth.config import ConfigError

    conf = build_eval_config(
        "quick", [f"data.cache_dir={tmp_path}", "eval.match_threshold={lightglu: 0.02}"]
    )
    valid = re.escape(", ".join(MATCHERS))
    with pytest.raises(ConfigError, match=f"match_threshold has unknown .* lightglu; use {valid}"):
        load_eval_model("lightglue", conf)
    conf["eval"]["match_threshold"] = {"lightglue": 0.02, "superglue": 0.2}
    assert fixed_match_threshold(conf, "lightglue") == 0.02
    assert fixed_match_threshold(conf, "omniglue") is None
    conf["eval"]["match_threshold"] = 0.3
    assert fixed_match_threshold(conf, "omniglue") == 0.3


# ----------------------------------------------------------------------------- the two accuracies
def _scored_row(pair_id: str, rot: float | None, trans: float | None) -> dict:
    """A per-pair row as ``results.json`` holds it (errors in deg, ``None`` = failed pose)."""
    failed = rot is None
    return {
        "pair_id": pair_id, "mesh_id": pair_id.split("/")[0], "category": "box",
        "subset": "easy", "rot_err": rot, "trans_err": trans,
        "max_err": None if failed else max(rot, trans), "failed": failed,
        "near_identity": False, "n_matches": 20, "n_inliers": 10, "n_predicted": 20,
        "n_correct": 10, "n_gt": 40,
    }  # fmt: skip


#: rotation / translation-direction errors (deg): the first pair's rotation is good but its
#: translation direction is 30 deg off, the third is the other way round, the last failed.
HAND_ROWS = [
    _scored_row("a/0", 2.0, 30.0),
    _scored_row("a/1", 3.0, 4.0),
    _scored_row("b/0", 12.0, 1.0),
    _scored_row("b/1", None, None),
]


def test_rotation_and_max_error_accuracies_on_hand_made_rows():
    from adapt.jobs.evaluate import restore_pairs, summarise

    summ = summarise(restore_pairs(HAND_ROWS))["all"]
    # rotation below 5 / 10 / 20: {a/0, a/1} / {a/0, a/1} / {a/0, a/1, b/0} of 4 pairs
    assert [summ[f"acc@{t}"] for t in (5, 10, 20)] == [50.0, 50.0, 75.0]
    # max(rot, trans) 30 / 4 / 12 / inf: a/0 never counts, b/0 only at 20
    assert [summ[f"acc_max@{t}"] for t in (5, 10, 20)] == [25.0, 25.0, 50.0]
    assert summ["auc@20"] < summ["acc_max@20"]  # AUC integrates the same max-error curve


def test_eval_table_names_the_error_of_each_accuracy():
    from adapt.jobs.evaluate import format_eval_table, restore_pairs, summarise

    results = {
        "model": {"name": "m", "kind": "baseline", "matcher": "mnn", "guidance": "none"},
        "estimator": "opencv", "background": {"kind": "black"}, "test_objects": ["a", "b"],
        "held_out": {"how": "all"}, "summary": summarise(restore_pairs(HAND_ROWS)),
    }  # fmt: skip
    lines = format_eval_table(results).splitlines()
    # columns are two or more spaces apart; a heading holds at most one space ("rot acc@5")
    heads = re.split(r"\s{2,}", next(line for line in lines if line.startswith("subset")))
    assert [h for h in heads if "@" in h] == [
        f"{e} {k}@{t}" for e, k in (("rot", "acc"), ("max(R,t)", "acc"), ("max(R,t)", "auc"))
        for t in (5, 10, 20)
    ]  # fmt: skip
    all_row = dict(zip(heads, re.split(r"\s{2,}", lines[-1])))
    assert all_row["rot acc@5"] == "50.0" and all_row["max(R,t) acc@5"] == "25.0"
    assert "rot acc = % of pairs with rotation error" in "\n".join(lines)


def test_zero_shot_threshold_is_chosen_on_val_ids(meshes, cache, tmp_path):
    """`adapt eval --ckpt lightglue eval.val_ids=[...]`: the zero-shot model gets its threshold
    by the fine-tunes' rule on those objects, which leave the test set, and its protocol says
    so (so it compares with a fine-tune validated on the same objects)."""
    from synth.meshes import scan_meshes

    ids = sorted(r.mesh_id for r in scan_meshes(meshes))
    out = tmp_path / "zero"
    rc = run_eval_cli(meshes, cache, "lightglue", out, overrides=(
        f"eval.val_ids=[{ids[0]}]", "data.val_pairs.easy=1", "data.val_pairs.hard=0",
        "eval.match_threshold=null"))  # fmt: skip
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert ids[0] not in res["test_objects"] and len(res["test_objects"]) == len(ids) - 1
    point = res["protocol"]["operating_point"]["match_threshold"]
    assert point["chosen_on_validation"] and point["val_objects"] == [ids[0]]


def test_test_renders_are_clean_unless_eval_camera_effects(tmp_path):
    """Camera effects augment training renders; the test pairs (and so the protocol a result
    is cached and compared under) stay those of a recipe without effects."""
    from adapt.jobs.evaluate import (
        build_eval_config,
        load_eval_model,
        model_protocol,
        test_render_conf,
    )
    from synth.pipeline import render_identity

    base = [f"data.cache_dir={tmp_path}", "eval.match_threshold=0.02"]
    quick = build_eval_config("quick", base)
    assert any(e["prob"] > 0 for e in quick["render"]["effects"].values())  # the recipe's
    off = [f"render.effects.{k}.prob=0" for k in quick["render"]["effects"]]
    clean = build_eval_config("quick", base + off)
    assert render_identity(test_render_conf(quick)) == render_identity(clean["render"])
    assert render_identity(quick["render"]) != render_identity(clean["render"])
    model = load_eval_model("lightglue", quick)
    assert model_protocol(model, quick).hash() == model_protocol(model, clean).hash()

    kept = build_eval_config("quick", base + ["eval.camera_effects=true"])
    assert test_render_conf(kept) is kept["render"]
    assert model_protocol(model, kept).hash() != model_protocol(model, clean).hash()
    with pytest.raises(Exception, match="camera_effects"):
        build_eval_config("quick", base + ["eval.camera_effects=3"])


@pytest.mark.parametrize("section", ["ground", "clutter"])
def test_test_renders_leave_out_a_ground_or_clutter_unless_eval_keeps_them(tmp_path, section):
    """A ground plane (render.ground) and clutter (render.clutter) augment training renders like
    the camera effects: the test pairs leave them out unless eval.ground / eval.clutter."""
    from adapt.jobs.evaluate import build_eval_config, test_render_conf
    from synth.pipeline import render_identity

    base = [f"data.cache_dir={tmp_path}", "eval.match_threshold=0.02"]
    clean = build_eval_config("quick", base)
    drawn = build_eval_config("quick", base + [f"render.{section}.prob=0.5"])
    assert render_identity(drawn["render"])[section]["prob"] == 0.5
    assert render_identity(test_render_conf(drawn)) == render_identity(test_render_conf(clean))
    kept = build_eval_config("quick", base + [f"render.{section}.prob=0.5", f"eval.{section}=true"])
    assert render_identity(test_render_conf(kept))[section]["prob"] == 0.5
