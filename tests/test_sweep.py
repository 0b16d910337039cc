"""`adapt sweep` / `adapt report` end to end on procedural meshes, with tiny settings."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from adapt.cli import main
from adapt.evaluation.evaluate import THRESHOLDS
from adapt.evaluation.metrics import clustered_difference, paired_difference
from adapt.jobs.evaluate import build_eval_config, dump_json, restore_pairs, summarise
from adapt.studies.sweep import SweepError, split_objects
from synth.config import ConfigError

TINY = [
    "data.val_instances=1", "data.pairs.easy=1", "data.pairs.hard=1",
    "data.val_pairs.easy=1", "data.val_pairs.hard=0",
    "render.camera.width=192", "render.camera.height=144", "render.min_correspondences=300",
    "features.extractor.max_keypoints=96",
    "train.steps=2", "train.batch_size=2", "train.val_every=2", "train.num_workers=0",
    "sweep.instances=[0,1]", "sweep.test_fraction=0.5", "sweep.baselines=[sift+mnn]",
    "sweep.viz_pairs=1",
]  # fmt: skip

REPORT_FILES = ("table.md", "categories.md", "results.csv", "results.json", "gains.png")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def sweep_args(meshes: Path, out: Path, cache: Path) -> list[str]:
    # sweep.matchers pinned: the test must not depend on which bases are shipped
    return ["sweep", "--meshes", str(meshes), "--out", str(out), "--quiet",
            "--pairs-per-object", "1", *TINY, f"data.cache_dir={cache}",
            f"features.cache_dir={cache / 'features'}",
            "sweep.matchers=[lightglue]"]  # fmt: skip


@pytest.fixture(scope="module")
def swept(demo_meshes, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    meshes = tmp / "meshes"
    shutil.copytree(demo_meshes, meshes)
    out = tmp / "report"
    assert main(sweep_args(meshes, out, tmp / "cache")) == 0
    return meshes, out, tmp / "cache"


def _markdown_table(text: str, header_start: str) -> list[list[str]]:
    """Cells of the Markdown table whose header row starts with ``header_start`` (header
    first, separator row dropped)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return [rows[0], *rows[2:]]


#: A table.md accuracy cell: "ACC" or "ACC (GAIN +- SE; REL%)" (SE "-" below 2 pairs).
CELL = re.compile(
    r"^(-?\d+\.\d)(?: \(([+-]\d+\.\d) \+- (\d+\.\d|-), pair (\d+\.\d|-); ([+-]\d+%|n/a)\))?$"
)


def _success(rows: list[dict], th: float, error: str = "rot_err") -> dict[str, float]:
    """1/0 per (subset, pair id): ``error`` (deg, failures inf) below ``th`` deg."""
    return {(p["subset"], p["pair_id"]): float(p[error] < th) for p in restore_pairs(rows)}


def test_report_is_well_formed(swept):
    _, out, _ = swept
    for name in REPORT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    pictures = sorted(out.glob("matches_*.png"))
    assert [p.name for p in pictures] == [
        "matches_lightglue_easy_0.png",
        "matches_lightglue_hard_0.png",
    ]
    table = (out / "table.md").read_text()
    # every row says what its model is: guidance, local features, where its weights come from
    name = "LightGlue (no DINOv2, ALIKED-n16, LightGlue's bundled weights)"
    rows = [line for line in table.splitlines() if line.startswith(f"| {name} |")]
    assert len(rows) == 4  # zero-shot and tuned, in the rotation and the max-error table
    assert rows[0].startswith(f"| {name} | 0 |") and rows[1].count("+-") == 6
    assert "| SIFT+MNN (reference) | - |" in table
    assert "**OmniGlue (paper)**" in table and "**SuperGlue (paper)**" in table
    assert "| **OmniGlue (paper)** | 10 | 13.9 (+62%) |" in table  # Table 4 of the paper
    assert "TODO" not in table and "Protocol differences" in table and "points" in table
    assert "view 1 = view 0 turned about a random axis" in table  # render.camera.view1
    for aspect in ("data", "features", "guidance", "keypoints", "steps"):
        assert f"| {aspect} |" in table, aspect
    cats = (out / "categories.md").read_text()
    assert "| Category | Model |" in cats and name in cats


def test_report_shows_what_each_fine_tune_kept(swept):
    """The Fine-tunes table lists every validated step's score and threshold, the kept one in
    bold, as the run's metrics.jsonl and card have them."""
    from adapt.training.metrics_log import validation_history

    _, out, _ = swept
    results = json.loads((out / "results.json").read_text())
    (ft,) = [m["finetune"] for m in results["models"] if m["finetune"]]
    history = validation_history(out / ft["folder"])
    assert [v["step"] for v in ft["validation"]] == [v["step"] for v in history]
    assert history[0]["step"] == 0 and history[-1]["step"] == ft["steps"]
    (row,) = _markdown_table((out / "table.md").read_text(), "| model | folder |")[1:]
    cells = row[-1].split(" · ")
    assert len(cells) == len(history)
    kept = ft["best"]["step"]
    for v, cell in zip(history, cells):
        text = f"{v['step']}: {v['acc_mean']:.1f} ({v['threshold']:g})"
        assert cell == (f"**{text}**" if v["step"] == kept else text)


