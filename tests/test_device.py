"""The one device rule (adapt.core.device.resolve_device), CUDA faked where the machine has none."""

from __future__ import annotations

import pytest
import torch

from adapt.core.device import resolve_device
from synth.config import ConfigError


def test_cpu_and_auto_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") == resolve_device("cpu")
    with pytest.raises(ConfigError, match="CUDA is not available; use cpu"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="not a torch device"):
        resolve_device("gpu0")


def test_under_torchrun_each_process_takes_its_local_rank(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("cuda", local_rank=1) == torch.device("cuda", 1)
    assert resolve_device("auto", local_rank=3) == torch.device("cuda", 3)
    assert resolve_device("cuda:2") == torch.device("cuda", 2)  # one process: as asked
    with pytest.raises(ConfigError, match="CUDA_VISIBLE_DEVICES"):
        resolve_device("cuda:0", local_rank=1)  # every rank on GPU 0: NCCL refuses
