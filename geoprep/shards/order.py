"""The sample order of an epoch: which records each distributed rank and DataLoader
worker reads, in what order, and where a resumed epoch picks up. Pure functions of
record counts and integers; no I/O.

An epoch's order, for shards with record counts ``counts``:

1. the shards are permuted by ``default_rng([seed, epoch])`` (unless not shuffling) and
   their records concatenated into one sequence of N records;
2. rank r of R takes the contiguous slice ``[r * n, (r + 1) * n)`` with n = N // R
   (``even``: every rank the same count, at most R - 1 records left out per epoch;
   otherwise the N % R rest goes to the first ranks);
3. its slice is cut again into W contiguous parts, one per logical worker (W =
   DataLoader workers, 1 without), so each worker reads whole runs of a shard;
4. each worker streams its part through a shuffle buffer of B records, seeded by
   ``[seed, epoch, rank, worker]`` (:func:`buffer_order`), and batches it.

The DataLoader hands out the workers' batches round robin, skipping exhausted
workers, so a rank's batch sequence is fixed by (seed, epoch, R, W, batch size).
:func:`resume_point` turns a count of samples consumed into how many each worker skips
and which worker goes first, for an exact mid-epoch resume.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from geoprep.errors import GeoprepError


@dataclass(frozen=True)
class Segment:
    """Rows ``start:stop`` of shard number ``shard`` (an index into the shard list)."""

    shard: int
    start: int
    stop: int


def shard_order(count: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """(count,) int64 shard indices in the epoch's order."""
    if not shuffle:
        return np.arange(count, dtype=np.int64)
    return np.random.default_rng([seed, epoch]).permutation(count)


def part(lo: int, hi: int, parts: int, index: int) -> tuple[int, int]:
    """Part ``index`` of ``[lo, hi)`` cut into ``parts`` contiguous near-equal pieces
    (the first ``(hi - lo) % parts`` one longer)."""
    size, rest = divmod(hi - lo, parts)
    start = lo + index * size + min(index, rest)
    return start, start + size + (index < rest)


def rank_slice(total: int, rank: int, world: int, even: bool) -> tuple[int, int]:
    """The ``[lo, hi)`` of the epoch sequence that ``rank`` of ``world`` reads."""
    if not 0 <= rank < world:
        raise GeoprepError(f"rank {rank} is not in 0..{world - 1} (world size {world})")
    if even:
        size = total // world
        return rank * size, (rank + 1) * size
    return part(0, total, world, rank)


def segments(order: np.ndarray, counts: Sequence[int], lo: int, hi: int) -> list[Segment]:
    """The runs of shard rows that positions ``[lo, hi)`` of the epoch sequence (the
    shards in ``order``, records concatenated) cover, in sequence order."""
    out, first = [], 0
    for shard in order:
        count = int(counts[shard])
        start, stop = max(lo, first), min(hi, first + count)
        if start < stop:
            out.append(Segment(int(shard), start - first, stop - first))
        first += count
    return out


def buffer_order(count: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """(count,) int64 positions in the order a streaming shuffle buffer of ``size``
    emits a stream of ``count`` records: fill the buffer, then for each new record emit
    a uniformly drawn buffered one and put the new one in its place; at the end, emit
    the rest in a random order. The k-th emitted position is below k + size, so a reader
    holds at most ``size`` records ahead. ``size`` <= 1: stream order."""
    if size <= 1 or count <= 1:
        return np.arange(count, dtype=np.int64)
    size = min(size, count)
    buffer = np.arange(size, dtype=np.int64)
    picks = rng.integers(0, size, count - size)
    out = np.empty(count, dtype=np.int64)
    for k, pick in enumerate(picks):
        out[k] = buffer[pick]
        buffer[pick] = size + k
    out[count - size:] = rng.permutation(buffer)
    return out


def batch_counts(samples: int, batch_size: int, drop_last: bool) -> int:
    """Batches a worker with ``samples`` records yields."""
    return samples // batch_size if drop_last else -(-samples // batch_size)


def round_robin(worker_samples: Sequence[int], batch_size: int, drop_last: bool
                ) -> Iterator[tuple[int, int]]:
    """(worker, batch size) of a rank's batches in the order the DataLoader hands them
    out: one batch of each worker in turn, exhausted workers skipped; worker w yields
    ``worker_samples[w]`` records in batches of ``batch_size``."""
    batches = [batch_counts(n, batch_size, drop_last) for n in worker_samples]
    for round_ in range(max(batches, default=0)):
        for worker, samples in enumerate(worker_samples):
            if round_ < batches[worker]:
                yield worker, min(batch_size, samples - round_ * batch_size)


def resume_point(worker_samples: Sequence[int], batch_size: int, drop_last: bool,
                 position: int) -> tuple[int, list[int]]:
    """Where a rank resumes after ``position`` samples consumed: the logical worker whose
    batch comes next (the resumed DataLoader's worker 0 must play it, its worker 1 the
    one after, cyclically) and the samples each logical worker has already delivered.

    Raises:
        GeoprepError: ``position`` is not at a batch boundary or past the epoch.
    """
    delivered = [0] * len(worker_samples)
    consumed = 0
    for worker, size in round_robin(worker_samples, batch_size, drop_last):
        if consumed == position:
            return worker, delivered
        delivered[worker] += size
        consumed += size
    if consumed == position:
        return 0, delivered
    raise GeoprepError(f"resume position {position} is not a batch boundary of this epoch "
                       f"({consumed} samples in batches of {batch_size} over "
                       f"{len(worker_samples)} worker(s)): count whole batches")
