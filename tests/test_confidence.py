"""`adapt confidence`: only the confidence heads train, they learn, and exports then keep
LightGlue's early exit and pruning."""

from __future__ import annotations

import json

import pytest
import torch

import adapt
from adapt.cli import main
from adapt.jobs.confidence import ConfidenceError, confidence_targets
from adapt.jobs.export import export_checkpoint

pytestmark = pytest.mark.usefixtures("single_thread")


def test_targets_compare_argmax_with_the_final_layer():
    final = torch.log(torch.tensor([[[0.8, 0.1, 0.1], [0.1, 0.7, 0.2], [0.3, 0.3, 0.4]]]))
    now = torch.log(torch.tensor([[[0.2, 0.7, 0.1], [0.1, 0.8, 0.1], [0.3, 0.3, 0.4]]]))
    mask = torch.tensor([[True, True]])
    t0, t1 = confidence_targets(now, final, mask, mask)
    assert t0.tolist() == [[0.0, 1.0]]  # row 0 moved from column 0 to 1, row 1 kept column 1
    assert t1.tolist() == [[0.0, 1.0]]  # column 0: row 0 -> dustbin row; column 1: row 1 both
    t0, _ = confidence_targets(now, final, torch.tensor([[True, False]]), mask)
    assert t0.tolist() == [[0.0, 0.0]]  # padding is never a positive


@pytest.fixture(scope="module")
def tuned(tiny_finetune):
    return tiny_finetune[0].parent


def test_only_the_heads_train_and_they_learn(tuned, demo_meshes, capsys):
    out = tuned / "calibrated"
    args = ["confidence", str(tuned / "ckpt"), "--meshes", str(demo_meshes), "--out", str(out),
            "--steps", "10", "--lr", "0.01", "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert "confidence heads: 10 steps" in capsys.readouterr().out
    entry = json.loads((out / "card.json").read_text())["confidence_heads"]
    assert entry["trained"] and entry["loss_last"] < entry["loss_first"]
    before = adapt.load(tuned / "ckpt").pipeline.matcher.state_dict()
    after = adapt.load(out).pipeline.matcher.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("net.token_confidence.") for k in changed)

    stale = export_checkpoint(tuned / "ckpt", "kornia", tuned / "stale.pth").metadata
    fresh = export_checkpoint(out, "kornia", tuned / "fresh.pth").metadata
    assert stale["run_with"]["depth_confidence"] == -1
    assert fresh["run_with"]["depth_confidence"] == 0.95
    assert fresh["run_with"]["width_confidence"] == 0.99
    assert "trained for these layers" in fresh["confidence_heads"]
    assert adapt.load(out).settings["depth_confidence"] == 0.95


def test_refuses_other_meshes(tuned, tmp_path):
    from adapt.jobs.confidence import train_confidence
    from synth.procedural import write_demo_meshes

    write_demo_meshes(tmp_path / "meshes" / "other", n=4, seed=0)  # other mesh ids
    with pytest.raises(ConfidenceError, match="training objects"):
        train_confidence(tuned / "ckpt", tmp_path / "meshes", tmp_path / "out", {"steps": 1},
                         progress=False)  # fmt: skip