def test_report_cells_are_the_per_pair_outcomes(swept):
    """Every accuracy, gain and SE of table.md, recomputed from the per-pair rows."""
    _, out, _ = swept
    res = json.loads((out / "results.json").read_text())
    table = (out / "table.md").read_text()
    models = res["models"]
    zero = next(m for m in models if m["kind"] == "zero-shot")
    tuned = next(m for m in models if m["kind"] == "fine-tuned")
    checked_gains = 0
    for metric, error in (("rot", "rot_err"), ("max(R,t)", "max_err")):
        head, *body = _markdown_table(table, f"| Model | #train inst. | Hard {metric} acc@5 |")
        assert head[2:] == [f"{s} {metric} acc@{t}" for s in ("Hard", "Easy") for t in THRESHOLDS]
        for m, cells in zip(models, body):
            assert cells[1] == ("-" if m["instances"] is None else str(m["instances"]))
            for cell, (subset, th) in zip(cells[2:], [(s, t) for s in ("hard", "easy")
                                                        for t in THRESHOLDS]):  # fmt: skip
                mine = _success([p for p in m["pairs"] if p["subset"] == subset], th, error)
                acc, gain, se_obj, se, rel = CELL.match(cell).groups()
                assert float(acc) == pytest.approx(100 * np.mean(list(mine.values())), abs=0.05)
                if metric == "max(R,t)" or m is not tuned:
                    assert gain is None, cell  # gains are of the rotation accuracy only
                    continue
                ref = _success([p for p in zero["pairs"] if p["subset"] == subset], th)
                keys = sorted(ref)
                assert sorted(mine) == keys  # the same test pairs
                acc0 = 100 * np.mean([ref[k] for k in keys])
                assert float(gain) == pytest.approx(float(acc) - acc0, abs=0.1)
                d = paired_difference([ref[k] for k in keys], [mine[k] for k in keys])
                assert se == f"{100 * d['se']:.1f}"
                c = clustered_difference([ref[k] for k in keys], [mine[k] for k in keys],
                                         [k[1].rsplit("/", 1)[0] for k in keys])  # fmt: skip
                assert se_obj == (f"{100 * c['se']:.1f}" if np.isfinite(c["se"]) else "-")
                assert rel == ("n/a" if acc0 == 0 else f"{100 * (float(acc) - acc0) / acc0:+.0f}%")
                checked_gains += 1
    assert checked_gains == 6
    # results.json's summaries and results.csv hold the same numbers as the rows
    with open(out / "results.csv") as f:
        csv_rows = {(r["model"], r["subset"], r["category"]): r for r in csv.DictReader(f)}
    for m in models:
        assert m["summary"] == json.loads(dump_json(summarise(restore_pairs(m["pairs"]))))
        for subset in ("hard", "easy", "all"):
            rows = [p for p in m["pairs"] if subset in ("all", p["subset"])]
            csv_row = csv_rows[m["key"], subset, "all"]
            for key, error in (("acc", "rot_err"), ("acc_max", "max_err")):
                for th in THRESHOLDS:
                    acc = 100 * np.mean(list(_success(rows, th, error).values()))
                    assert float(csv_row[f"{key}@{th}"]) == pytest.approx(acc, rel=1e-5)


def test_results_hold_every_number(swept):
    _, out, _ = swept
    res = json.loads((out / "results.json").read_text())
    assert [m["key"] for m in res["models"]] == ["sift-mnn", "lightglue-n0", "lightglue-n1"]
    pair_sets = [sorted((p["subset"], p["pair_id"]) for p in m["pairs"]) for m in res["models"]]
    assert pair_sets[0] == pair_sets[1] == pair_sets[2] and len(pair_sets[0]) == 4
    gains = [g for g in res["gains"] if g["model"] == "lightglue-n1"]
    assert {(g["subset"], g["threshold"]) for g in gains} == {
        (s, t) for s in ("hard", "easy", "all") for t in (5, 10, 20)
    }
    assert all("se" in g and g["n"] == (4 if g["subset"] == "all" else 2) for g in gains)
    assert res["resolution"]["pairs"] == {"hard": 2, "easy": 2, "all": 4}
    assert res["resolution"]["resolvable_points"]["all"] == pytest.approx(50.0)
    # The split: disjoint test / validation / training objects, shared by every model.
    split = res["split"]
    assert len(split["test"]) == 2 and len(split["val"]) == 1 and len(split["train"]["1"]) == 1
    assert not set(split["test"]) & (set(split["val"]) | set(split["train_pool"]))
    ft = res["models"][2]["finetune"]
    assert ft["train_ids"] == split["train"]["1"] and ft["val_ids"] == split["val"]
    assert ft["steps"] == 2
    card = json.loads((out / ft["folder"] / "card.json").read_text())
    assert not set(card["instances"]["train"]) & set(split["test"])
    assert res["estimator"] and res["background"]["kind"] == "black"
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    n1 = [r for r in rows if r["model"] == "lightglue-n1" and r["category"] == "all"]
    assert {r["subset"] for r in n1} == {"all", "hard", "easy"}
    assert all(r["gain@10"] != "" and r["gain_se@10"] != "" for r in n1)
    assert any(r["category"] not in ("all",) for r in rows)


def test_report_rebuilds_from_results_json_alone(swept, tmp_path, capsys):
    _, out, _ = swept
    alone = tmp_path / "alone"
    alone.mkdir()
    # as written before the max-error accuracy existed: summaries without acc_max@T
    old = json.loads((out / "results.json").read_text())
    for m in old["models"]:
        groups = [m["summary"]["all"], *m["summary"]["subsets"].values()]
        groups += [c for cats in m["summary"]["categories"].values() for c in cats.values()]
        for summ in groups:
            for th in THRESHOLDS:
                del summ[f"acc_max@{th}"]
    (alone / "results.json").write_text(json.dumps(old))
    assert main(["report", str(alone)]) == 0
    for name in ("table.md", "categories.md", "results.csv"):
        assert (alone / name).read_text() == (out / name).read_text(), name
    assert (alone / "gains.png").stat().st_size > 0
    capsys.readouterr()
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "adapt sweep" in capsys.readouterr().err


def test_rerun_resumes_from_the_caches(swept, capsys):
    meshes, out, cache = swept
    before = json.loads((out / "results.json").read_text())
    table = (out / "table.md").read_text()
    (out / "evals" / "lightglue-n1.json").unlink()  # as if interrupted before that evaluation
    capsys.readouterr()
    assert main(sweep_args(meshes, out, cache)) == 0
    printed = capsys.readouterr().out
    assert "reusing finished fine-tune" in printed and "fine-tuning into" not in printed
    assert "reusing evaluation" in printed and "lightglue-n0.json" in printed
    after = json.loads((out / "results.json").read_text())
    assert [m["pairs"] for m in after["models"]] == [m["pairs"] for m in before["models"]]
    assert (out / "table.md").read_text() == table


def test_split_is_nested_and_deterministic():
    conf = build_eval_config(None, ["sweep.test_fraction=0.25", "data.val_instances=2"])
    ids = [f"obj{i:02d}" for i in range(20)]
    a, b = split_objects(ids, conf), split_objects(list(reversed(ids)), conf)
    assert a == b
    assert len(a.test) == 5 and len(a.val) == 2 and len(a.train_pool) == 13
    assert set(a.train_ids(3)) < set(a.train_ids(10)) and not set(a.train_pool) & set(a.test)
    explicit = build_eval_config(None, ["sweep.test_ids=[obj00,obj01]", "data.val_instances=0"])
    s = split_objects(ids, explicit)
    assert s.test == ["obj00", "obj01"] and len(s.train_pool) == 18
    with pytest.raises(SweepError, match="not found"):
        split_objects(ids, build_eval_config(None, ["sweep.test_ids=[nope]"]))
    # an unknown validation id fails here, naming the key, not later as a KeyError
    with pytest.raises(SweepError, match="data.val_ids not found .*: nope; .* e.g. obj00"):
        split_objects(ids, build_eval_config(None, ["data.val_ids=[obj03,nope]"]))
    assert split_objects(ids, build_eval_config(None, ["data.val_ids=[obj03]"])).val == ["obj03"]


