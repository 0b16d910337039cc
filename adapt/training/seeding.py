"""Seeds and global RNG states of the training engine.

Every seed the engine uses is derived by :func:`derive_seed` from the run's seed and a domain tag
(``TAG_*``) plus the coordinates of its use (step, rank, worker...), so that seeds drawn for
different purposes never coincide. :func:`rng_state` / :func:`set_rng_state` capture the global
torch / numpy / python (and CUDA) generators for the checkpoints; :func:`rng_preserved` keeps
them unchanged across a block (validation must not move the training trajectory).
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator

import numpy as np
import torch

#: Domain tags so that seeds derived for different purposes never coincide.
TAG_PERM, TAG_SAMPLE, TAG_RANK, TAG_WORKER, TAG_LOADER = 1, 2, 3, 4, 5


def derive_seed(*parts: int) -> int:
    """A 63-bit seed that is a pure function of ``parts`` (non-negative ints)."""
    ss = np.random.SeedSequence([int(p) & 0xFFFFFFFFFFFFFFFF for p in parts])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def seed_cpu_globals(seed: int) -> None:
    """Seeds the CPU generators only: data loading (also in workers) must not touch CUDA."""
    torch.default_generator.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def seed_globals(seed: int) -> None:
    """Seeds the global torch (CPU and CUDA), numpy and python generators."""
    torch.manual_seed(seed)  # CPU and every CUDA device
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _np_state() -> dict:
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "name": name,
        "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "gauss": float(gauss),
    }


def _set_np_state(st: dict) -> None:
    keys = st["keys"].numpy().astype(np.uint32)
    np.random.set_state((st["name"], keys, st["pos"], st["has_gauss"], st["gauss"]))


def rng_state(device: torch.device) -> dict:
    """Global RNG states (torch CPU, numpy, python, and ``device``'s CUDA generator)."""
    st = {"torch": torch.get_rng_state(), "numpy": _np_state(), "python": random.getstate()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def set_rng_state(st: dict, device: torch.device) -> None:
    """Restores what :func:`rng_state` returned."""
    torch.set_rng_state(st["torch"])
    _set_np_state(st["numpy"])
    random.setstate(st["python"])
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


@contextlib.contextmanager
def rng_preserved(device: torch.device) -> Iterator[None]:
    """The global RNG states are the same after the block as before it."""
    st = rng_state(device)
    try:
        yield
    finally:
        set_rng_state(st, device)
