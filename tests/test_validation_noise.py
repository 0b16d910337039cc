"""bench/validation_noise.py replays the fine-tunes' checkpoint choice: its tie rules, draws and
held-out scoring."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from validation_noise import parse_configs, pick, replay  # noqa: E402


def test_pick_ties_go_to_the_earlier_checkpoint_and_the_higher_threshold():
    scores = np.array(
        [
            [10.0, 30.0, 30.0],  # base: best 30 at thresholds 1 and 2 -> 2
            [30.0, 20.0, 10.0],  # a later checkpoint only ties the base: the base stays
        ]
    )
    assert pick(scores) == (0, 2)
    scores[1, 0] = 31.0
    assert pick(scores) == (1, 0)


def _layout(n_obj: int, per_group: int):
    """Pairs of n_obj objects x 2 subsets x per_group pairs: (groups, objects)."""
    objects = np.repeat(np.arange(n_obj), 2 * per_group)
    groups = np.repeat(np.arange(2 * n_obj), per_group)
    return groups, objects


def test_replay_scores_the_kept_model_on_the_objects_it_did_not_draw():
    groups, objects = _layout(3, 2)
    # candidate 1 is better on objects 0 and 1, worse on object 2
    h = np.zeros((2, 1, len(objects)))
    h[0, 0, objects == 2] = 1.0
    h[1, 0, objects < 2] = 1.0
    out = replay(h, groups, objects, [(1, 2)], draws=300, seed=0)["1x2"]
    # drawing object 2 keeps the base, which scores 0 on objects 0 and 1 (regret 100, gain 0);
    # drawing object 0 or 1 keeps candidate 1: held out are the other of {0, 1} (1.0) and 2
    # (0.0) -> 50, as the base would score (gain 0), and the best held-out score (regret 0)
    assert out["val_pairs"] == 4 and out["draws"] == 300
    share_base = out["kept"].get(0, 0.0)
    assert 0.2 < share_base < 0.45
    assert out["kept_score"] == pytest.approx(share_base * 0.0 + (1 - share_base) * 50.0)
    assert out["regret"] == pytest.approx(share_base * 100.0)
    assert out["gain_over_base"] == 0.0


def test_replay_keeps_the_better_candidate_more_often_with_a_larger_validation_set():
    rng = np.random.default_rng(0)
    groups, objects = _layout(20, 8)
    n = len(objects)
    better = (rng.random(n) < 0.55).astype(float)
    worse = (rng.random(n) < 0.45).astype(float)
    h = np.stack([worse[None], better[None]])
    out = replay(h, groups, objects, [(2, 1), (10, 8)], draws=400, seed=0)
    small, large = out["2x1"], out["10x8"]
    assert large["kept"].get(1, 0.0) > small["kept"].get(1, 0.0)
    assert large["regret"] < small["regret"]
    assert large["gain_over_base"] > small["gain_over_base"] and large["gain_over_base"] > 3.0


def test_replay_refuses_a_validation_set_without_held_out_objects():
    groups, objects = _layout(3, 2)
    with pytest.raises(ValueError, match="1..2"):
        replay(np.zeros((1, 1, len(objects))), groups, objects, [(3, 2)], 1, 0)


def test_parse_configs():
    assert parse_configs("4x8,12x4") == [(4, 8), (12, 4)]