def test_split_records_disjoint_tuning_objects():
    conf = build_eval_config(None, ["sweep.test_fraction=0.25", "data.val_instances=2"])
    ids = [f"obj{i:02d}" for i in range(20)]
    s = split_objects(ids, conf, max_instances=10)
    assert len(s.tune) == 3 and len(s.train_pool) == 10
    roles = [s.test, s.val, s.tune, s.train_pool]
    assert sum(len(r) for r in roles) == 20 and len(set().union(*map(set, roles))) == 20
    assert s.to_json([0, 10])["tune"] == s.tune
    fixed = build_eval_config(None, ["sweep.test_fraction=0.25", "data.val_instances=2",
                                     "sweep.tune_instances=2"])  # fmt: skip
    assert len(split_objects(ids, fixed, max_instances=10).tune) == 2
    with pytest.raises(SweepError, match="tune_instances=4.*at most 3"):
        too_many = build_eval_config(None, ["sweep.test_fraction=0.25", "data.val_instances=2",
                                            "sweep.tune_instances=4"])  # fmt: skip
        split_objects(ids, too_many, max_instances=10)
    # the fine-tunes never see a tuning object
    from adapt.studies.sweep import finetune_conf

    ft = finetune_conf(conf, "lightglue", 10, s)
    assert set(s.tune) <= set(ft["data"]["exclude_ids"])
    assert not set(s.tune) & set(ft["data"]["train_ids"] + ft["data"]["val_ids"])


def test_train_category_tests_on_every_other_category():
    """The paper's split: train on sneakers, test on all other categories."""
    ids = [f"obj{i:02d}" for i in range(12)]
    cats = {i: ("Shoe" if k < 6 else ["Toy", "Bag", "Mug"][k % 3]) for k, i in enumerate(ids)}
    conf = build_eval_config(None, ["sweep.train_category=Shoe", "data.val_instances=1"])
    s = split_objects(ids, conf, cats, max_instances=3)
    assert sorted(s.test) == [i for i in ids if cats[i] != "Shoe"]
    assert {cats[i] for i in s.val + s.tune + s.train_pool} == {"Shoe"}
    assert len(s.val) == 1 and len(s.train_pool) == 3 and len(s.tune) == 2
    with pytest.raises(SweepError, match="no loadable object of that category"):
        split_objects(ids, build_eval_config(None, ["sweep.train_category=Hat"]), cats)


def test_too_many_instances_fail_before_work(swept, tmp_path, capsys):
    meshes, _, cache = swept
    args = sweep_args(meshes, tmp_path / "r", cache) + ["sweep.instances=[0,5]"]
    assert main(args) == 2
    assert "training pool has only" in capsys.readouterr().err


@pytest.mark.parametrize("same", [True, False])
def test_bases_run_on_the_recipes_keypoints(same):
    from adapt.studies.sweep import finetune_conf
    from adapt.training.checkpoint_folder import checkpoint_card, default_base

    # a keypoint count that no shipped base was pretrained with
    conf = build_eval_config(
        "quick",
        [f"sweep.same_keypoints={str(same).lower()}", "features.extractor.max_keypoints=384"],
    )
    split = split_objects([f"obj{i:02d}" for i in range(20)], conf)
    ft = finetune_conf(conf, "superglue", 3, split)
    card = checkpoint_card(default_base("superglue"))
    ours, base = ft["features"]["extractor"], card["features"]["extractor"]
    assert base["max_keypoints"] != conf["features"]["extractor"]["max_keypoints"]
    expected = conf["features"]["extractor"]["max_keypoints"] if same else base["max_keypoints"]
    assert ours == {**base, "max_keypoints": expected}
    assert ft["matcher"]["name"] == "superglue" and ft["data"]["train_ids"] == split.train_ids(3)


def test_resolution_from_the_measured_paired_se(swept):
    import copy
    import math

    from adapt.studies.report import resolution, table_markdown

    _, out, _ = swept
    results = json.loads((out / "results.json").read_text())
    zero, tuned = (m for m in results["models"] if m["matcher"] == "lightglue")
    rows = copy.deepcopy(results)
    z, t = (m for m in rows["models"] if m["matcher"] == "lightglue")
    hard = [i for i, p in enumerate(t["pairs"]) if p["subset"] == "hard"]
    for i, (before, after) in zip(hard, [(90.0, 0.0), (0.0, 0.0)]):  # one discordant pair of 2
        z["pairs"][i]["rot_err"], t["pairs"][i]["rot_err"] = before, after
    z["pairs"][hard[1]]["rot_err"] = 0.0
    measured = resolution(rows)["measured"]["hard"]
    # differences (1, 0) at every threshold: SE = std([1, 0], ddof=1) / sqrt(2) = 0.5 -> 50 pts
    assert measured["median_se"] == pytest.approx(50.0)
    assert measured["pairs_needed_2"] == math.ceil(2 * (2 * 50.0 / 2.0) ** 2)
    assert "2 points need 5000 pairs" in table_markdown(rows)
    assert zero["kind"] == "zero-shot" and tuned["kind"] == "fine-tuned"


