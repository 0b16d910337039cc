"""Which torch device a run uses: the one rule that every command and the trainer share."""

from __future__ import annotations

import torch

from synth.config import ConfigError


def resolve_device(name: str = "auto", local_rank: int | None = None) -> torch.device:
    """The device for a ``device`` setting.

    Args:
        name: ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"`` or
            ``"cuda:N"``.
        local_rank: under ``torchrun``, this process's GPU for a bare ``"cuda"``/``"auto"``
            (else the current CUDA device).

    Raises:
        ConfigError: CUDA was asked for on a machine without it.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ConfigError(f"device {name!r} is not a torch device (auto, cpu, cuda, cuda:N)") from e
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device '{name}' requested but CUDA is not available; use cpu")
        if local_rank is not None and dev.index is not None:
            # every process would take the same GPU and NCCL would refuse it
            raise ConfigError(
                f"device '{name}' under torchrun: each process takes the GPU of its LOCAL_RANK; "
                "set device=cuda (or auto) and choose the GPUs with CUDA_VISIBLE_DEVICES"
            )
        if dev.index is None:
            idx = local_rank if local_rank is not None else torch.cuda.current_device()
            dev = torch.device("cuda", idx)
    return dev
