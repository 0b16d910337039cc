"""bench/finetune_variant.py: a fine-tune's recipe with overrides, and the paired comparison of
the two models on the same pairs."""

import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import copy  # noqa: E402
import json  # noqa: E402

import pytest  # noqa: E402
from finetune_variant import (  # noqa: E402
    by_original_lines,
    comparison_lines,
    match_summary,
    scored_rows,
    sweep_finetune_conf,
    variant_conf,
)

from adapt.jobs.evaluate import build_eval_config  # noqa: E402
from adapt.jobs.recipe import build_config  # noqa: E402
from synth.config import ConfigError  # noqa: E402


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_the_variant_changes_only_the_overrides():
    card = {"recipe": build_config("quick", ["data.train_ids=[a, b]"], matcher="omniglue")}
    before = copy.deepcopy(card)
    conf = variant_conf(card, ["matcher.loss.nll_balancing=0.25", "train.lr=1e-4"])
    old, new = _flat(card["recipe"]), _flat(conf)
    changed = {k for k in old | new if old.get(k, "absent") != new.get(k, "absent")}
    assert changed == {"matcher.loss.nll_balancing", "train.lr"}
    assert new["matcher.loss.nll_balancing"] == 0.25
    assert new["train.lr"] == pytest.approx(1e-4)  # a number, as the recipe checks make it
    assert card == before  # the original's card is not modified
    with pytest.raises(ConfigError):
        variant_conf(card, ["train.stepz=10"])  # a typo fails before training


def _row(subset, i, rot_err, n_predicted, n_correct, obj="a"):
    # two more matches than labelled ones: matches at unlabelled keypoints count in no precision
    return {"mesh_id": obj, "pair_id": f"{obj}/{i:04d}", "subset": subset, "rot_err": rot_err,
            "n_matches": n_predicted + 2, "n_predicted": n_predicted,
            "n_correct": n_correct}  # fmt: skip


def test_match_summary_pools_precision_and_pairs_the_correct_counts():
    ref = [_row("easy", 0, 3.0, 10, 5), _row("easy", 1, 3.0, 30, 15), _row("easy", 2, 3.0, 8, 8)]
    # pair 2 is missing from the variant: it is left out of both sides
    new = [_row("easy", 0, 3.0, 10, 9), _row("easy", 1, 3.0, 10, 9)]
    m = match_summary(ref, new)
    assert m["precision_ref"] == pytest.approx(100 * 20 / 40)  # pooled, not mean of ratios
    assert m["precision"] == pytest.approx(90.0)
    assert (m["correct_ref"], m["correct"]) == (10.0, 9.0)
    assert m["correct_change"] == pytest.approx(-1.0)  # +4 and -6
    assert m["correct_se"] == pytest.approx(5.0)  # std([4, -6], ddof=1) / sqrt(2)


def test_comparison_gives_each_subset_and_all_pairs():
    # Easy: the variant turns a 7-deg pose into 2 deg (gains @5 only); Hard: it loses a 4-deg pose
    ref = [_row("easy", 0, 7.0, 10, 5), _row("easy", 1, 2.0, 10, 5), _row("hard", 0, 4.0, 10, 5)]
    new = [_row("easy", 0, 2.0, 10, 5), _row("easy", 1, 2.0, 10, 5), _row("hard", 0, None, 0, 0)]
    lines = comparison_lines(ref, new, ("original", "variant"))
    assert len(lines) == 2 + 3
    cells = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in lines[2:]}
    assert list(cells) == ["easy", "hard", "all"]
    n, acc_ref, acc, change, precision, correct = cells["easy"]
    assert (n, acc_ref, acc) == ("2", "50.0 / 100.0 / 100.0", "100.0 / 100.0 / 100.0")
    assert change.startswith("+50.0 ± 50.0 / +0.0 ± 0.0 / +0.0 ± 0.0")
    assert precision == "50.0 → 50.0 %"
    assert correct.startswith("5.0 → 5.0 (+0.0 ± 0.0)")
    n, acc_ref, acc, change, precision, _ = cells["hard"]
    assert (n, acc_ref, acc) == ("1", "100.0 / 100.0 / 100.0", "0.0 / 0.0 / 0.0")
    assert precision == "50.0 → nan %"  # no matches: no precision, not 0 %
    assert cells["all"][0] == "3"