def test_more_test_pairs_evaluate_only_the_new_ones(swept, tmp_path, capsys):
    meshes, out, cache = swept
    before = json.loads((out / "results.json").read_text())
    grown = tmp_path / "grown"
    shutil.copytree(out, grown)
    more = ["--pairs-per-object", "2"]
    capsys.readouterr()
    assert main(sweep_args(meshes, grown, cache) + more) == 0
    reused = re.findall(r"reusing (\d+) of (\d+) pairs", capsys.readouterr().out)
    after = json.loads((grown / "results.json").read_text())
    n = after["test_pairs"]["n"]
    assert n > before["test_pairs"]["n"]
    assert len(reused) == len(after["models"])
    assert all(0 < int(k) < n and int(total) == n for k, total in reused)
    for old, new in zip(before["models"], after["models"], strict=True):
        rows = {(r["subset"], r["pair_id"]): r for r in new["pairs"]}
        for r in old["pairs"]:  # a pair's outcome does not depend on the others
            assert rows[(r["subset"], r["pair_id"])] == r
    # and the grown evaluation is the one a sweep from scratch computes, file for file
    scratch = tmp_path / "scratch"
    shutil.copytree(grown, scratch)
    shutil.rmtree(scratch / "evals")
    assert main(sweep_args(meshes, scratch, cache) + more) == 0
    for f in sorted((grown / "evals").iterdir()):
        assert f.read_text() == (scratch / "evals" / f.name).read_text(), f.name
    assert (scratch / "table.md").read_text() == (grown / "table.md").read_text()
    # other test pairs under the same keys (another render seed): nothing is reused
    capsys.readouterr()
    assert main(sweep_args(meshes, scratch, cache) + ["eval.seed_offset=777"] + more) == 0
    assert "reusing evaluation" not in (printed := capsys.readouterr().out)
    assert " pairs of " not in printed


def test_prepare_caches_everything_the_sweep_reads(demo_meshes, tmp_path, capsys):
    meshes = tmp_path / "meshes"
    shutil.copytree(demo_meshes, meshes)
    out, cache = tmp_path / "report", tmp_path / "cache"
    args = sweep_args(meshes, out, cache)
    assert main(args + ["--prepare"]) == 0
    assert "prepared" in capsys.readouterr().out
    assert not (out / "results.json").exists() and not (out / "runs").exists()

    def cache_files() -> dict[str, int]:
        return {str(p.relative_to(cache)): p.stat().st_mtime_ns
                for p in cache.rglob("*") if p.is_file()}  # fmt: skip

    prepared = cache_files()
    assert any("features" in k for k in prepared) and any("renders" in k for k in prepared)
    assert main(args) == 0
    # the sweep read the cache only: no render, no feature computed or rewritten
    assert cache_files() == prepared
    assert (out / "results.json").is_file()


def _fake_rows(successes: list[bool], subset: str = "easy") -> list[dict]:
    # rot_err 1 deg succeeds at every threshold, 90 deg fails at every threshold
    return [
        {"subset": subset, "pair_id": f"obj{i % 4}/{i:04d}", "mesh_id": f"obj{i % 4}",
         "category": f"obj{i % 4}", "rot_err": 1.0 if ok else 90.0, "trans_err": 1.0,
         "max_err": 1.0 if ok else 90.0, "failed": False, "near_identity": False,
         "angle_deg": 30.0, "n_matches": 10, "n_inliers": 10, "n_correct": 5, "n_gt": 5,
         "n_predicted": 10}
        for i, ok in enumerate(successes)
    ]  # fmt: skip


def test_report_says_which_matcher_adapts_more(swept, tmp_path):
    from adapt.studies.report import (
        _paper_relative,
        adaptation_contrast,
        adaptation_verdict,
        mean_gains,
        table_markdown,
    )

    _, out, _ = swept
    results = json.loads((out / "results.json").read_text())
    template = next(m for m in results["models"] if m["key"] == "lightglue-n0")
    n = 40
    outcomes = {  # OG: 10 -> 30 of 40 pairs; SG: 10 -> 12; zero-shot rows alike
        ("omniglue", 0): [i < 10 for i in range(n)],
        ("omniglue", 1): [i < 30 for i in range(n)],
        ("superglue", 0): [i < 10 for i in range(n)],
        ("superglue", 1): [i < 12 for i in range(n)],
    }
    models = []
    for (matcher, k), ok in outcomes.items():
        rows = _fake_rows(ok)
        models.append({**template, "key": f"{matcher}-n{k}", "matcher": matcher, "instances": k,
                       "kind": "zero-shot" if k == 0 else "fine-tuned", "pairs": rows,
                       "summary": summarise(restore_pairs(rows)),
                       "protocol": template.get("protocol")})  # fmt: skip
    results["models"] = models
    gains = {(g["model"], g["subset"]): g for g in mean_gains(results)}
    assert gains[("omniglue-n1", "easy")]["gain"] == pytest.approx(50.0)
    assert gains[("superglue-n1", "easy")]["gain"] == pytest.approx(5.0)
    assert gains[("superglue-n1", "easy")]["below_zero_shot"] == []
    (c,) = [c for c in adaptation_contrast(results) if c["subset"] == "easy"]
    # per pair: OG gains on pairs 10..29, SG on 10..11: difference on pairs 12..29 = 18/40
    assert c["difference"] == pytest.approx(45.0)
    d = np.array([1.0 if 12 <= i < 30 else 0.0 for i in range(n)])
    assert c["difference_se"] == pytest.approx(100 * d.std(ddof=1) / np.sqrt(n))
    assert c["resolved"] and c["relative_at_5"]["omniglue"] == pytest.approx(200.0)
    assert c["paper_relative_at_5"]["omniglue"] is None  # the paper has no 1-instance row
    assert _paper_relative("omniglue", 30, "easy", 5) == pytest.approx(100 * (45.8 - 38.4) / 38.4)
    verdict = adaptation_verdict(adaptation_contrast(results))
    assert "Easy: OmniGlue gains more" in verdict
    assert "Does OmniGlue adapt more readily" in table_markdown(results)

    # a fine-tune that loses 5 of 40 pairs is flagged below its zero-shot row
    results["models"][3]["pairs"] = _fake_rows([i < 5 for i in range(n)])
    g = {(g["model"], g["subset"]): g for g in mean_gains(results)}[("superglue-n1", "easy")]
    assert g["gain"] == pytest.approx(-12.5) and g["below_zero_shot"] == [5, 10, 20]


