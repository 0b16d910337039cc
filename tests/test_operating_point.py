"""The operating-point rule (adapt.evaluation.operating_point) and its replay on tuning objects
(bench/threshold_rule.py)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from adapt.evaluation.operating_point import (
    RULE,
    THRESHOLD_GRID,
    lowest_within_se,
    pair_hits,
    rotation_hits,
    rule_text,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from threshold_rule import RULES, model_name, replay_model, split_mix  # noqa: E402


def test_hits_count_failures_as_misses():
    rows = [{"rot_err": 3.0}, {"rot_err": 12.0}, {"rot_err": None}, {"rot_err": float("inf")}]
    np.testing.assert_allclose(pair_hits(rows), [1.0, 1 / 3, 0.0, 0.0])
    np.testing.assert_allclose(rotation_hits(np.array([np.nan, 7.0])), [0.0, 2 / 3])


def test_the_lowest_threshold_within_n_paired_se_of_the_best_is_kept():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 2, size=200).astype(float)
    noisy = base.copy()
    noisy[:3] = 1 - noisy[:3]  # threshold 0 differs from 1 on 3 of 200 pairs
    best = np.ones(200)
    hits = np.stack([noisy, base, best, base])
    # threshold 2 is far ahead of 0 and 1 (about half the pairs): it is kept at any n
    assert lowest_within_se(hits, 1) == 2
    assert lowest_within_se(hits, 2) == 2
    # 1 trails 2 by one pair net (2 pairs lost, 1 won: less than the SE of the difference),
    # so 1 is kept; 0 trails by 20 pairs and is not
    best = np.ones(200)
    best[199] = 0.0
    close = np.ones(200)
    close[:2] = 0.0
    hits = np.stack([np.concatenate([np.zeros(20), np.ones(180)]), close, best])
    assert lowest_within_se(hits, 1) == 1
    # a single pair has no SE: the best value, the lowest of a tie
    assert lowest_within_se(np.array([[0.0], [1.0], [1.0]])) == 1
    assert lowest_within_se(np.array([[1.0], [1.0]])) == 0


def test_two_se_reaches_a_threshold_that_one_se_does_not():
    """Threshold 0 misses 3 of the best one's 50 hits on 100 pairs: 1.75 paired SE below it,
    so one SE keeps the best, two (the default) keep 0."""
    best = np.concatenate([np.ones(50), np.zeros(50)])
    low = best.copy()
    low[:3] = 0.0
    hits = np.stack([low, best])
    gap = float((best - low).mean() / (np.std(best - low, ddof=1) / np.sqrt(100)))
    assert 1.7 < gap < 1.8
    assert lowest_within_se(hits, 1) == 1
    assert lowest_within_se(hits, 2) == 0
    assert lowest_within_se(hits) == 0
    assert lowest_within_se(hits, gap - 1e-6) == 1 and lowest_within_se(hits, gap + 1e-6) == 0


def test_the_rule_text_names_its_standard_errors():
    # the text of the cards of sweeps v5 / v6, so that their thresholds read as one-SE choices
    assert rule_text(1) == (
        "lowest grid threshold whose mean rot acc@5/10/20 on the validation pairs is within one "
        "paired SE of the best threshold's"
    )
    assert RULE == rule_text(2) and "within two paired SE" in RULE
    assert "within 1.5 paired SE" in rule_text(1.5)


def test_the_grid_is_increasing():
    assert list(THRESHOLD_GRID) == sorted(THRESHOLD_GRID)


def _payload(n_obj: int, per_subset: int, acc_by_threshold) -> dict:
    """Every pair of every object scores the same: errors 1 deg (a hit) or 90 (a miss) with
    the given share of hits at each of the thresholds 0.01, 0.1, 0.3."""
    rot = {}
    for th, share in zip((0.01, 0.1, 0.3), acc_by_threshold):
        k = int(round(share * 2 * per_subset))
        one = [1.0] * k + [90.0] * (2 * per_subset - k)
        rot[str(th)] = one * n_obj
    objects = [f"o{i}" for i in range(n_obj) for _ in range(2 * per_subset)]
    subsets = [s for _ in range(n_obj) for s in ["easy"] * per_subset + ["hard"] * per_subset]
    return {"grid": [0.01, 0.1, 0.3], "objects": objects, "subsets": subsets, "rot_err": rot}


def test_replay_scores_the_rules_against_the_held_out_best_of_all_scored_thresholds():
    payload = _payload(6, 4, (0.5, 0.75, 0.25))
    out = replay_model(payload, {"all": [0.01, 0.1, 0.3], "high": [0.3]}, [(2, 4)], 20, 0)
    assert out["all_objects"] == pytest.approx([50.0, 75.0, 25.0])
    cfg = out["2x4"]
    # identical objects: every rule on the full grid but the smoothed ones finds 0.1 (no
    # regret); smoothing with the edge neighbours prefers 0.01 here ((50+50+75)/3 > 50)
    # (as does the fixed reference, which looks at no validation pair); on 16 validation
    # pairs 0.01 trails 0.1 by 4 pairs, 2.2 paired SE: within 3 SE, not within 2
    for name in RULES:
        lowest = "smoothed" in name or "fixed" in name or "3 SE" in name
        assert cfg[f"all / {name}"]["regret"] == pytest.approx(25.0 if lowest else 0.0)
        assert cfg[f"all / {name}"]["chosen"] == {"0.01" if lowest else "0.1": 1.0}
    # ... and a grid without it pays its distance to the best scored threshold
    assert cfg["high / acc, ties high (to session 9)"]["regret"] == pytest.approx(50.0)


def test_replay_reads_a_grid_in_any_order_and_refuses_models_on_other_grids(tmp_path, monkeypatch):
    import json

    import threshold_rule

    def replay(*grid: str) -> dict:
        argv = ["threshold_rule.py", "replay", "--out", str(tmp_path), "--configs", "2x4",
                "--draws", "20", *(a for g in grid for a in ("--grid", g))]  # fmt: skip
        monkeypatch.setattr(sys, "argv", argv)
        assert threshold_rule.main() == 0
        return json.loads((tmp_path / "replay.json").read_text())

    for name, acc in (("omniglue-n0", (0.5, 0.75, 0.25)), ("omniglue-n10", (0.25, 0.5, 0.75))):
        (tmp_path / f"{name}.json").write_text(json.dumps(_payload(6, 4, acc)))
    # "fixed at the grid's lowest" and the within-SE rules read the grid from its lowest value
    assert replay("g=0.3,0.01,0.1") == replay("g=0.01,0.1,0.3")
    with pytest.raises(SystemExit, match="not scored"):
        replay("g=0.01,0.2")
    other = {**_payload(6, 4, (0.5, 0.75, 0.25)), "grid": [0.01, 0.1, 0.2]}
    (tmp_path / "superglue-n0.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="superglue-n0.json was scored on the grid"):
        replay("g=0.01,0.1")


def test_model_names_of_bases_and_fine_tune_folders(tmp_path):
    assert model_name("omniglue") == "omniglue-n0"
    run = tmp_path / "superglue-n30-b2e9efff"
    run.mkdir()
    assert model_name(str(run)) == "superglue-n30"
    assert model_name(f"{run}@0.5") == "superglue-n30-mix0.5"
    assert split_mix(f"{run}@0.25") == (str(run), 0.25)
    assert split_mix("omniglue") == ("omniglue", None)


def test_weight_mix_compares_each_model_with_its_base_at_their_own_operating_points():
    from weight_mix import compare

    def hits(per_threshold):  # G x P hits over 6 objects x (4 easy + 4 hard)
        return np.array([[v] * 48 for v in per_threshold], float)

    objects = np.array([f"o{i}" for i in range(6) for _ in range(8)])
    subsets = np.array(([["easy"] * 4 + ["hard"] * 4]) * 6).ravel()
    base = {"hits": hits([0.5, 0.4, 0.3, 0.2, 0.1, 0.0]), "objects": objects, "subsets": subsets}
    model = {"hits": hits([0.2, 0.7, 0.3, 0.2, 0.1, 0.0]), "objects": objects, "subsets": subsets}
    # the rule (identical pairs: no SE): the base at 0.01 (50 %), the model at 0.02 (70 %)
    out = compare(model, base, 2, 4, 10, 0)
    for s in ("all", "easy", "hard"):
        assert out[s]["replay"] == pytest.approx(20.0)
        assert out[s]["all"] == pytest.approx(20.0)
        assert out[s]["se_pairs"] == pytest.approx(0.0)
        assert (out[s]["threshold"], out[s]["base_threshold"]) == (0.02, 0.01)
    other = dict(base, objects=np.roll(objects, 1))
    with pytest.raises(SystemExit, match="different pairs"):
        compare(model, other, 2, 4, 10, 0)


def test_threshold_pairs_default_to_the_validation_pairs_and_name_known_baselines():
    from adapt.recipe import build_config, threshold_pairs
    from synth.config import ConfigError

    conf = build_config("quick", [])
    assert threshold_pairs(conf["data"]) == {"easy": 8, "hard": 8}
    conf = build_config("quick", ["data.threshold_pairs={easy: 16, hard: 16}"])
    assert threshold_pairs(conf["data"]) == {"easy": 16, "hard": 16}
    conf = build_config("quick", ["data.threshold_pairs={easy: 2, hadr: 1}"])
    with pytest.raises(ConfigError, match="unknown baseline.*hadr"):
        threshold_pairs(conf["data"])


def test_mixed_checkpoint_folder_holds_the_mixed_weights_without_an_operating_point(tmp_path):
    import json

    import torch
    from checkpoint_scores import mixed_checkpoint_folder
    from safetensors.torch import load_file, save_file

    run = tmp_path / "omniglue-n10-abc"
    run.mkdir()
    save_file({"w": torch.zeros(3, dtype=torch.float16)}, str(tmp_path / "base.safetensors"))
    save_file({"w": torch.ones(3)}, str(run / "best.safetensors"))
    card = {"base": {"path": str(tmp_path / "base.safetensors")}, "operating_point": {"x": 1}}
    (run / "card.json").write_text(json.dumps(card))
    folder = mixed_checkpoint_folder(run, 0.5, tmp_path / "mixed")
    assert torch.allclose(load_file(str(folder / "best.safetensors"))["w"], torch.full((3,), 0.5))
    assert "operating_point" not in json.loads((folder / "card.json").read_text())
    assert load_file(str(run / "best.safetensors"))["w"].sum() == 3  # the run is untouched


def test_object_gains_average_each_objects_pairs_and_spot_family_members():
    from object_gains import FAMILY, object_gains

    objects = np.array(["065-a_cups"] * 2 + ["036_wood_block"] * 2)
    gains = object_gains((np.array([1.0, 0.0, 0.0, 0.0]), objects), (np.zeros(4), objects))
    assert gains == {"036_wood_block": 0.0, "065-a_cups": 50.0}
    assert FAMILY.match("065-a_cups") and not FAMILY.match("036_wood_block")
    with pytest.raises(SystemExit, match="different pairs"):
        object_gains((np.zeros(4), objects), (np.zeros(4), objects[::-1]))


def test_score_vs_sweep_reads_the_cards_threshold_and_checks_the_pair_ids(tmp_path, capsys):
    import json

    import score_vs_sweep

    ids = ["a/0000", "a/0001", "a/0002", "a/0003"]
    rows = [
        {"pair_id": i, "subset": s, "rot_err": e, "failed": False}
        for i, s, e in zip(ids, ["easy", "easy", "hard", "hard"], [15.0] * 4)
    ]
    (tmp_path / "sweep" / "evals").mkdir(parents=True)
    for key in ("lightglue-n0", "lightglue-n1"):
        (tmp_path / "sweep" / "evals" / f"{key}.json").write_text(json.dumps({"pairs": rows}))
    run = tmp_path / "run"
    run.mkdir()
    card = {
        "operating_point": {"match_threshold": 0.1},
        "matcher": {"name": "lightglue"},
        "instances": {"train": ["x"]},
        "steps": 9,
        "best": {"step": 9},
    }
    (run / "card.json").write_text(json.dumps(card))
    scores = tmp_path / "scores.json"
    # every pair within 5 deg at the card's 0.1, none at 0.01
    payload = {"pair_ids": ids, "rot_err": {"0.01": [None] * 4, "0.1": [1.0] * 4}}
    scores.write_text(json.dumps(payload))
    argv = ["x", "--sweep", str(tmp_path / "sweep"), "--scores", str(scores), "--run", str(run)]
    sys.argv = argv
    assert score_vs_sweep.main() == 0
    out = capsys.readouterr().out
    assert "threshold 0.1" in out and "all  100.0/100.0/100.0 vs lightglue-n0" in out
    assert "all  100.0/100.0/100.0 vs lightglue-n0 0.0/0.0/100.0: +66.7 ± 0.0" in out
    scores.write_text(json.dumps(dict(payload, pair_ids=ids[::-1])))
    with pytest.raises(SystemExit, match="other test pairs"):
        score_vs_sweep.main()


def test_grid_scorer_scores_every_threshold_from_one_matching_pass(demo_meshes, tmp_path):
    from checkpoint_scores import GridScorer

    from synth.config import resolve_recipe

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(
        f"extends: {resolve_recipe('quick')}\n"
        f"data: {{cache_dir: {tmp_path / 'cache'}}}\n"
        "render: {camera: {width: 192, height: 144}, min_correspondences: 300}\n"
        "features: {extractor: {max_keypoints: 96}}\n"
    )
    scorer = GridScorer(str(recipe), demo_meshes, pairs_per_object=1)
    some = sorted(scorer.records)[:1]
    results = scorer.grid("lightglue", scorer.test_sets(some), (0.01, 0.9))
    assert sorted(results) == [0.01, 0.9]
    low, high = (results[t].pairs for t in (0.01, 0.9))
    assert [r["pair_id"] for r in low] == [r["pair_id"] for r in high]
    assert {r["subset"] for r in low} == {"easy", "hard"} and len(low) == 2
    # one pass, two thresholds: the stricter one keeps a subset of the matches
    assert all(h["n_matches"] <= lo["n_matches"] for lo, h in zip(low, high))
    assert sum(r["n_matches"] for r in low) > sum(r["n_matches"] for r in high)


def test_checkpoint_candidates_are_the_base_and_every_kept_step(tmp_path):
    from checkpoint_scores import candidates

    ck = tmp_path / "checkpoints"
    ck.mkdir()
    for name in ("validated-00000000-aa", "validated-00000200-bb", "last-00000400-cc",
                 "validated-00000400-cc", "best-00000200-bb", "state-00000400-cc"):  # fmt: skip
        (ck / f"{name}.safetensors").write_bytes(b"")
    got = candidates(tmp_path)
    assert list(got) == ["base", "step 200", "step 400"]
    assert got["base"] is None and got["step 200"].name.startswith("validated-00000200")


def test_checkpoint_averages_name_and_average_the_chosen_saved_steps(tmp_path):
    import torch
    from checkpoint_scores import averaged_checkpoint_folder, averages, weights_label
    from safetensors.torch import load_file, save_file

    ck = tmp_path / "checkpoints"
    ck.mkdir()
    steps: dict = {"base": None}
    for step, value in ((200, 1.0), (400, 2.0), (600, 6.0)):
        f = ck / f"validated-{step:08d}-aa.safetensors"
        save_file({"w": torch.full((2,), value)}, str(f))
        steps[f"step {step}"] = f
    (tmp_path / "card.json").write_text(json.dumps({"operating_point": {"x": 1}}))
    every = averages(steps, "all")
    assert list(every) == ["average 200+400+600"]
    assert weights_label(every["average 200+400+600"]).startswith("mean(validated-00000200")
    two = averages(steps, "400,600")["average 400+600"]
    folder = averaged_checkpoint_folder(two, tmp_path, tmp_path / "avg")
    assert torch.allclose(load_file(str(folder / "best.safetensors"))["w"], torch.full((2,), 4.0))
    assert "operating_point" not in json.loads((folder / "card.json").read_text())
    with pytest.raises(SystemExit, match="not saved: \\[800\\]"):
        averages(steps, "200,800")
    with pytest.raises(SystemExit, match="two or more"):
        averages(steps, "200")


def test_subset_changes_are_paired_per_subset_and_overall():
    from checkpoint_scores import subset_changes

    subsets = ["easy", "easy", "hard", "hard"]
    scores = {
        "step 600": {"rot_err": [1.0, 30.0, 30.0, None], "subsets": subsets},
        "average": {"rot_err": [1.0, 1.0, 30.0, 30.0]},
    }
    got = subset_changes(scores, "step 600")
    assert got["average"]["easy"]["mean"] == pytest.approx(50.0)  # one pair 0 -> 100 points
    assert got["average"]["hard"]["mean"] == 0.0 and got["average"]["all"]["n"] == 4
    assert got["step 600"]["all"]["mean"] == 0.0
    with pytest.raises(SystemExit, match="not scored"):
        subset_changes(scores, "step 400")
    with pytest.raises(SystemExit, match="subsets"):
        subset_changes({"a": {"rot_err": [1.0]}}, "a")


def test_validation_value_is_the_acc_mean_at_the_chosen_threshold():
    from checkpoint_scores import validation_value

    validated = {"match_threshold": 0.02, "acc_mean": {"0.01": 40.0, "0.02": 42.5}}
    assert validation_value(validated) == 42.5
    assert validation_value(None) is None
    assert validation_value({"match_threshold": None, "acc_mean": {}}) is None


def test_reused_scores_take_the_steps_scored_from_the_same_weights_file(tmp_path):
    from checkpoint_scores import reused_scores

    card = {"base": {"path": "bases/omniglue.safetensors"}}
    (tmp_path / "card.json").write_text(json.dumps(card))
    split = {"tune": ["a", "b"], "val": ["c"]}
    earlier = {
        "run": str(tmp_path), "tune_objects": ["a", "b"], "val_objects": ["c"],
        "pairs_per_object": 16,
        "scores": {
            "base": {"weights": None, "threshold": 0.1, "mean_gain": {"points": 0.0}},
            "step 200": {"weights": "validated-00000200-bb.safetensors", "threshold": 0.2},
            "step 400": {"weights": "last-00000400-cc.safetensors", "threshold": 0.3},
        },
    }  # fmt: skip
    out = tmp_path / "scores.json"
    out.write_text(json.dumps(earlier))
    steps = {
        "base": None,
        "step 200": tmp_path / "checkpoints" / "validated-00000200-bb.safetensors",
        "step 400": tmp_path / "checkpoints" / "validated-00000400-dd.safetensors",
        "step 600": tmp_path / "checkpoints" / "validated-00000600-dd.safetensors",
    }
    got = reused_scores(str(out), card, split, 16, ["base"], steps)
    # step 400's weights file changed since (another run's), step 600 was never scored
    assert sorted(got) == ["base", "step 200"]
    assert "mean_gain" not in got["base"] and got["step 200"]["threshold"] == 0.2
    assert sorted(reused_scores(str(out), card, split, 16, ["base"])) == ["base"]
    with pytest.raises(SystemExit, match="pairs per object differ"):
        reused_scores(str(out), card, split, 8, ["base"], steps)
    # the first call of a step-by-step series reuses its own output, not written yet
    first = str(tmp_path / "first.json")
    assert reused_scores(first, card, split, 16, ["base"], steps, out=first) == {}
    with pytest.raises(SystemExit, match="no such file"):
        reused_scores(first, card, split, 16, ["base"], steps, out=str(out))


def test_model_origin_names_guidance_features_and_initialisation():
    """What a table row or listing says a model is (the offline bases have no DINOv2)."""
    from adapt.checkpoints import BASE_DIR, checkpoint_card, model_origin, model_title

    card = checkpoint_card(BASE_DIR / "omniglue")
    origin = model_origin(card, "omniglue", card["features"], card["guidance"])
    assert origin["guidance"] == "no DINOv2" and origin["features"] == "ALIKED-n16"
    assert origin["init"].startswith("pretrained from LightGlue-ALIKED (sh100 200 + ")
    assert model_title("OmniGlue", origin).startswith("OmniGlue (no DINOv2, ALIKED-n16, ")
    tuned = {
        "kind": "finetune",
        "base": {"kind": "checkpoint", "path": "checkpoints/base/omniglue/best.safetensors"},
    }
    feats = {"extractor": {"name": "superpoint"}}
    assert model_origin(tuned, "omniglue", feats, "dinov2_vitb14") == {
        "guidance": "DINOv2 dinov2_vitb14", "features": "SuperPoint",
        "init": "fine-tuned from omniglue"}  # fmt: skip
    bundled = model_origin(None, "lightglue", {"extractor": {"model": "aliked-n16"}}, "none")
    assert bundled["init"] == "LightGlue's bundled weights"
