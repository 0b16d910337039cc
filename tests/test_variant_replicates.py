"""bench/variant_replicates.py: a recipe change pooled over training seeds, pair by pair."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import json  # noqa: E402

import pytest  # noqa: E402
from variant_replicates import own_rows, pooled_change  # noqa: E402


def _rows(hits, subset="easy"):
    return [{"subset": subset, "pair_id": f"a/{i:04d}", "rot_err": 1.0 if h else 50.0}
            for i, h in enumerate(hits)]  # fmt: skip


def test_the_change_is_averaged_per_pair_over_the_seeds():
    seed0 = {"original": _rows([1, 0, 0, 1]), "variant": _rows([1, 1, 0, 1])}  # +25
    seed1 = {"original": _rows([1, 0, 1, 1]), "variant": _rows([1, 0, 0, 1])}  # -25
    c = pooled_change([seed0, seed1], 5.0)
    assert c["n"] == 4 and c["each"] == [pytest.approx(25.0), pytest.approx(-25.0)]
    assert c["mean"] == pytest.approx(0.0)
    # per-pair changes 0, +0.5, -0.5, 0: SE = std(ddof=1) / sqrt(4)
    assert c["se"] == pytest.approx(100 * (0.5 / 3) ** 0.5 / 2)
    assert pooled_change([seed0], 5.0, "hard")["n"] == 0  # no pair of that subset


def test_pairs_missing_from_one_model_are_left_out_everywhere():
    seed0 = {"original": _rows([1, 0, 0]), "variant": _rows([1, 1])}
    seed1 = {"original": _rows([0, 0, 1]), "variant": _rows([1, 0, 1])}
    c = pooled_change([seed0, seed1], 5.0)
    assert c["n"] == 2 and c["each"] == [pytest.approx(50.0), pytest.approx(50.0)]


def test_each_model_is_read_at_its_own_card_threshold(tmp_path):
    run, variant = tmp_path / "orig", tmp_path / "out" / "finetune"
    for folder, th in ((run, 0.05), (variant, 0.01)):
        folder.mkdir(parents=True)
        card = {"operating_point": {"match_threshold": th}}
        (folder / "card.json").write_text(json.dumps(card))
    out = tmp_path / "out"
    (out / "overrides.json").write_text(json.dumps({"run": str(run), "overrides": []}))
    scores = {"0.01": _rows([1]), "0.05": _rows([0])}
    for name in ("original", "variant"):
        (out / f"scores_{name}.json").write_text(json.dumps({"model": "x", "rows": scores}))
    rows = own_rows(out)
    assert rows["original"] == scores["0.05"] and rows["variant"] == scores["0.01"]
    (out / "scores_variant.json").write_text(json.dumps({"model": "x", "rows": {"0.2": []}}))
    with pytest.raises(SystemExit, match="threshold"):
        own_rows(out)


def test_a_folder_that_is_not_a_finished_comparison_is_named(tmp_path):
    with pytest.raises(SystemExit, match="scores_variant.json"):
        own_rows(tmp_path)