def test_report_shows_the_matches_behind_the_poses(swept):
    """The Matches table, recomputed from the per-pair rows; a made-up fine-tune that adds 2
    correct matches on every other pair changes them by +1 +- the paired SE."""
    from adapt.studies.report import match_changes, table_markdown

    _, out, _ = swept
    results = json.loads((out / "results.json").read_text())
    models = {m["key"]: m for m in results["models"]}
    body = _markdown_table((out / "table.md").read_text(), "| model | subset | precision |")[1:]
    assert {(r[0], r[1]) for r in body} == {(k, s) for k in models for s in ("Hard", "Easy")}
    for key, subset, precision, recall, correct, change in body:
        m = models[key]
        rows = [p for p in m["pairs"] if p["subset"] == subset.lower()]
        n_corr = sum(p["n_correct"] for p in rows)
        assert float(precision) == pytest.approx(
            100 * n_corr / sum(p["n_predicted"] for p in rows), abs=0.05)  # fmt: skip
        assert float(recall) == pytest.approx(100 * n_corr / sum(p["n_gt"] for p in rows), abs=0.05)
        assert float(correct) == pytest.approx(n_corr / len(rows), abs=0.05)
        if m["kind"] != "fine-tuned":
            assert change == "-"
            continue
        zero = {p["pair_id"]: p["n_correct"] for p in models["lightglue-n0"]["pairs"]
                if p["subset"] == subset.lower()}  # fmt: skip
        d = paired_difference([zero[p["pair_id"]] for p in rows], [p["n_correct"] for p in rows])
        assert change == f"{d['mean']:+.1f} +- {d['se']:.1f}"

    template = models["lightglue-n0"]
    n = 40
    fake = []
    for k, correct in ((0, [5] * n), (1, [5 + 2 * (i % 2) for i in range(n)])):
        rows = [{**r, "n_correct": c, "n_gt": 10} for r, c in zip(_fake_rows([True] * n), correct)]
        fake.append({**template, "key": f"omniglue-n{k}", "matcher": "omniglue", "instances": k,
                     "kind": "zero-shot" if k == 0 else "fine-tuned", "pairs": rows,
                     "summary": summarise(restore_pairs(rows))})  # fmt: skip
    # as adapt/jobs/evaluate_photos.py writes pairs without depth
    unlabelled = [{**r, "n_predicted": 0, "n_correct": 0, "n_gt": 0} for r in fake[1]["pairs"]]
    fake.append({**fake[1], "key": "photos", "pairs": unlabelled})
    results["models"] = fake
    by = {(c["model"], c["subset"]): c for c in match_changes(results)}
    assert not any(model == "photos" for model, _ in by)  # no labels, no match numbers
    c = by[("omniglue-n1", "easy")]
    assert c["change"] == pytest.approx(1.0) and c["correct"] == pytest.approx(6.0)
    assert c["se"] == pytest.approx(np.std([2.0 * (i % 2) for i in range(n)], ddof=1) / np.sqrt(n))
    assert c["precision"] == pytest.approx(60.0) and by[("omniglue-n0", "easy")]["change"] is None
    assert f"| omniglue-n1 | Easy | 60.0 | 60.0 | 6.0 | +1.0 +- {c['se']:.1f} |" in (
        table_markdown({**results, "models": fake[:2]})
    )


def test_runs_from_before_a_recipe_key_keep_their_identity():
    from adapt.studies.sweep import finetune_conf, recipe_identity

    conf = build_eval_config("quick", ["eval.val_threshold=model"])
    split = split_objects([f"obj{i:02d}" for i in range(20)], conf)
    ft = finetune_conf(conf, "lightglue", 3, split)
    old = json.loads(json.dumps(ft))
    del old["eval"]["val_threshold"]  # a card written before the key existed
    assert recipe_identity(ft) == recipe_identity(old)
    ft["eval"]["val_threshold"] = "grid"
    assert recipe_identity(ft) != recipe_identity(old)


def test_runs_from_before_data_focus_keep_their_folder_and_a_focus_is_another_fine_tune():
    from adapt.studies.sweep import finetune_conf, recipe_identity

    conf = build_eval_config("quick", [])
    split = split_objects([f"obj{i:02d}" for i in range(20)], conf)
    ft = finetune_conf(conf, "lightglue", 3, split)
    old = json.loads(json.dumps(ft))
    del old["data"]["focus"]
    assert recipe_identity(ft) == recipe_identity(old)
    focused = finetune_conf(
        build_eval_config("quick", ["data.focus.factor=3"]), "lightglue", 3, split
    )
    assert recipe_identity(focused) != recipe_identity(old)


def test_the_threshold_rule_is_part_of_a_fine_tune():
    """eval.threshold_se picks each validated checkpoint's score, so the kept ``best``: a run
    at another value is another fine-tune; a card from before the key (one SE) is the run of
    eval.threshold_se=1."""
    from adapt.studies.sweep import finetune_conf, recipe_identity

    conf = build_eval_config("quick", [])
    assert conf["eval"]["threshold_se"] == 2
    split = split_objects([f"obj{i:02d}" for i in range(20)], conf)
    ft = finetune_conf(conf, "lightglue", 3, split)
    assert ft["eval"]["threshold_se"] == 2
    old = json.loads(json.dumps(ft))
    del old["eval"]["threshold_se"]
    assert recipe_identity(ft) != recipe_identity(old)
    one = finetune_conf(build_eval_config("quick", ["eval.threshold_se=1"]), "lightglue", 3, split)
    assert recipe_identity(one) == recipe_identity(old)
    with pytest.raises(ConfigError, match="threshold_se"):
        build_eval_config("quick", ["eval.threshold_se=-1"])


def test_the_exclusion_guard_does_not_split_one_fine_tune_in_two(tmp_path):
    """A sweep of sweep.instances=[0,10] leaves more tuning objects than one up to 30, so the
    fine-tune's exclude_ids differ; with the same training objects it is the same fine-tune,
    and a folder named under the old (guard-dependent) hash is found by its card."""
    from adapt.studies.sweep import finetune_conf, recipe_identity

    conf = build_eval_config("quick", ["sweep.test_fraction=0.25", "data.val_instances=2"])
    ids = [f"obj{i:02d}" for i in range(20)]
    small, large = split_objects(ids, conf, max_instances=3), split_objects(ids, conf, 10)
    a, b = finetune_conf(conf, "lightglue", 3, small), finetune_conf(conf, "lightglue", 3, large)
    assert a["data"]["exclude_ids"] != b["data"]["exclude_ids"]
    assert recipe_identity(a) == recipe_identity(b)
    b["data"]["train_ids"] = b["data"]["train_ids"][::-1]
    assert recipe_identity(a) != recipe_identity(b)

    from adapt.studies.sweep import SweepPlan

    plan = SweepPlan(conf, [0, 3], ["lightglue"], [], small, {}, {("lightglue", 3): a})
    legacy = tmp_path / "runs" / "lightglue-n3-0123abcd"
    legacy.mkdir(parents=True)
    (legacy / "card.json").write_text(dump_json({"recipe": a}))
    assert plan.run_folder(tmp_path, "lightglue", 3) == legacy
    other = json.loads(dump_json(a))
    other["train"]["steps"] = 1
    (legacy / "card.json").write_text(dump_json({"recipe": other}))
    assert plan.run_folder(tmp_path, "lightglue", 3) != legacy


