"""bench/sweep_halves.py splits a sweep's pairs by their per-object index and gives each
fine-tune's gain on both parts."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from sweep_halves import halves_table, pair_index  # noqa: E402


def _rows(errors: dict[tuple[str, int], float | None]) -> list[dict]:
    return [
        {"subset": "easy", "pair_id": f"{obj}/{i:04d}", "rot_err": err, "failed": err is None}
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
