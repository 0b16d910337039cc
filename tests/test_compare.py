"""`adapt compare`: paired gains between evaluation results, and its refusals."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from adapt.cli import main
from adapt.evaluation.metrics import clustered_difference, paired_difference
from adapt.jobs.evaluate import RESULTS_FORMAT as EVAL_FORMAT
from adapt.studies.compare import CompareError, compare_markdown, compare_runs, load_runs
from adapt.studies.sweep import RESULTS_FORMAT as SWEEP_FORMAT

CONFIG = {
    "render": {"background": {"kind": "black"}, "platform": "osmesa"},
    "eval": {"seed_offset": 2000, "pose": {"opencv_method": "USAC_MAGSAC"}},
    "labels": {"pos_th": 3.0},
}


def _pairs(errors: dict[str, list[float | None]], subset: str = "easy") -> list[dict]:
    """Rows for objects -> rotation errors (None = failure)."""
    rows = []
    for obj, errs in errors.items():
        for i, e in enumerate(errs):
            rows.append(
                {
                    "subset": subset,
                    "pair_id": f"{obj}/{i:04d}",
                    "mesh_id": obj,
                    "rot_err": e,
                    "failed": e is None,
                    "n_predicted": 10,
                    "n_correct": 5 if e is not None and e < 5 else 1,
                }
            )
    return rows


def _write_eval(folder, pairs, config=CONFIG):
    folder.mkdir(parents=True, exist_ok=True)
    results = {
        "format": EVAL_FORMAT,
        "estimator": "opencv USAC_MAGSAC",
        "config": config,
        "pairs": pairs,
    }
    (folder / "results.json").write_text(json.dumps(results))
    return folder


REF = {"a": [1.0, 30.0, 30.0], "b": [30.0, 30.0, 30.0], "c": [2.0, 8.0, 15.0]}
NEW = {"a": [1.0, 3.0, 30.0], "b": [4.0, 30.0, None], "c": [2.0, 8.0, 30.0]}


def _success(errors, th):
    return [float(e is not None and e < th) for errs in errors.values() for e in errs]


def test_gains_match_the_paired_difference(tmp_path):
    ref = _write_eval(tmp_path / "ref", _pairs(REF) + _pairs(REF, "hard"))
    new = _write_eval(tmp_path / "new", _pairs(NEW) + _pairs(NEW, "hard"))
    result = compare_runs(load_runs(f"zero={ref}") + load_runs(f"tuned={new}"))
    assert result["reference"] == "zero"
    rows = {(r["run"], r["subset"]): r for r in result["rows"]}
    assert set(rows) == {(n, s) for n in ("zero", "tuned") for s in ("easy", "hard", "all")}
    easy = rows["tuned", "easy"]
    for i, th in enumerate((5, 10, 20)):
        d = paired_difference(_success(REF, th), _success(NEW, th))
        assert easy["gain"][i] == pytest.approx(100 * d["mean"])
        assert easy["se"][i] == pytest.approx(100 * d["se"])
        assert easy["acc"][i] == pytest.approx(100 * np.mean(_success(NEW, th)))
    # @5 and @10: a/0001 and b/0000 become hits; @20: the same, but c/0002 is lost
    assert easy["gain"] == pytest.approx([200 / 9, 200 / 9, 100 / 9])
    assert easy["failures"] == 1 and rows["zero", "easy"]["failures"] == 0
    assert easy["objects_better"] == 2 and easy["objects_worse"] == 1 and easy["objects"] == 3
    assert rows["tuned", "all"]["n"] == 18
    assert rows["zero", "easy"].get("gain") is None
    text = compare_markdown(result)
    assert "| tuned | easy | 9 |" in text and "+22.2 (" in text and "Reference: **zero**" in text


def test_clustered_se_equals_the_pair_se_for_singleton_clusters():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 2, 40).astype(float), rng.integers(0, 2, 40).astype(float)
    c = clustered_difference(a, b, [str(i) for i in range(40)])
    p = paired_difference(a, b)
    assert c["mean"] == pytest.approx(p["mean"]) and c["se"] == pytest.approx(p["se"])


def test_clustered_se_counts_objects_not_pairs():
    # Two objects whose pairs all move together: 2 effective draws, not 20.
    a = np.zeros(20)
    b = np.r_[np.ones(10), np.zeros(10)]
    c = clustered_difference(a, b, ["x"] * 10 + ["y"] * 10)
    # cluster sums 10 and 0, mean 0.5: se^2 = 2 * ((10 - 5)^2 + (0 - 5)^2) / 400
    assert c["se"] == pytest.approx(math.sqrt(2 * 50 / 400))
    assert c["se"] > paired_difference(a, b)["se"]
    assert (c["better"], c["worse"], c["clusters"]) == (1, 0, 2)


def test_other_test_sets_are_refused(tmp_path):
    ref = _write_eval(tmp_path / "ref", _pairs(REF))
    noise = {**CONFIG, "render": {"background": {"kind": "noise"}}}
    other = _write_eval(tmp_path / "other", _pairs(NEW), config=noise)
    with pytest.raises(CompareError, match=r"render\.background\.kind: 'black' vs 'noise'"):
        compare_runs(load_runs(str(ref)) + load_runs(str(other)))
    # The render platform does not change the pairs: not a difference.
    egl = {**CONFIG, "render": {"background": {"kind": "black"}, "platform": "egl"}}
    same = _write_eval(tmp_path / "egl", _pairs(NEW), config=egl)
    compare_runs(load_runs(str(ref)) + load_runs(str(same)))


def test_other_pair_sets_need_common(tmp_path):
    """--common compares the shared pairs of runs whose pair sets differ, also when one run
    was evaluated on more pairs per object (a protocol field that only sizes the set)."""

    def sized(n: int) -> dict:
        return {**CONFIG, "eval": {**CONFIG["eval"], "pairs_per_object": n}}

    ref = _write_eval(tmp_path / "ref", _pairs(REF), sized(3))
    fewer = _write_eval(tmp_path / "fewer", _pairs({k: v[:2] for k, v in NEW.items()}), sized(2))
    runs = load_runs(str(ref)) + load_runs(str(fewer))
    with pytest.raises(CompareError, match="different protocols .*pairs_per_object"):
        compare_runs(runs)
    rows = compare_runs(runs, common=True)["rows"]
    assert all(r["n"] == 6 for r in rows if r["subset"] == "easy")
    same_size = _write_eval(tmp_path / "same", _pairs({k: v[:2] for k, v in NEW.items()}), sized(3))
    with pytest.raises(CompareError, match="6 test pairs .* 9, 6 shared; .*--common"):
        compare_runs(load_runs(str(ref)) + load_runs(str(same_size)))


def test_sweep_folders_give_one_run_per_model(tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    models = [
        {"key": "lightglue-n0", "pairs": _pairs(REF)},
        {"key": "lightglue-n10", "pairs": _pairs(NEW)},
    ]
    results = {"format": SWEEP_FORMAT, "estimator": "opencv USAC_MAGSAC", "config": CONFIG}
    (sweep / "results.json").write_text(json.dumps({**results, "models": models}))
    runs = load_runs(str(sweep))
    assert [r.name for r in runs] == ["lightglue-n0", "lightglue-n10"]
    assert [r.name for r in load_runs(f"s={sweep}")] == ["s:lightglue-n0", "s:lightglue-n10"]
    result = compare_runs(runs, ref="lightglue-n10")
    assert result["reference"] == "lightglue-n10"
    with pytest.raises(CompareError, match="--ref 'nope' is none of the runs"):
        compare_runs(runs, ref="nope")
    with pytest.raises(CompareError, match="named twice"):
        compare_runs(runs + runs)


def test_cli_writes_the_table_and_fails_clearly(tmp_path, capsys):
    ref = _write_eval(tmp_path / "ref", _pairs(REF))
    new = _write_eval(tmp_path / "new", _pairs(NEW))
    out = tmp_path / "cmp" / "table.md"
    assert main(["compare", f"zero={ref}", f"tuned={new}", "--out", str(out)]) == 0
    assert "| tuned | easy | 9 |" in out.read_text()
    assert main(["compare", str(ref), str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "no results.json" in err and "adapt eval --out" in err
    assert main(["compare", str(ref)]) == 2
    assert "at least two runs" in capsys.readouterr().err


def test_max_error_accuracy_beside_the_rotation_accuracy(tmp_path):
    # Rotation errors of REF; the translation direction of every pair of object "a" is 25 deg
    # off, so "a"'s max(R,t) error is 25 deg: a hit for rot acc, a miss for max(R,t) acc < 20.
    rows = _pairs(REF)
    for r in rows:
        r["max_err"] = max(r["rot_err"], 25.0) if r["mesh_id"] == "a" else r["rot_err"]
    ref = _write_eval(tmp_path / "ref", rows)
    new = _write_eval(tmp_path / "new", _pairs(NEW))
    result = compare_runs(load_runs(f"zero={ref}") + load_runs(f"tuned={new}"))
    zero = next(r for r in result["rows"] if (r["run"], r["subset"]) == ("zero", "easy"))
    # rot < 5 / 10 / 20: a/0, c/0 / a/0, c/0, c/1 / + c/2 of 9; max(R,t): a/0 no longer hits
    assert zero["acc"] == pytest.approx([200 / 9, 300 / 9, 400 / 9])
    assert zero["acc_max"] == pytest.approx([100 / 9, 200 / 9, 300 / 9])
    text = compare_markdown(result)
    assert "| rot acc@5/10/20 | max(R,t) acc@5/10/20 | rot gain @5/10/20 (SE) |" in text
    assert "| zero | easy | 9 | 22.2 / 33.3 / 44.4 | 11.1 / 22.2 / 33.3 | reference |" in text


def test_compressed_results_read_as_named(tmp_path):
    """A sweep's results.json kept as results.json.gz (docs/) is read by folder, by either name,
    and gives the same runs; a corrupt one is named."""
    import gzip

    from synth.dataset import read_json

    sweep = tmp_path / "sweep"
    sweep.mkdir()
    models = [
        {"key": "lightglue-n0", "pairs": _pairs(REF)},
        {"key": "lightglue-n10", "pairs": _pairs(NEW)},
    ]
    results = {
        "format": SWEEP_FORMAT,
        "estimator": "opencv USAC_MAGSAC",
        "config": CONFIG,
        "models": models,
    }
    with gzip.open(sweep / "results.json.gz", "wt") as f:
        json.dump(results, f)
    assert read_json(sweep / "results.json") == read_json(sweep / "results.json.gz") == results
    for given in (sweep, sweep / "results.json", sweep / "results.json.gz"):
        assert [r.name for r in load_runs(str(given))] == ["lightglue-n0", "lightglue-n10"]
    (sweep / "results.json.gz").write_bytes(b"not gzip")
    with pytest.raises(CompareError, match="results.json.gz: not JSON"):
        load_runs(str(sweep))
    with pytest.raises(FileNotFoundError, match="nor"):
        read_json(tmp_path / "absent.json")


def test_configs_of_sweeps_made_before_a_key_compare_as_legacy():
    """A config without a key of LEGACY_VALUES equals one holding its legacy value (a sweep made
    before data.val_photos existed merges with a newer one); another value stays."""
    from adapt.jobs.recipe import drop_legacy_values

    old = {"data": {"seed": 0}, "eval": {}}
    new = {"data": {"seed": 0, "val_photos": None}, "eval": {"val_threshold": "model"}}
    assert drop_legacy_values(old) == drop_legacy_values(new) == {"data": {"seed": 0}, "eval": {}}
    other = drop_legacy_values({"data": {"seed": 0, "val_photos": "photos/"}})
    assert other == {"data": {"seed": 0, "val_photos": "photos/"}}
