"""`adapt interpolate`: a checkpoint mixed in weight space with the start its card names."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from adapt.cli import main
from adapt.core.weights import bundled_weight, sha256_file
from adapt.jobs.interpolate import InterpolateError, interpolate_checkpoint
from adapt.models import get_matcher
from adapt.models.lightglue import FEATURES as LG_FEATURES
from adapt.models.warm_start import lightglue_state
from adapt.training.checkpoint import save_weights, write_card
from adapt.training.checkpoint_folder import CheckpointMismatch, card_title, checkpoint_card

FEATURES = {"extractor": {"name": "aliked", "model": "aliked-n16", "max_keypoints": 128},
            "guidance": {"name": "none"}}  # fmt: skip
BASE_OMNIGLUE = Path(__file__).resolve().parents[1] / "checkpoints" / "base" / "omniglue"

pytestmark = pytest.mark.usefixtures("single_thread")


def lightglue_finetune(folder: Path, base_path: Path | None = None) -> Path:
    """A LightGlue fine-tune's folder: transformer weights moved off the bundled ones, a card
    whose base is the bundled file (or ``base_path``) and a chosen operating point."""
    model = get_matcher("lightglue", {"features": "aliked"})
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for key, p in model.named_parameters():
            if ".transformers." in key and key.endswith("weight"):
                p.add_(0.05 * p.std() * torch.randn(p.shape, generator=gen))
    base = base_path or bundled_weight(LG_FEATURES["aliked"]["file"])
    folder.mkdir(parents=True)
    save_weights(folder / "best.safetensors", model.state_dict())
    write_card(folder, {
        "kind": "finetune", "matcher": {"name": "lightglue", "conf": model.conf},
        "features": FEATURES,
        "base": {"kind": "pretrained", "path": str(base), "sha256": sha256_file(base)},
        "operating_point": {"match_threshold": 0.3},
    })  # fmt: skip
    return folder


def bundled_state() -> dict[str, torch.Tensor]:
    return get_matcher("lightglue", {"features": "aliked"}).state_dict()


def test_lightglue_mix_lies_on_the_line_between_start_and_finetune(tmp_path):
    tuned = lightglue_finetune(tmp_path / "tuned")
    end = load_file(str(tuned / "best.safetensors"))
    start = bundled_state()
    moved = [k for k in end if not torch.equal(end[k], start[k])]
    assert moved, "the fixture must move some weights"
    for alpha in (0.0, 0.5, 1.0):
        entry = interpolate_checkpoint(tuned, tmp_path / f"mix{alpha}", alpha)
        mixed = load_file(str(tmp_path / f"mix{alpha}" / "best.safetensors"))
        for k in moved:
            want = start[k] + alpha * (end[k] - start[k])
            torch.testing.assert_close(mixed[k], want, rtol=0, atol=1e-6)
        assert entry["alpha"] == alpha and entry["start"]["kind"] == "pretrained"
        assert entry["distance_l2"] > 0
    card = checkpoint_card(tmp_path / "mix0.5")
    # the threshold was chosen for the fine-tune's weights, not for the mix
    assert "operating_point" not in card and card["interpolation"]["alpha"] == 0.5
    assert "0.5" in card_title(card) and "fine-tuned from LightGlue" in card_title(card)


def test_changed_base_is_refused(tmp_path):
    fake = tmp_path / "base.pth"
    fake.write_bytes(Path(bundled_weight(LG_FEATURES["aliked"]["file"])).read_bytes())
    tuned = lightglue_finetune(tmp_path / "tuned", base_path=fake)
    fake.write_bytes(b"something else")
    with pytest.raises(InterpolateError, match="changed since the fine-tune"):
        interpolate_checkpoint(tuned, tmp_path / "mix", 0.5)
    fake.unlink()
    with pytest.raises(InterpolateError, match="--start"):
        interpolate_checkpoint(tuned, tmp_path / "mix", 0.5)
    assert not (tmp_path / "mix").exists()


def test_shipped_base_mixes_with_its_warm_start(tmp_path):
    """At alpha 0 the pretrained base becomes the warm start: LightGlue's layers, copied."""
    if not (BASE_OMNIGLUE / "best.safetensors").is_file():
        pytest.skip("no shipped OmniGlue base")
    interpolate_checkpoint(BASE_OMNIGLUE, tmp_path / "a0", 0.0)
    interpolate_checkpoint(BASE_OMNIGLUE, tmp_path / "a1", 1.0)
    a0 = load_file(str(tmp_path / "a0" / "best.safetensors"))
    a1 = load_file(str(tmp_path / "a1" / "best.safetensors"))
    base = load_file(str(BASE_OMNIGLUE / "best.safetensors"))
    lg = lightglue_state("aliked")
    # stored as the base is (float16)
    assert a0["layers.0.cross_attn.v.weight"].dtype == base["layers.0.cross_attn.v.weight"].dtype
    torch.testing.assert_close(a0["layers.0.cross_attn.v.weight"],
                               lg["transformers.0.cross_attn.to_v.weight"].half())  # fmt: skip
    assert not torch.equal(a0["layers.0.cross_attn.v.weight"], base["layers.0.cross_attn.v.weight"])
    for k in base:
        torch.testing.assert_close(a1[k], base[k])
    card = json.loads((tmp_path / "a0" / "card.json").read_text())
    assert card["interpolation"]["start"]["kind"] == "warm-start"
    assert card["interpolation"]["dtype"] == "float16"


def test_explicit_start_of_another_matcher_is_refused(tmp_path):
    if not (BASE_OMNIGLUE / "best.safetensors").is_file():
        pytest.skip("no shipped OmniGlue base")
    tuned = lightglue_finetune(tmp_path / "tuned")
    with pytest.raises(CheckpointMismatch, match="checkpoint of omniglue"):
        interpolate_checkpoint(tuned, tmp_path / "mix", 0.5, start=BASE_OMNIGLUE)


def test_cli_checks_alpha_and_output(tmp_path, capsys):
    tuned = lightglue_finetune(tmp_path / "tuned")
    assert main(["interpolate", str(tuned), "--alpha", "1.5", "--out", str(tmp_path / "m")]) == 2
    assert "--alpha 1.5" in capsys.readouterr().err
    assert main(["interpolate", str(tuned), "--alpha", "nan", "--out", str(tmp_path / "m")]) == 2
    assert main(["interpolate", str(tuned), "--alpha", "0.5", "--out", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    assert "0.5 x" in out and "LightGlue (no DINOv2" in out
    # a second mix into the same folder would replace the first
    assert main(["interpolate", str(tuned), "--alpha", "0.25", "--out", str(tmp_path / "m")]) == 2
    assert main(["interpolate", str(tuned), "--alpha", "0.5", "--out", str(tuned / "x")]) == 2
    assert "checkpoint folder" in capsys.readouterr().err
    # a card or a missing start is named as what it is, not read as weights
    card = str(tuned / "card.json")
    assert main(["interpolate", card, "--alpha", "0.5", "--out", str(tmp_path / "c")]) == 2
    assert f"the checkpoint {card} is no weights file" in capsys.readouterr().err
    args = ["interpolate", str(tuned), "--alpha", "0.5", "--out", str(tmp_path / "d")]
    assert main([*args, "--start", str(tmp_path / "gone")]) == 2
    assert "--start" in capsys.readouterr().err and not (tmp_path / "d").exists()
