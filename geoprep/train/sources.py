"""Batch sources: what the trainer iterates. A source yields the same batches, in the same
order, for the same epoch, and can start part-way through an epoch (exact resume)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Protocol

import torch


class BatchSource(Protocol):
    """Deterministic batches per epoch."""

    def __len__(self) -> int:
        """Batches per epoch."""

    def batches(self, epoch: int, start: int = 0) -> Iterator[dict[str, torch.Tensor]]:
        """The batches of ``epoch`` from index ``start`` on."""


class MemoryBatches:
    """Batches drawn from samples held in memory, shuffled per epoch by a seeded generator.

    Args:
        samples: key -> (N, ...) tensor, one row per sample (see :mod:`geoprep.train.batch`).
        batch_size: samples per batch; the last partial batch is dropped.
        seed: with the epoch, fixes the order (``seed * 100003 + epoch``).
        shuffle: draw a permutation per epoch (else the stored order).
        rank, world_size: for DDP, rank r of R takes rows r*b..(r+1)*b of each global batch
            of R * batch_size samples, so R ranks together see exactly the batches one
            process sees with batch size R * b.
    """

    def __init__(self, samples: Mapping[str, torch.Tensor], batch_size: int, seed: int = 0, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1):
        sizes = {len(v) for v in samples.values()}
        if len(sizes) != 1:
            raise ValueError(f"every sample tensor needs the same first dimension, got {sorted(sizes)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got {rank}, {world_size}")
        self.samples, self.batch_size, self.seed, self.shuffle = dict(samples), batch_size, seed, shuffle
        self.rank, self.world_size = rank, world_size
        self.count = sizes.pop()

    def __len__(self) -> int:
        return self.count // (self.batch_size * self.world_size)

    def order(self, epoch: int) -> torch.Tensor:
        """(N,) sample indices of ``epoch``."""
        if not self.shuffle:
            return torch.arange(self.count)
        return torch.randperm(self.count, generator=torch.Generator().manual_seed(self.seed * 100003 + epoch))

    def batches(self, epoch: int, start: int = 0) -> Iterator[dict[str, torch.Tensor]]:
        order = self.order(epoch)
        size = self.batch_size * self.world_size
        for i in range(start, len(self)):
            idx = order[i * size:(i + 1) * size][self.rank * self.batch_size:(self.rank + 1) * self.batch_size]
            yield {k: v[idx] for k, v in self.samples.items()}
