"""``ShardDataset``: a ``torch.utils.data.IterableDataset`` of decoded training batches
from Parquet or HDF5 shards, split across distributed ranks and DataLoader workers,
shuffled by seed and epoch, resumable mid-epoch.

Batches are built in the workers (the DataLoader runs with ``batch_size=None``), so the
dataset knows the batch structure, and a count of samples consumed fixes exactly what
each worker has delivered (see :mod:`geoprep.shards.order`). Use
:meth:`ShardDataset.batches` (it counts for you), or :meth:`ShardDataset.loader` and
call :meth:`ShardDataset.advance` after each batch.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import torch.distributed as dist
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from geoprep.errors import GeoprepError
from geoprep.shards.decode import DepthLayout, collate, decode_sample
from geoprep.shards.formats import Format
from geoprep.shards.order import (
    Segment,
    batch_counts,
    buffer_order,
    part,
    rank_slice,
    resume_point,
    round_robin,
    segments,
    shard_order,
)
from geoprep.shards.reader import ShardReader, shard_layout
from geoprep.shards.schema import Mode
from geoprep.shards.source import Location, resolve_shards

STATE_KEYS = ("seed", "epoch", "position", "world_size", "num_workers", "batch_size",
              "drop_last", "shuffle", "shuffle_buffer")


def _distributed(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """(rank, world size): as given, else from an initialised ``torch.distributed``."""
    active = dist.is_available() and dist.is_initialized()
    world = world_size if world_size is not None else (dist.get_world_size() if active else 1)
    return (rank if rank is not None else (dist.get_rank() if active else 0)), world


def _in_order(records: Iterator[Any], order: np.ndarray) -> Iterator[Any]:
    """The records of a sequential stream in ``order`` (positions in the stream), holding
    only those read but not yet emitted (fewer than the shuffle buffer)."""
    pending: dict[int, Any] = {}
    read = 0
    for position in order:
        while position not in pending:
            pending[read] = next(records)
            read += 1
        yield pending.pop(int(position))


class ShardDataset(IterableDataset):
    """Decoded batches of the shards of ``source`` (a shards root, a shard file, or a
    list; local paths or ``pyarrow.fs`` URIs), as dicts (see
    :mod:`geoprep.shards.decode`: (B, 3, H, W) uint8 images, (B, H, W) uint8 masks,
    (B, Hd, Wd) float32 depth, ...).

    Args:
        split: the manifest split(s) to read (None: all).
        batch_size: samples per batch, batched in the workers.
        num_workers: DataLoader workers; the loader must use exactly this many.
        fmt: ``parquet`` or ``hdf5`` for a root built with both (default Parquet).
        shuffle: permute shards per epoch and stream through a shuffle buffer (else
            manifest order, e.g. for evaluation).
        seed: with the epoch (and rank, worker), fixes the order; >= 0.
        shuffle_buffer: records held per worker for the within-shard shuffle (memory:
            this many encoded records per worker).
        depth: ``dense`` (Hd, Wd) metres maps, or ``sparse`` index/value lists.
        views: which of the stored views to decode: ``stereo`` (image, image_stereo) or
            ``mono`` (image, image_prev, image_next, the poses) of a shard built with that
            mode or ``both``; None: every view the shard holds. Decoding only what a
            trainer uses halves the work for native-size PNGs of ``both`` shards.
        resize_to: (W, H): records stored at another size are resized to it as the
            workers decode them (images INTER_AREA, masks nearest, K scaled; depth stays
            native), so native shards feed a fixed-size model; None: as stored (a batch
            of several sizes is padded, see :mod:`geoprep.shards.decode`).
        drop_last: drop each worker's last partial batch.
        rank, world_size: this process's place among distributed ranks (default from
            ``torch.distributed`` when initialised, else 0 of 1).
        even: every rank reads the same number of samples (at most world_size - 1
            samples per epoch left out), so that DDP ranks take the same steps.

    Raises:
        GeoprepError: bad arguments, or as :func:`resolve_shards` / :class:`ShardReader`.
    """

    def __init__(self, source: Location | Sequence[Location], split: str | Sequence[str] | None
                 = None, *, batch_size: int, num_workers: int = 0, fmt: Format | None = None,
                 shuffle: bool = True, seed: int = 0, shuffle_buffer: int = 64,
                 depth: DepthLayout = "dense", views: Mode | None = None,
                 resize_to: tuple[int, int] | None = None,
                 drop_last: bool = False,
                 rank: int | None = None, world_size: int | None = None, even: bool = True):
        if batch_size < 1 or num_workers < 0 or seed < 0 or shuffle_buffer < 0:
            raise GeoprepError(f"need batch_size >= 1, num_workers >= 0, seed >= 0, "
                               f"shuffle_buffer >= 0; got {batch_size}, {num_workers}, {seed}, "
                               f"{shuffle_buffer}")
        if depth not in ("dense", "sparse"):
            raise GeoprepError(f"depth must be 'dense' or 'sparse', got {depth!r}")
        self.shards = resolve_shards(source, split, fmt)
        self.counts, self.codec, self.mode = shard_layout(self.shards)
        if views is not None and views != self.mode and (self.mode != "both" or views not in
                                                          ("stereo", "mono")):
            raise GeoprepError(f"these shards were built with --mode {self.mode}; reading their "
                               f"{views} views needs shards built with --mode {views} or both")
        self.views: Mode = views or self.mode
        self.rank, self.world_size = _distributed(rank, world_size)
        self.batch_size, self.num_workers, self.shuffle = batch_size, num_workers, shuffle
        if resize_to is not None and (len(resize_to) != 2 or min(resize_to) < 1):
            raise GeoprepError(f"resize_to must be (width, height) >= 1, got {resize_to!r}")
        self.seed, self.shuffle_buffer, self.depth = seed, shuffle_buffer, depth
        self.resize_to = None if resize_to is None else (int(resize_to[0]), int(resize_to[1]))
        self.drop_last, self.even = drop_last, even
        self.epoch = 0
        self.position = 0
        self._rank_slice()  # checks the rank

    # -- the epoch's plan -------------------------------------------------------------
    @property
    def _workers(self) -> int:
        return max(1, self.num_workers)

    def _rank_slice(self) -> tuple[int, int]:
        return rank_slice(sum(self.counts), self.rank, self.world_size, self.even)

    def worker_samples(self) -> list[int]:
        """Records each logical worker of this rank reads in an epoch."""
        lo, hi = self._rank_slice()
        return [b - a for a, b in (part(lo, hi, self._workers, w) for w in range(self._workers))]

    def __len__(self) -> int:
        """Batches this rank yields per epoch."""
        return sum(batch_counts(n, self.batch_size, self.drop_last)
                   for n in self.worker_samples())

    def _plan(self, worker: int) -> tuple[list[Segment], np.ndarray]:
        """Shard row runs of logical ``worker`` and the order to emit them in."""
        order = shard_order(len(self.shards), self.seed, self.epoch, self.shuffle)
        lo, hi = part(*self._rank_slice(), self._workers, worker)
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, worker])
        size = self.shuffle_buffer if self.shuffle else 0
        return segments(order, self.counts, lo, hi), buffer_order(hi - lo, size, rng)

    def _records(self, runs: list[Segment]) -> Iterator[tuple[str, dict[str, Any]]]:
        """(shard URI, record) of each record of ``runs``, in stream order."""
        for run in runs:
            with ShardReader(self.shards[run.shard]) as reader:
                try:
                    for record in reader.iter_records(run.start, run.stop):
                        yield reader.shard.uri, record
                except (UnicodeDecodeError, pa.ArrowException) as exc:  # a damaged shard
                    raise GeoprepError(f"cannot read records {run.start}:{run.stop}: "
                                       f"{' '.join(str(exc).split())[:200]}",
                                       reader.shard.uri) from None

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        actual = info.num_workers if info is not None else 0
        if actual != self.num_workers:
            raise GeoprepError(f"the DataLoader has num_workers={actual} but the dataset was "
                               f"made with num_workers={self.num_workers}: give both the same "
                               "(or use ShardDataset.loader())")
        first, delivered = resume_point(self.worker_samples(), self.batch_size,
                                        self.drop_last, self.position)
        worker = ((info.id if info is not None else 0) + first) % self._workers
        runs, order = self._plan(worker)
        batches = batch_counts(len(order), self.batch_size, self.drop_last)
        records = itertools.islice(_in_order(self._records(runs), order), delivered[worker],
                                   min(len(order), batches * self.batch_size))
        batch: list[dict[str, Any]] = []
        for uri, record in records:
            try:
                batch.append(decode_sample(record, self.codec, self.views, self.depth,
                                           self.resize_to))
            except GeoprepError as error:  # name the shard, then the record in it
                raise GeoprepError(f"{error.path}: {error.reason}", uri) from None
            if len(batch) == self.batch_size:
                yield collate(batch)
                batch = []
        if batch:
            yield collate(batch)

    # -- epochs and resume ------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` (position 0), unless it is the current one (a restored
        mid-epoch position is kept). Takes effect at the next ``iter(loader)``."""
        if epoch < 0:
            raise GeoprepError(f"epoch must be >= 0, got {epoch}")
        if epoch != self.epoch:
            self.epoch, self.position = epoch, 0

    def advance(self, samples: int) -> None:
        """Count ``samples`` more consumed by the trainer in this epoch (on this rank)."""
        self.position += samples

    def state_dict(self) -> dict[str, Any]:
        """JSON-ready resume state: seed, epoch, position (samples consumed on this rank
        in the epoch) and the settings the remaining order depends on."""
        return {"seed": self.seed, "epoch": self.epoch, "position": self.position,
                "world_size": self.world_size, "num_workers": self.num_workers,
                "batch_size": self.batch_size, "drop_last": self.drop_last,
                "shuffle": self.shuffle, "shuffle_buffer": self.shuffle_buffer}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume at ``state`` (seed, epoch, position); the next ``iter(loader)`` yields
        the rest of that epoch in the order an uninterrupted run would have.

        Raises:
            GeoprepError: a missing key, or a setting that changes the order (world size,
                workers, batch size, drop_last, shuffling) differs from this dataset's.
        """
        missing = [k for k in STATE_KEYS if k not in state]
        if missing:
            raise GeoprepError(f"reader state lacks {missing}")
        mine = self.state_dict()
        differ = [f"{k} {state[k]} (now {mine[k]})" for k in STATE_KEYS[3:]
                  if state[k] != mine[k]]
        if differ:
            raise GeoprepError("cannot resume the same sample order: the state was saved with "
                               + ", ".join(differ))
        resume_point(self.worker_samples(), self.batch_size, self.drop_last, state["position"])
        self.seed, self.epoch, self.position = state["seed"], state["epoch"], state["position"]

    # -- loading ----------------------------------------------------------------------
    def loader(self, **kwargs: Any) -> DataLoader:
        """A DataLoader over this dataset: ``batch_size=None`` (batches come made),
        ``num_workers`` as the dataset's, no persistent workers (they would not see
        :meth:`set_epoch`); other DataLoader arguments (``pin_memory``, ...) pass through."""
        return DataLoader(self, batch_size=None, num_workers=self.num_workers,
                          persistent_workers=False, **kwargs)

    def batches(self, epoch: int, start: int | None = None, **kwargs: Any
                ) -> Iterator[dict[str, Any]]:
        """The batches of ``epoch``, from batch index ``start`` on (None: from the
        current position, i.e. where :meth:`load_state_dict` put it, if ``epoch`` is the
        current epoch, else from its start), counting each batch into the position as it
        is handed out (so :meth:`state_dict` is always current). ``kwargs`` go to
        :meth:`loader`."""
        self.set_epoch(epoch)
        if start is not None:
            sizes = round_robin(self.worker_samples(), self.batch_size, self.drop_last)
            self.position = sum(size for _, size in itertools.islice(sizes, start))
        for batch in self.loader(**kwargs):
            self.advance(len(batch["frame"]))
            yield batch