def test_scores_are_cached_per_model_and_grid(tmp_path):
    calls = []

    class Scorer:
        def grid(self, spec, sets, grid, name):
            calls.append(tuple(grid))
            return {t: SimpleNamespace(pairs=[{**_row("easy", 0, t, 1, 1), "extra": 1}])
                    for t in grid}  # fmt: skip

    path, folder = tmp_path / "scores.json", tmp_path / "run"
    rows = scored_rows(Scorer(), [], folder, [0.01, 0.2], path)
    assert set(rows) == {"0.01", "0.2"} and "extra" not in rows["0.2"][0]
    assert scored_rows(Scorer(), [], folder, [0.2], path) == {
        "0.01": rows["0.01"],
        "0.2": rows["0.2"],
    }
    assert len(calls) == 1  # the cached thresholds are reused
    scored_rows(Scorer(), [], folder, [0.05], path)  # a threshold not scored: scored again
    scored_rows(Scorer(), [], tmp_path / "other", [0.2], path)  # another model: scored again
    assert calls == [(0.01, 0.2), (0.05,), (0.2,)]
    old = {"model": str(folder), "rows": {"0.2": [{"rot_err": 1.0, "n_correct": 1}]}}
    path.write_text(json.dumps(old))  # a cache without a field this script needs
    assert "n_predicted" in scored_rows(Scorer(), [], folder, [0.2], path)["0.2"][0]
    assert len(calls) == 4


def test_a_sweep_fine_tune_is_rebuilt_from_its_results_json(demo_meshes):
    """--original: the config the sweep gave a fine-tune, from results.json alone; a split that
    does not come out the same here, a bad spec or a fine-tune the sweep lacks stop it."""
    from adapt.studies.sweep import plan_sweep

    conf = build_eval_config(
        "quick", ["sweep.instances=[0,1]", "data.val_instances=1", "sweep.matchers=[lightglue]"]
    )
    plan = plan_sweep(demo_meshes, conf)
    results = json.loads(json.dumps({"config": plan.conf, "split": plan.split.to_json([0, 1])}))
    again = sweep_finetune_conf(str(demo_meshes), results, "lightglue:1")
    assert json.dumps(again, sort_keys=True) == json.dumps(
        plan.ft_confs[("lightglue", 1)], sort_keys=True
    )
    for spec in ("lightglue", "lightglue:0", "lightglue:2"):
        with pytest.raises(SystemExit):
            sweep_finetune_conf(str(demo_meshes), results, spec)
    results["split"]["test"] = results["split"]["test"][::-1] + ["another"]
    with pytest.raises(SystemExit, match="split"):
        sweep_finetune_conf(str(demo_meshes), results, "lightglue:1")


def test_pairs_are_grouped_by_the_original_pose_per_subset():
    # Easy: one pair the original solves (the variant loses it), one it gets wrong by 30 deg
    ref = [_row("easy", 0, 2.0, 10, 8), _row("easy", 1, 30.0, 10, 2), _row("hard", 0, None, 4, 0)]
    new = [_row("easy", 0, 9.0, 10, 6), _row("easy", 1, 3.0, 10, 7), _row("hard", 0, 50.0, 4, 1)]
    lines = by_original_lines(ref, new)
    rows = [line.split(" | ") for line in lines[2:]]
    assert [(r[0].lstrip("| "), r[1], r[2]) for r in rows] == [
        ("variant, easy", "< 5 deg", "1"),
        ("variant, easy", ">= 20 deg or none", "1"),
        ("variant, hard", ">= 20 deg or none", "1"),
    ]
    assert rows[0][4].startswith("-2.0") and rows[0][6].startswith("100.0 → 0.0")
    assert rows[1][4].startswith("+5.0") and rows[1][6].startswith("0.0 → 100.0")
    assert "original rot err" in lines[0]


def test_a_variant_needs_overrides_or_a_checkpoint_folder_as_base(tmp_path, monkeypatch, capsys):
    from finetune_variant import main

    results = tmp_path / "results.json"
    results.write_text(json.dumps({"split": {"tune": ["a"], "test": ["b"]}}))
    args = ["finetune_variant.py", "--meshes", str(tmp_path), "--run", str(tmp_path),
            "--split", str(results), "--out", str(tmp_path / "out")]  # fmt: skip
    monkeypatch.setattr(sys, "argv", args)
    with pytest.raises(SystemExit):
        main()
    assert "overrides (key=value), a --base, or both" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", [*args, "--base", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit, match="not a checkpoint folder"):
        main()


def test_a_variant_starts_where_its_original_did(tmp_path):
    """Without --base the variant starts from its original's base: a given one (a sweep's
    sweep.bases) is kept, the shipped bases and LightGlue's bundled weights are None."""
    from finetune_variant import run_base_of

    from adapt.training.checkpoint_folder import BASE_DIR

    given = tmp_path / "og" / "best.safetensors"
    assert run_base_of({"base": {"kind": "checkpoint", "path": str(given)}}) == given
    shipped = BASE_DIR / "omniglue" / "best.safetensors"
    assert run_base_of({"base": {"kind": "checkpoint", "path": str(shipped)}}) is None
    assert run_base_of({"base": {"kind": "pretrained", "path": "/x/aliked_lightglue.pth"}}) is None
    assert run_base_of({}) is None