def _started_fine_tune(tmp_path, matcher):
    """The quick recipe's 3-instance fine-tune of ``matcher`` and a folder that holds a
    started run of it (a checkpoint pointer, no card yet)."""
    from adapt.studies.sweep import finetune_conf

    conf = build_eval_config("quick", [])
    split = split_objects([f"obj{i:02d}" for i in range(20)], conf)
    ft = finetune_conf(conf, matcher, 3, split)
    folder = tmp_path / "runs" / f"{matcher}-n3-abc"
    folder.mkdir(parents=True)
    (folder / "checkpoint.json").write_text("{}")
    return ft, folder


def test_a_fine_tune_of_a_replaced_base_is_not_reused(tmp_path):
    """The recipe names its base by matcher; a folder trained from other base weights (a
    shipped base replaced since) must not count as this fine-tune."""
    from adapt.studies.sweep import base_sha256, run_state
    from adapt.training.checkpoint_folder import BASE_DIR

    if not (BASE_DIR / "superglue" / "best.safetensors").is_file():
        pytest.skip("no shipped superglue base")
    ft, folder = _started_fine_tune(tmp_path, "superglue")
    card = {"recipe": ft, "steps": 0, "base": {"sha256": base_sha256("superglue")}}
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "partial"
    card["base"]["sha256"] = "0" * 64
    (folder / "card.json").write_text(dump_json(card))
    with pytest.raises(SweepError, match="from another superglue base"):
        run_state(folder, ft)
    # a run started from a candidate base is checked against that base, not the shipped one
    candidate = tmp_path / "candidate"
    candidate.mkdir()
    (candidate / "best.safetensors").write_bytes(b"other weights")
    card["base"]["sha256"] = base_sha256("superglue", candidate)
    (folder / "card.json").write_text(dump_json(card))
    assert card["base"]["sha256"] != base_sha256("superglue")
    assert run_state(folder, ft, candidate) == "partial"
    with pytest.raises(SweepError, match="from another superglue base"):
        run_state(folder, ft)


def test_a_threshold_chosen_by_another_rule_or_on_other_pairs_is_re_chosen(tmp_path):
    """The operating point is not part of a fine-tune's identity (data.threshold_pairs may
    change without retraining), so a card whose threshold was chosen on other pairs or by
    another rule is resumed, which re-chooses it."""
    from adapt.evaluation.operating_point import RULE, rule_text
    from adapt.studies.sweep import recipe_identity, run_state

    ft, folder = _started_fine_tune(tmp_path, "lightglue")
    (folder / "best.safetensors").write_bytes(b"")
    card = {"recipe": ft, "steps": ft["train"]["steps"], "pairs": {"train": 8, "val": 4},
            "operating_point": {"match_threshold": 0.1, "rule": RULE}}  # fmt: skip
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "finished"  # a card without pairs_per_object: val_pairs
    more = json.loads(dump_json(ft))
    more["data"]["threshold_pairs"] = {"easy": 32, "hard": 32}
    assert recipe_identity(more) == recipe_identity(ft)
    assert run_state(folder, more) == "partial"
    card["operating_point"]["pairs_per_object"] = {"easy": 32, "hard": 32}
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, more) == "finished"
    card["operating_point"]["rule"] = "an older rule"
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, more) == "partial"
    card["operating_point"]["rule"] = rule_text(1)  # the rule of another eval.threshold_se
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, more) == "partial"


def test_a_best_picked_by_another_rule_is_picked_again_without_training(tmp_path):
    """With every validated step's weights kept, the rule that picks best (train.best_tolerance
    and the metric) is not part of a fine-tune: a run picked by another one is resumed, which
    picks again among the kept weights (Trainer._reselect_best). Without kept weights another
    rule is another fine-tune."""
    from adapt.evaluation.operating_point import RULE
    from adapt.studies.sweep import recipe_identity, run_state

    ft, folder = _started_fine_tune(tmp_path, "lightglue")
    assert ft["train"]["keep_validated"] is True
    (folder / "best.safetensors").write_bytes(b"")
    card = {"recipe": ft, "steps": ft["train"]["steps"], "pairs": {"train": 8, "val": 4},
            "operating_point": {"match_threshold": 0.1, "rule": RULE},
            "trainer_conf": dict(ft["train"])}  # fmt: skip
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "finished"
    other = json.loads(dump_json(ft))
    other["train"]["best_tolerance"] = 5.0
    assert recipe_identity(other) == recipe_identity(ft)
    assert run_state(folder, other) == "partial"
    card["trainer_conf"]["best_tolerance"] = 5.0  # what the resume leaves behind
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, other) == "finished"
    card["pairs"]["val"] = 0  # no validation: picked by training loss, whatever the recipe says
    card["trainer_conf"]["best_metric"] = "loss"
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, other) == "finished"
    for conf in (ft, other):
        conf["train"]["keep_validated"] = False
    assert recipe_identity(other) != recipe_identity(ft)


def test_a_trained_fine_tune_without_its_threshold_is_resumed(tmp_path):
    """A run stopped after its last step but before it chose its match threshold on
    validation must not be scored at the recipe's threshold: it is resumed, which only
    chooses the threshold."""
    from adapt.evaluation.operating_point import RULE
    from adapt.studies.sweep import run_state

    ft, folder = _started_fine_tune(tmp_path, "lightglue")
    (folder / "best.safetensors").write_bytes(b"")
    card = {"recipe": ft, "steps": ft["train"]["steps"], "pairs": {"train": 8, "val": 4}}
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "partial"
    card["operating_point"] = {"match_threshold": 0.1, "rule": RULE}
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "finished"
    card.pop("operating_point")
    card["pairs"]["val"] = 0  # nothing to choose it on: trained is finished
    (folder / "card.json").write_text(dump_json(card))
    assert run_state(folder, ft) == "finished"


def test_evaluations_by_another_pose_backend_version_are_scored_again(swept, tmp_path, capsys):
    """The cache keys name the pose backend by its config ("opencv"); the version that ran is
    in the file, and rows of another one (an OpenCV upgrade) are not reported under the new."""
    meshes, out, cache = swept
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    path = moved / "evals" / "lightglue-n1.json"
    cached = json.loads(path.read_text())
    current = cached["estimator"]
    cached["estimator"] = "opencv-0.0.1 USAC_MAGSAC"
    cached["pairs"][0]["rot_err"] = 123.0  # shows whether the old rows were kept
    path.write_text(json.dumps(cached))
    capsys.readouterr()
    assert main(sweep_args(meshes, moved, cache)) == 0
    printed = capsys.readouterr().out
    assert f"was scored with opencv-0.0.1 USAC_MAGSAC, now {current}" in printed
    # the caches of the running version stay valid
    assert printed.count("reusing evaluation") == 2 and "lightglue-n0.json" in printed
    assert path.read_text() == (out / "evals" / "lightglue-n1.json").read_text()


