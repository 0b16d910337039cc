"""bench/validation_noise.py replays the fine-tunes' checkpoint choice: its tie rules and draws."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from validation_noise import hits, pick, replay  # noqa: E402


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


def test_hits_counts_failures_as_misses():
    rows = [{"rot_err": 3.0}, {"rot_err": 12.0}, {"rot_err": None}]
    np.testing.assert_allclose(hits(rows), [1.0, 1 / 3, 0.0])


def test_replay_on_all_pairs_is_one_draw_of_the_plain_choice():
    rng = np.random.default_rng(1)
    val = rng.random((3, 2, 12))  # 3 candidates, 2 thresholds, 12 pairs
    groups = np.repeat(np.arange(3), 4)  # 3 groups of 4 pairs
    tune = np.array([[10.0, 11.0], [20.0, 5.0], [12.0, 13.0]])
    out = replay(val, groups, tune, [2, 4], draws=50, seed=0)
    full = out["by_size"]["4"]
    c, t = pick(val.mean(axis=2))
    assert full["draws"] == 1 and full["val_pairs"] == 12
    assert full["tune_mean"] == tune[c, t]
    assert out["oracle"] == 20.0 and full["regret_mean"] == 20.0 - tune[c, t]
    half = out["by_size"]["2"]
    assert half["draws"] == 50 and half["val_pairs"] == 6
    assert abs(sum(half["kept"].values()) - 1.0) < 1e-9


def test_replay_finds_the_better_candidate_more_often_with_more_pairs():
    rng = np.random.default_rng(0)
    n = 40
    groups = np.repeat(np.arange(4), n // 4)
    good = (rng.random(n) < 0.6).astype(float)
    bad = (rng.random(n) < 0.4).astype(float)
    val = np.stack([bad[None], good[None]])  # candidate 1 is better, one threshold
    tune = np.array([[40.0], [60.0]])
    out = replay(val, groups, tune, [1, 5], draws=400, seed=0)
    small, large = out["by_size"]["1"], out["by_size"]["5"]
    assert large["kept"].get(1, 0.0) > small["kept"].get(1, 0.0)
    assert large["regret_mean"] < small["regret_mean"]
