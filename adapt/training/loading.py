"""The data order of training: which samples each step trains on, and how they are loaded.

Step ``s`` trains on the ``s``-th batch of a stream of per-epoch permutations seeded by
``(seed, epoch)`` (:class:`StepBatchSampler`), and before each sample is loaded the global torch
(CPU) / numpy / python RNGs are seeded from ``(seed, step, position in the global batch)`` (in
the worker, or around the call in the main process). The data is thus a pure function of
``(seed, step)``: the same with 0 or N workers, after a resume (the loader starts at any step),
or split over DDP ranks. :func:`make_loader` builds that loader; :func:`to_device` moves a
collated batch.
"""

from __future__ import annotations

import functools
import random
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from .seeding import (
    TAG_LOADER,
    TAG_PERM,
    TAG_SAMPLE,
    TAG_WORKER,
    derive_seed,
    seed_cpu_globals,
    seed_globals,
)


class StepBatchSampler(Sampler):
    """Batches as a pure function of ``(seed, step)``, for steps ``start .. stop-1``.

    The global batch of step ``s`` is the ``s``-th batch of ``batch_size`` in the concatenation of
    per-epoch permutations ``perm(seed, epoch)``: with ``n >= batch_size`` an epoch holds
    ``n // batch_size`` batches (the ``n % batch_size`` leftovers differ between epochs); with
    fewer samples than a batch, consecutive epochs are laid end to end. Rank ``r`` of
    ``world_size`` receives the contiguous slice ``r * b .. (r + 1) * b`` (``b = batch_size //
    world_size``). Items are ``(step, position in global batch, dataset index)`` triples, read by
    the seeding dataset wrapper of :func:`make_loader`.
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int,
        start: int = 0,
        stop: int | None = None,
        rank: int = 0,
        world_size: int = 1,
    ):
        if n <= 0:
            raise ValueError("the training set is empty")
        if batch_size % world_size:
            raise ValueError(f"batch_size {batch_size} is not divisible by world size {world_size}")
        self.n, self.batch_size, self.seed = int(n), int(batch_size), int(seed)
        self.start, self.stop = int(start), (None if stop is None else int(stop))
        self.rank, self.world_size = rank, world_size
        self.local = batch_size // world_size
        self._cache: dict[int, np.ndarray] = {}

    def permutation(self, epoch: int) -> np.ndarray:
        if epoch not in self._cache:
            if len(self._cache) > 4:
                self._cache.clear()
            rng = np.random.default_rng([TAG_PERM, self.seed & 0xFFFFFFFFFFFFFFFF, epoch])
            self._cache[epoch] = rng.permutation(self.n)
        return self._cache[epoch]

    def global_batch(self, step: int) -> np.ndarray:
        n, b = self.n, self.batch_size
        if n >= b:
            epoch, k = divmod(step, n // b)
            return self.permutation(epoch)[k * b : (k + 1) * b]
        pos = np.arange(step * b, (step + 1) * b)
        return np.array([self.permutation(int(p // n))[p % n] for p in pos])

    def batch(self, step: int) -> list[tuple[int, int, int]]:
        idx = self.global_batch(step)
        lo = self.rank * self.local
        return [(step, lo + j, int(idx[lo + j])) for j in range(self.local)]

    def __iter__(self) -> Iterator[list[tuple[int, int, int]]]:
        s = self.start
        while self.stop is None or s < self.stop:
            yield self.batch(s)
            s += 1

    def __len__(self) -> int:
        if self.stop is None:
            raise TypeError("an endless StepBatchSampler has no length")
        return max(0, self.stop - self.start)


class _SeededDataset(Dataset):
    """Seeds the global RNGs from ``(seed, step, position)`` before loading each sample."""

    def __init__(self, dataset: Dataset, seed: int):
        self.dataset, self.seed = dataset, seed

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int, int]) -> Any:
        step, pos, idx = key
        s = derive_seed(TAG_SAMPLE, self.seed, step, pos)
        if get_worker_info() is not None:
            seed_cpu_globals(s)
            return self.dataset[idx]
        saved = (torch.get_rng_state(), np.random.get_state(), random.getstate())
        try:
            seed_cpu_globals(s)
            return self.dataset[idx]
        finally:
            torch.set_rng_state(saved[0])
            np.random.set_state(saved[1])
            random.setstate(saved[2])


def _worker_init(seed: int, rank: int, worker_id: int) -> None:
    # what a worker draws outside a sample (collate_fn) is then a function of (seed, rank, worker)
    seed_globals(derive_seed(TAG_WORKER, seed, rank, worker_id))


def to_device(x: Any, device: torch.device, non_blocking: bool) -> Any:
    """The tensors of a (nested dict / list / tuple) batch moved to ``device``."""
    if isinstance(x, Tensor):
        return x.to(device, non_blocking=non_blocking)
    if isinstance(x, Mapping):
        return {k: to_device(v, device, non_blocking) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device, non_blocking) for v in x)
    return x


def make_loader(
    dataset: Dataset,
    collate_fn: Callable | None,
    *,
    batch_size: int,
    seed: int,
    start: int,
    stop: int,
    rank: int,
    world_size: int,
    num_workers: int,
    pin_memory: bool,
) -> DataLoader:
    """The batches of steps ``start .. stop-1`` for ``rank`` (its slice of each global batch)."""
    sampler = StepBatchSampler(
        len(dataset),  # type: ignore[arg-type]
        batch_size,
        seed,
        start=start,
        stop=stop,
        rank=rank,
        world_size=world_size,
    )
    gen = torch.Generator().manual_seed(derive_seed(TAG_LOADER, seed, rank))
    return DataLoader(
        _SeededDataset(dataset, seed),
        batch_sampler=sampler,
        collate_fn=collate_fn,
        num_workers=num_workers,
        pin_memory=pin_memory,
        worker_init_fn=functools.partial(_worker_init, seed, rank) if num_workers else None,
        generator=gen,
    )
