"""bench/sweep_halves.py splits a sweep's pairs by their per-object index and gives each
fine-tune's gain on both parts."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import json  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from sweep_halves import halves_table, main, pair_index  # noqa: E402

from adapt.core.protocol import ProtocolMismatch  # noqa: E402


def _rows(errors: dict[tuple[str, int], float | None], subset: str = "easy") -> list[dict]:
    return [
        {"subset": subset, "pair_id": f"{obj}/{i:04d}", "rot_err": err, "failed": err is None}
        for (obj, i), err in errors.items()
    ]


def _model(kind: str, n: int, errors) -> dict:
    return {"key": f"omniglue-n{n}", "matcher": "omniglue", "instances": n, "kind": kind,
            "pairs": _rows(errors)}  # fmt: skip


def test_gains_on_each_part_are_the_per_pair_outcomes():
    assert pair_index("easy:003_cracker_box/0021") == 21
    pairs = [(obj, i) for obj in ("a", "b") for i in range(4)]
    zero = dict.fromkeys(pairs, None)  # every pair fails zero-shot
    # fine-tuned: pairs 0-1 of both objects within 7 deg (hits @10 and @20), pairs 2-3 fail
    tuned = {p: (7.0 if p[1] < 2 else None) for p in pairs}
    results = {"models": [_model("zero-shot", 0, zero), _model("fine-tuned", 10, tuned)]}
    lines = halves_table(results, first=2)
    assert lines[0] == "| model | #train | subset | pairs 0-1 | pairs 2+ | all |"
    rows = {line.split(" | ")[2]: line.split(" | ")[3:] for line in lines[2:]}
    assert list(rows) == ["Hard", "Easy", "All"]
    assert rows["Hard"] == ["n/a", "n/a", "n/a |"]  # no Hard pairs
    # 2/3 of the thresholds hit on every early pair: +66.7 with no spread; nothing later
    first, later, both = rows["Easy"]
    assert first == "**+66.7 +- 0.0 (0.0)**"
    assert later == "+0.0 +- 0.0 (0.0)"
    assert both.startswith("**+33.3 +- ")


def _cells(lines: list[str]) -> dict[str, list[str]]:
    return {line.split(" | ")[2]: line.rstrip(" |").split(" | ")[3:] for line in lines[2:]}


def test_both_subsets_and_all_pairs_are_the_paired_gains_on_shared_pairs(tmp_path, capsys):
    pairs = [(obj, i) for obj in ("a", "b", "c") for i in range(4)]
    # Hard: zero-shot hits @20 only (13 deg) on pairs 1 and 3; the fine-tune hits all three
    # thresholds (2 deg) on pairs 0 and 1 of every object. Easy: nothing changes.
    zero = _rows({p: 13.0 if p[1] % 2 else None for p in pairs}, "hard") + _rows(
        dict.fromkeys(pairs, 2.0)
    )
    tuned = _rows({p: 2.0 if p[1] < 2 else None for p in pairs}, "hard") + _rows(
        dict.fromkeys(pairs, 2.0)
    )
    tuned.append({"subset": "easy", "pair_id": "d/0000", "rot_err": 2.0, "failed": False})
    models = [
        {"key": "omniglue-n0", "matcher": "omniglue", "instances": 0, "kind": "zero-shot",
         "pairs": zero},
        {"key": "omniglue-n10", "matcher": "omniglue", "instances": 10, "kind": "fine-tuned",
         "pairs": tuned},
    ]  # fmt: skip
    rows = _cells(halves_table({"models": models}, first=2))
    # per Hard pair (mean over @5/10/20): pair 0: 0 -> 1, pair 1: 1/3 -> 1, pairs 2: 0 -> 0,
    # pair 3: 1/3 -> 0; the extra fine-tune pair d/0000 has no zero-shot row and is not counted
    d_first = np.array([1.0, 2 / 3] * 3) * 100
    d_later = np.array([0.0, -1 / 3] * 3) * 100
    d_all = np.concatenate([d_first, d_later])

    def cell(d: np.ndarray) -> str:
        """The expected cell; every object is alike, so the object-clustered SE is 0."""
        se = d.std(ddof=1) / np.sqrt(len(d))
        text = f"{d.mean():+.1f} +- {se:.1f} (0.0)"
        return f"**{text}**" if d.mean() > 2 * se else text

    assert rows["Hard"] == [cell(d_first), cell(d_later), cell(d_all)]
    assert rows["Hard"][0].startswith("**") and not rows["Hard"][1].startswith("**")
    assert rows["Easy"] == ["+0.0 +- 0.0 (0.0)"] * 3
    # All: both subsets' 24 shared pairs
    assert rows["All"][2] == cell(np.concatenate([d_all, np.zeros(12)]))

    # rows scored under different protocols are refused, as by the report
    other = [{**models[0], "protocol": {"pose": "a"}}, {**models[1], "protocol": {"pose": "b"}}]
    with pytest.raises(ProtocolMismatch):
        halves_table({"models": other}, first=2)
    (tmp_path / "results.json").write_text(json.dumps({"models": other}))
    assert main_with(["sweep_halves.py", str(tmp_path), "--first", "2"]) == 2
    assert "sweep_halves:" in capsys.readouterr().err


def main_with(argv: list[str]) -> int:
    old = sys.argv
    sys.argv = argv
    try:
        return main()
    finally:
        sys.argv = old


def test_a_missing_sweep_or_an_empty_first_part_is_a_clear_error(tmp_path, capsys):
    assert main_with(["sweep_halves.py", str(tmp_path / "nowhere"), "--first", "2"]) == 2
    assert "sweep_halves:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main_with(["sweep_halves.py", str(tmp_path), "--first", "0"])
    assert e.value.code == 2 and "--first must be at least 1" in capsys.readouterr().err