def test_sweeps_run_apart_merge_into_the_same_report(swept, tmp_path, capsys):
    _, out, _ = swept
    full = json.loads((out / "results.json").read_text())
    assert [m["key"] for m in full["models"]] == ["sift-mnn", "lightglue-n0", "lightglue-n1"]
    # as if run as two sweeps: zero-shot only (sweep.instances=[0]), then the fine-tune; the
    # zero-shot sweep's split is the one split_objects gives it: with no fine-tune its default
    # tuning objects are the whole pool
    only_zero = json.loads(json.dumps(full))
    only_zero["models"] = full["models"][:2]
    only_zero["instances"] = only_zero["config"]["sweep"]["instances"] = [0]
    roles = ("test", "val", "tune", "train_pool")
    ids = sorted(i for role in roles for i in full["split"][role])
    assert split_objects(ids, full["config"], max_instances=1).to_json([0, 1]) == full["split"]
    only_zero["split"] = split_objects(ids, only_zero["config"], max_instances=0).to_json([0])
    assert only_zero["split"]["tune"] != full["split"]["tune"]
    assert only_zero["split"]["train"] == {"0": []}
    finetuned = json.loads(json.dumps(full))
    finetuned["models"] = full["models"][1:]
    for name, res in (("a", only_zero), ("b", finetuned)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(res))
    for name in full["viz"]["files"]:
        shutil.copy2(out / name, tmp_path / "b" / name)
    merged_dir = tmp_path / "merged"
    assert main(["report", str(merged_dir), "--merge", str(tmp_path / "a"),
                 str(tmp_path / "b")]) == 0  # fmt: skip
    merged = json.loads((merged_dir / "results.json").read_text())
    assert [m["key"] for m in merged["models"]] == [m["key"] for m in full["models"]]
    assert merged["gains"] == full["gains"] and merged["split"] == full["split"]
    assert (merged_dir / "table.md").read_text() == (out / "table.md").read_text()
    for name in full["viz"]["files"]:  # pictures come along from the sweep folders
        assert (merged_dir / name).is_file(), name
    # a picture that no folder holds is left out of the report, and said
    lost = sorted(full["viz"]["files"])[0]
    (tmp_path / "b" / lost).unlink()
    capsys.readouterr()
    assert main(["report", str(tmp_path / "merged2"), "--merge", str(tmp_path / "a"),
                 str(tmp_path / "b")]) == 0  # fmt: skip
    assert lost in capsys.readouterr().out
    merged = json.loads((tmp_path / "merged2" / "results.json").read_text())
    assert merged["viz"]["missing"] == [lost] and lost not in merged["viz"]["files"]
    table = (tmp_path / "merged2" / "table.md").read_text()
    assert f"[{lost}]" not in table and f"Not here: {lost}" in table
    assert sorted(full["viz"]["files"])[-1] in table

    # a model evaluated twice with other outcomes, or another recipe, is refused
    from adapt.studies.report import merge_results

    other = json.loads(json.dumps(finetuned))
    other["models"][0]["pairs"][0]["rot_err"] += 1.0
    with pytest.raises(ValueError, match="lightglue-n0 has other per-pair outcomes"):
        merge_results([only_zero, other])
    other = json.loads(json.dumps(finetuned))
    other["config"]["train"]["steps"] += 1
    with pytest.raises(ValueError, match="config .* differs"):
        merge_results([only_zero, other])
    # a sweep from before a recipe key (here data.focus) merges with one at its legacy value,
    # not with one that uses the key
    before_key = json.loads(json.dumps(only_zero))
    del before_key["config"]["data"]["focus"]
    assert len(merge_results([before_key, finetuned])["models"]) == 3
    other = json.loads(json.dumps(finetuned))
    other["config"]["data"]["focus"]["factor"] = 3
    with pytest.raises(ValueError, match="config .* differs"):
        merge_results([before_key, other])
    # settings that change no number may differ; data.threshold_pairs moves operating points
    other = json.loads(json.dumps(finetuned))
    other["config"]["data"]["cache_dir"] = other["config"]["features"]["cache_dir"] = "/else"
    other["config"]["eval"]["device"], other["config"]["train"]["num_workers"] = "cuda", 7
    assert merge_results([only_zero, other])["split"] == full["split"]
    other["config"]["data"]["threshold_pairs"] = {"easy": 5}
    with pytest.raises(ValueError, match="config .* differs"):
        merge_results([only_zero, other])
    # other test or validation objects, or training sets that do not nest, are refused
    other = json.loads(json.dumps(finetuned))
    other["split"]["val"] = []
    with pytest.raises(ValueError, match="split \\(test or validation objects\\) differs"):
        merge_results([only_zero, other])
    other = json.loads(json.dumps(finetuned))
    other["models"] = []
    other["instances"] = other["config"]["sweep"]["instances"] = [2]
    other["split"]["train"] = {"2": ["someone/else", *full["split"]["train"]["1"]]}
    with pytest.raises(ValueError, match="not nested .* 1-instance set is not the start"):
        merge_results([finetuned, other])
    capsys.readouterr()
    assert main(["report", str(tmp_path / "bad"), "--merge", str(tmp_path / "missing")]) == 2
    assert "adapt sweep" in capsys.readouterr().err


def _copy_base(matcher: str, dest: Path, **card_changes) -> Path:
    """A copy of the shipped ``matcher`` base, its card changed by ``card_changes``."""
    from adapt.training.checkpoint_folder import BASE_DIR

    if not (BASE_DIR / matcher / "best.safetensors").is_file():
        pytest.skip(f"no shipped {matcher} base")
    shutil.copytree(BASE_DIR / matcher, dest)
    card = json.loads((dest / "card.json").read_text())
    card.update(card_changes)
    (dest / "card.json").write_text(json.dumps(card))
    return dest


