"""bench/gains_by_zero_shot.py groups a fine-tune's per-pair changes by the zero-shot pose."""

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import pytest  # noqa: E402
from gains_by_zero_shot import gains_by_zero_shot, group_label, table_lines  # noqa: E402


def _pair(i, rot_err, n_correct, n_predicted, subset="easy"):
    return {"subset": subset, "pair_id": f"a/{i:04d}", "rot_err": rot_err,
            "n_correct": n_correct, "n_predicted": n_predicted}  # fmt: skip


def test_pairs_are_grouped_by_their_zero_shot_error():
    zero = [_pair(0, 2.0, 50, 100), _pair(1, 4.9, 30, 100), _pair(2, 12.0, 10, 40),
            _pair(3, None, 2, 20), _pair(4, 45.0, 4, 20), _pair(5, 3.0, 9, 9, "hard")]  # fmt: skip
    # the fine-tune loses pair 1's pose, solves pairs 2 and 3; pairs 4 and 5 (of another
    # subset there) have no fine-tuned row and are left out
    tuned = [_pair(0, 1.0, 60, 100), _pair(1, 6.0, 30, 100), _pair(2, 3.0, 30, 40),
             _pair(3, 4.0, 12, 20), _pair(5, 3.0, 9, 9)]  # fmt: skip
    rows = gains_by_zero_shot(zero, tuned)
    assert [r["group"] for r in rows] == [(0.0, 5.0), (5.0, 20.0), (20.0, math.inf)]
    first, middle, last = rows
    assert first["n"] == 2 and first["correct0"] == 40.0
    assert first["change"] == pytest.approx(5.0) and first["se"] == pytest.approx(5.0)
    assert (first["precision0"], first["precision1"]) == (40.0, 45.0)  # pooled over labelled
    assert (first["acc0"], first["acc1"]) == (100.0, 50.0)
    assert (middle["n"], middle["change"], middle["acc1"]) == (1, 20.0, 100.0)
    assert math.isnan(middle["se"])
    assert last["n"] == 1  # pair 3; pair 4 has no fine-tuned row
    assert (last["precision0"], last["precision1"], last["acc0"]) == (10.0, 60.0, 0.0)
    lines = table_lines({"omniglue-n30": rows})
    assert len(lines) == 2 + 3
    assert (
        "| omniglue-n30 | 5-20 deg | 1 | 10.0 | +20.0 ± n/a | 25.0 → 75.0 % | 0.0 → 100.0 |"
        in lines
    )
    assert group_label((20.0, math.inf)) == ">= 20 deg or none"


def test_a_group_without_pairs_is_left_out():
    rows = gains_by_zero_shot([_pair(0, 1.0, 5, 10)], [_pair(0, 1.0, 5, 10)])
    assert [r["group"] for r in rows] == [(0.0, 5.0)]
