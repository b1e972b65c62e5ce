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

import bisect
import functools
import itertools
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any

import numpy as np
import pyarrow as pa
import torch.distributed as dist
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from geoprep.errors import GeoprepError
from geoprep.shards.decode import DepthLayout, batch_fields, decode_batch, sample_name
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
from geoprep.shards.reader import Columns, Row, ShardReader, mapped, shard_layout
from geoprep.shards.schema import Mode
from geoprep.shards.source import Location, resolve_shards

STATE_KEYS = ("seed", "epoch", "position", "world_size", "num_workers", "batch_size",
              "drop_last", "shuffle", "shuffle_buffer")


def _distributed(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """(rank, world size): as given, else from an initialised ``torch.distributed``."""
    active = dist.is_available() and dist.is_initialized()
    world = world_size if world_size is not None else (dist.get_world_size() if active else 1)
    return (rank if rank is not None else (dist.get_rank() if active else 0)), world


READ_AHEAD = 2
"""Block reads in flight ahead of the decoding, without DataLoader workers, of shards
that are not memory-mapped (HDF5, remote Parquet: in threads, as pyarrow and HDF5
release the GIL; the first batch's blocks are read side by side)."""


_POOL: tuple[int, ThreadPoolExecutor] | None = None


def _read_pool() -> ThreadPoolExecutor:
    """The process's read-ahead threads (``READ_AHEAD``), started at the first use and
    kept: starting them for every epoch cost ~7 ms of its first batch on a busy machine.
    A forked child makes its own (the parent's threads do not exist there)."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(READ_AHEAD, thread_name_prefix="geoprep-read"))
    return _POOL[1]


def _read_ahead(reads: Iterator[tuple[Any, ...]], ahead: int = READ_AHEAD
                ) -> Iterator[tuple[Any, ...]]:
    """The items of ``reads``, each ``(*fields, read, closing)``, as ``(*fields, read(),
    closing)``, in order, with up to ``ahead`` further reads running in the read pool
    while the caller works on the current item; a read that no thread has started by
    the time the caller needs it runs in the caller (no wait for a thread to be
    scheduled, on a busy machine, or for another reader's reads). Same items, same
    order."""
    pool = _read_pool()
    queue: deque[tuple[tuple[Any, ...], Callable[[], Any], Future, Any]] = deque()

    def done() -> tuple[Any, ...]:
        fields, read, future, closing = queue.popleft()
        return (*fields, read() if future.cancel() else future.result(), closing)
    try:
        for *fields, read, closing in reads:
            queue.append((tuple(fields), read, pool.submit(read), closing))
            if len(queue) > ahead:
                yield done()
        while queue:
            yield done()
    finally:  # no read of this epoch left running once its shards are closed
        running = [future for _, _, future, _ in queue if not future.cancel()]
        wait(running)
        for *_, closing in queue:
            if closing is not None:
                closing.close()
        close = getattr(reads, "close", None)
        if close is not None:
            close()


def _read_block(reader: ShardReader, read: int, lo: int, hi: int, fields: Sequence[str]
                ) -> Columns:
    """Rows ``lo:hi`` of a read of ``reader`` (see :meth:`ShardReader.read_span`)."""
    try:
        return reader.read_span(read, lo, hi, fields)
    except (UnicodeDecodeError, pa.ArrowException) as exc:  # a damaged shard
        raise GeoprepError(f"cannot read records {lo}:{hi}: {' '.join(str(exc).split())[:200]}",
                           reader.shard.uri) from None


def _taking(items: Iterator[tuple[str, Row]], count: int, taken: list[tuple[str, Row]]
            ) -> Iterator[Row]:
    """The rows of the next ``count`` items, each appended to ``taken`` as it comes (so
    that a batch is decoded as its rows are read, and an error can name the shard)."""
    for _ in range(count):
        taken.append(next(items))
        yield taken[-1][1]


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
            the blocks, row groups or HDF5 slices, holding this many records read and
            not yet batched, per worker).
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

    def _needed_reads(self, runs: list[Segment], positions: list[int]
                      ) -> Iterator[tuple[str, int, int, Callable[[], Columns],
                                          ShardReader | None]]:
        """(shard URI, lo, hi, read, closing) of the blocks that ``positions``
        (positions in the stream of ``runs``, in the order they are emitted) need, in
        the order they first need them: a block (a row group, an HDF5 slice) is read
        when the first position in it comes, and only if one does; ``lo:hi`` are its
        stream positions, ``read()`` reads it. A shard is open from its first block to
        its last, whose item carries it as ``closing``: close it once that read is done
        (the reads before it are then done too)."""
        fields = batch_fields(self.views)
        starts = np.cumsum([0] + [run.stop - run.start for run in runs]).tolist()
        readers: dict[int, ShardReader] = {}
        spans: dict[int, list[tuple[int, int]]] = {}  # per run, the stream spans planned
        try:
            for position in positions:
                r = bisect.bisect_right(starts, position) - 1
                if any(lo <= position < hi for lo, hi in spans.get(r, ())):
                    continue
                run, offset = runs[r], starts[r] - runs[r].start
                if r not in readers:
                    readers[r] = ShardReader(self.shards[run.shard])
                reader = readers[r]
                read, lo, hi = reader.span_at(position - offset, run.start, run.stop)
                spans.setdefault(r, []).append((lo + offset, hi + offset))
                closing = (readers.pop(r) if sum(b - a for a, b in spans[r])
                           == run.stop - run.start else None)
                yield (reader.shard.uri, lo + offset, hi + offset,
                       functools.partial(_read_block, reader, read, lo, hi, fields), closing)
        finally:
            for reader in readers.values():
                reader.close()

    def _rows(self, runs: list[Segment], positions: list[int]) -> Iterator[tuple[str, Row]]:
        """(shard URI, row) at each of ``positions`` of the stream of ``runs``, in that
        order, holding only the rows of blocks read and not yet emitted. The order is
        computed on positions, so the records themselves are read only as they are
        needed (the first batch reads only its own blocks). Without DataLoader workers
        the next blocks of shards that are not memory-mapped are read ahead in threads
        (with workers, the workers overlap reading and decoding, and a thread more each
        only contends for the cores; a mapped block is read in ~0.5-1 ms, and a thread's
        hand-off cost the first batch more: 34 against 27 ms at load 3-4)."""
        reads = self._needed_reads(runs, positions)
        ahead = get_worker_info() is None and not all(mapped(s) for s in self.shards)
        blocks = (_read_ahead(reads) if ahead else
                  ((*fields, read(), closing) for *fields, read, closing in reads))
        wanted = set(positions)
        pending: dict[int, tuple[str, Row]] = {}
        for position in positions:
            if position not in pending:
                uri, lo, hi, block, closing = next(blocks)  # the block that holds ``position``
                if closing is not None:
                    closing.close()
                pending.update((q, (uri, Row(block, q - lo))) for q in range(lo, hi)
                               if q in wanted)
            yield pending.pop(position)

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
        positions = order[delivered[worker]:min(len(order), batches * self.batch_size)]
        rows = self._rows(runs, positions.tolist())
        for start in range(0, len(positions), self.batch_size):
            taken: list[tuple[str, Row]] = []
            count = min(self.batch_size, len(positions) - start)
            try:
                yield decode_batch(_taking(rows, count, taken), self.codec, self.views,
                                   self.depth, self.resize_to, count=count)
            except GeoprepError as error:  # a record's: name the shard, then the record
                uri = next((u for u, row in taken if sample_name(row) == str(error.path)), None)
                if uri is None:
                    raise  # a shard's (reading): it names the shard already
                raise GeoprepError(f"{error.path}: {error.reason}", uri) from None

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