def test_sweep_bases_start_each_matcher_from_the_given_checkpoint(demo_meshes, tmp_path):
    """sweep.bases names a matcher's base: its fine-tunes start there and are named by its
    sha256 (the shipped bases' names stay as they were), another matcher than the recipe's
    takes its features from that base's card, and a bad entry fails before any rendering."""
    from adapt.studies.sweep import plan_sweep

    common = ["sweep.test_fraction=0.5", "data.val_instances=1", "sweep.instances=[0,1]",
              "sweep.matchers=[omniglue,superglue]", "matcher.name=omniglue"]  # fmt: skip
    shipped = plan_sweep(demo_meshes, build_eval_config(None, common))
    og = _copy_base("omniglue", tmp_path / "og")
    sg_card = json.loads((_copy_base("superglue", tmp_path / "probe") / "card.json").read_text())
    sg_card["features"]["extractor"]["max_keypoints"] = 333
    sg = _copy_base("superglue", tmp_path / "sg", features=sg_card["features"])
    given = plan_sweep(demo_meshes, build_eval_config(
        None, common + [f"sweep.bases={{omniglue: {og}, superglue: {sg}}}",
                        "sweep.same_keypoints=false"]))  # fmt: skip
    assert shipped.base("omniglue") is None and given.base("omniglue") == og
    assert "base_sha256" not in shipped.run_identity("omniglue", 1)
    from adapt.core.weights import sha256_file

    assert given.run_identity("omniglue", 1)["base_sha256"] == sha256_file(og / "best.safetensors")
    assert given.run_folder(tmp_path, "omniglue", 1) != shipped.run_folder(tmp_path, "omniglue", 1)
    assert given.ft_confs[("superglue", 1)]["features"]["extractor"]["max_keypoints"] == 333

    def refused(override: str, match: str) -> None:
        with pytest.raises(SweepError, match=match):
            plan_sweep(demo_meshes, build_eval_config(None, common + [override]))

    refused(f"sweep.bases={{lightglue: {og}}}", "not among the swept matchers")
    refused(f"sweep.bases={{superglue: {og}}}", "is a omniglue checkpoint; pass a superglue")
    disk = _copy_base("omniglue", tmp_path / "og-disk",
                      features={"extractor": {"name": "disk", "model": "depth"}})  # fmt: skip
    refused(f"sweep.bases={{omniglue: {disk}}}", "trained on disk .* sweep.bases.omniglue=DIR")
    # the shipped ALIKED bases under a SuperPoint recipe: told to give one, for every matcher
    refused("features.extractor.name=superpoint", "the shipped one; set sweep.bases.omniglue")
    og_sp = _copy_base("omniglue", tmp_path / "og-sp",
                       features={"extractor": {"name": "superpoint"}})  # fmt: skip
    with pytest.raises(SweepError, match="the shipped one; set sweep.bases.superglue"):
        plan_sweep(
            demo_meshes,
            build_eval_config(
                None,
                common
                + ["features.extractor.name=superpoint", f"sweep.bases={{omniglue: {og_sp}}}"],
            ),
        )
    with pytest.raises(SweepError, match="LightGlue's bundled weights are for aliked / disk"):
        plan_sweep(
            demo_meshes,
            build_eval_config(
                None, common + ["features.extractor.name=superpoint", "sweep.matchers=[lightglue]"]
            ),
        )


@pytest.mark.slow
def test_a_sweep_runs_from_the_given_base(demo_meshes, tmp_path):
    """The zero-shot row is the given base and the fine-tune starts from it (its card's sha)."""
    og = _copy_base("omniglue", tmp_path / "og")
    args = sweep_args(demo_meshes, tmp_path / "out", tmp_path / "cache")
    args = [a for a in args if not a.startswith("sweep.matchers")] + [
        "sweep.matchers=[omniglue]",
        "matcher.name=omniglue",
        f"sweep.bases={{omniglue: {og}}}",
    ]
    assert main(args) == 0
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    zero, tuned = res["models"][-2:]
    assert zero["key"] == "omniglue-n0" and str(og) in json.dumps(zero["model"])
    card = json.loads((tmp_path / "out" / tuned["finetune"]["folder"] / "card.json").read_text())
    from adapt.core.weights import sha256_file

    assert card["base"]["sha256"] == sha256_file(og / "best.safetensors")


def test_sweep_scores_every_row_on_photos_too(swept, tmp_path, capsys):
    """`adapt sweep --photos DIR`: each row is also scored on posed photos (here the COLMAP
    models of renders), with a table of its own, ± the object-clustered SE; a rerun reuses the
    photo evaluations, and a bad --photos fails before any work."""
    meshes, out, cache = swept
    photos = tmp_path / "shots"
    assert main(["render", "--meshes", str(meshes), "--out", str(photos), "--colmap",
                 "--pairs-per-mesh", "2", "--baseline", "easy", "--quiet",
                 "render.camera.width=192", "render.camera.height=144",
                 "render.min_correspondences=300"]) == 0  # fmt: skip
    folder = tmp_path / "with_photos"
    shutil.copytree(out, folder)
    args = sweep_args(meshes, folder, cache) + ["--photos", str(photos / "colmap"),
                                                "photos.pairs_per_object=2"]  # fmt: skip
    capsys.readouterr()
    assert main(args) == 0
    res = json.loads((folder / "results.json").read_text())
    before = json.loads((out / "results.json").read_text())
    assert res["photos"]["objects"] and res["photos"]["n"] > 0
    for m, old in zip(res["models"], before["models"], strict=True):
        assert m["pairs"] == old["pairs"]  # the rendered rows are untouched
        rows = m["photos"]["pairs"]
        assert len(rows) == res["photos"]["n"] and all(r["n_gt"] == 0 for r in rows)
        assert m["photos"]["protocol"]["test_set"]["photos"] == res["photos"]["models_sha256"]
    table = (folder / "table.md").read_text()
    assert "## On posed photos" in table and "object-clustered SE" in table
    section = table.split("## On posed photos", 1)[1]
    head, *rows = _markdown_table(section, "| Model")
    assert head[-1] == "mean gain Easy" and len(rows) == len(res["models"])
    tuned = next(r for r in rows if r[1] == "1")
    assert "+-" in tuned[-1]  # the fine-tune's mean gain over its zero-shot row
    capsys.readouterr()
    assert main(args) == 0
    assert capsys.readouterr().out.count("reusing photo evaluation") == len(res["models"])
    bad = sweep_args(meshes, tmp_path / "bad", cache) + ["--photos", str(tmp_path / "none")]
    assert main(bad) == 2 and "--photos" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
