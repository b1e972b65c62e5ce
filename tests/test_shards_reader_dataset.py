"""ShardDataset: the epoch order (shards per rank and worker, shuffle buffer), its
determinism, and exact mid-epoch resume with and without DataLoader workers."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.shards.dataset import READ_AHEAD, ShardDataset
from geoprep.shards.reader import ShardReader
from geoprep.shards.order import (
    buffer_order,
    part,
    rank_slice,
    resume_point,
    round_robin,
    segments,
    shard_order,
)
from tests.reader_fixtures import SAMPLES, built_shards

Key = tuple[str, int, str]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """16 samples in 6 shards of 3, 3, 3, 3, 3, 1."""
    return built_shards(tmp_path_factory)


def _keys(batches) -> list[list[Key]]:
    return [list(zip(b["drive"], b["frame"].tolist(), b["side"])) for b in batches]


def _flat(batches: list[list[Key]]) -> list[Key]:
    return [k for b in batches for k in b]


# -- pure order functions ------------------------------------------------------------
def test_parts_and_rank_slices_cover_the_sequence_once():
    assert [part(3, 13, 3, i) for i in range(3)] == [(3, 7), (7, 10), (10, 13)]
    assert [rank_slice(10, r, 3, even=True) for r in range(3)] == [(0, 3), (3, 6), (6, 9)]
    assert [rank_slice(10, r, 3, even=False) for r in range(3)] == [(0, 4), (4, 7), (7, 10)]
    with pytest.raises(GeoprepError, match="rank 3 is not in 0..2"):
        rank_slice(10, 3, 3, even=True)


def test_segments_map_sequence_positions_to_shard_rows():
    order = np.array([2, 0, 1])
    counts = [3, 4, 5]  # sequence: shard 2 rows 0-4, shard 0 rows 0-2, shard 1 rows 0-3
    runs = segments(order, counts, 3, 9)
    assert [(s.shard, s.start, s.stop) for s in runs] == [(2, 3, 5), (0, 0, 3), (1, 0, 1)]


def test_buffer_order_is_a_bounded_permutation():
    rng = np.random.default_rng(0)
    out = buffer_order(500, 16, rng)
    assert sorted(out.tolist()) == list(range(500))
    assert np.all(out < np.arange(500) + 16)  # never more than the buffer ahead
    assert not np.array_equal(out, np.arange(500))
    assert np.array_equal(buffer_order(5, 0, rng), np.arange(5))
    a, b = (buffer_order(100, 8, np.random.default_rng([1, 2])) for _ in range(2))
    assert np.array_equal(a, b)


def test_shard_order_depends_on_seed_and_epoch_only():
    assert np.array_equal(shard_order(20, 0, 1, True), shard_order(20, 0, 1, True))
    assert not np.array_equal(shard_order(20, 0, 1, True), shard_order(20, 0, 2, True))
    assert np.array_equal(shard_order(5, 7, 3, False), np.arange(5))


def test_resume_point_replays_the_dataloader_round_robin():
    # worker 0: batches 3, 3, 1; worker 1: 3, 3 -> order w0 w1 w0 w1 w0
    assert list(round_robin([7, 6], 3, drop_last=False)) == [(0, 3), (1, 3), (0, 3), (1, 3),
                                                             (0, 1)]
    assert resume_point([7, 6], 3, False, 0) == (0, [0, 0])
    assert resume_point([7, 6], 3, False, 9) == (1, [6, 3])
    assert resume_point([7, 6], 3, False, 12) == (0, [6, 6])
    assert resume_point([7, 6], 3, False, 13) == (0, [7, 6])
    assert resume_point([7, 6], 3, True, 12) == (0, [6, 6])
    with pytest.raises(GeoprepError, match="not a batch boundary"):
        resume_point([7, 6], 3, False, 4)


# -- the dataset ---------------------------------------------------------------------
def _epoch(shards, epoch=0, **kwargs) -> list[list[Key]]:
    ds = ShardDataset(shards, "train", **{"batch_size": 3, "seed": 5, **kwargs})
    return _keys(ds.batches(epoch))


@pytest.mark.parametrize("workers", [0, 2])
def test_an_epoch_yields_every_sample_once_and_is_deterministic(shards, workers):
    first = _epoch(shards, num_workers=workers)
    flat = _flat(first)
    assert len(flat) == len(set(flat)) == SAMPLES
    assert first == _epoch(shards, num_workers=workers)
    assert _flat(_epoch(shards, epoch=1, num_workers=workers)) != flat
    assert _flat(_epoch(shards, num_workers=workers, seed=6)) != flat
    unshuffled = _flat(_epoch(shards, num_workers=workers, shuffle=False))
    assert sorted(unshuffled) == sorted(flat) and unshuffled != flat


def test_no_shuffle_single_worker_is_manifest_order(shards):
    from geoprep.shards.reader import iter_records
    expected = [(r["drive"], r["frame"], r["side"]) for r in iter_records(shards)]
    assert _flat(_epoch(shards, shuffle=False)) == expected


@pytest.mark.parametrize("workers", [0, 2])
def test_ranks_split_the_epoch_evenly_and_disjointly(shards, workers):
    per_rank = [_flat(_epoch(shards, num_workers=workers, rank=r, world_size=3))
                for r in range(3)]
    assert [len(r) for r in per_rank] == [SAMPLES // 3] * 3
    union = [k for r in per_rank for k in r]
    assert len(set(union)) == len(union) == 3 * (SAMPLES // 3)
    uneven = [len(_flat(_epoch(shards, rank=r, world_size=3, even=False))) for r in range(3)]
    assert uneven == [6, 5, 5]


def test_drop_last_gives_full_batches(shards):
    ds = ShardDataset(shards, batch_size=3, num_workers=2, drop_last=True)
    batches = _keys(ds.batches(0))
    assert len(batches) == len(ds) == 2 * (8 // 3)
    assert all(len(b) == 3 for b in batches)


def test_hdf5_and_parquet_datasets_give_equal_batches(shards):
    kwargs = {"batch_size": 5, "num_workers": 0, "seed": 9}
    parquet = ShardDataset(shards, fmt="parquet", **kwargs).batches(1)
    hdf5 = ShardDataset(shards, fmt="hdf5", **kwargs).batches(1)
    for a, b in zip(parquet, hdf5, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert (torch.equal(a[key], b[key]) if isinstance(a[key], torch.Tensor)
                    else a[key] == b[key]), key


def test_rank_and_world_size_default_from_torch_distributed(shards, monkeypatch):
    dist = torch.distributed
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    ds = ShardDataset(shards, batch_size=4)
    assert (ds.rank, ds.world_size) == (1, 2) and ds.worker_samples() == [SAMPLES // 2]
    assert ShardDataset(shards, batch_size=4, rank=0, world_size=1).worker_samples() == [SAMPLES]


def test_batches_are_decoded_tensors(shards):
    ds = ShardDataset(shards, batch_size=4, num_workers=0, depth="sparse")
    batch = next(ds.batches(0))
    assert batch["image"].shape == (4, 3, 64, 160) and batch["image"].dtype == torch.uint8
    assert batch["mask"].shape == (4, 64, 160) and batch["K"].shape == (4, 3, 3)
    assert batch["T_prev_cur"].shape == (4, 4, 4) and batch["gravity_cam"].shape == (4, 3)
    assert len(batch["depth_index"]) == 4 and batch["depth_value"][0].dtype == torch.float32


@pytest.mark.parametrize("workers, stop", [(0, 2), (2, 1), (2, 3), (2, 6)])
def test_resume_mid_epoch_gives_the_remaining_order(shards, workers, stop):
    kwargs = {"batch_size": 3, "num_workers": workers, "seed": 3, "shuffle_buffer": 4}
    full = _keys(ShardDataset(shards, "train", **kwargs).batches(2))
    ds = ShardDataset(shards, "train", **kwargs)
    ds.set_epoch(2)
    seen = []
    for batch in ds.loader():
        seen += _keys([batch])
        ds.advance(len(batch["frame"]))
        if len(seen) == stop:
            break
    state = json.loads(json.dumps(ds.state_dict()))  # a checkpoint stores it as JSON
    assert state["epoch"] == 2 and state["position"] == sum(len(b) for b in seen)
    resumed = ShardDataset(shards, "train", **{**kwargs, "seed": 0})
    resumed.load_state_dict(state)
    rest = _keys(resumed.loader())
    assert seen + rest == full
    restored = ShardDataset(shards, "train", **kwargs)
    restored.load_state_dict(state)
    assert _keys(restored.batches(2)) == rest  # start None: from the restored position
    assert _keys(restored.batches(2)) == []  # the epoch is consumed
    again = ShardDataset(shards, "train", **kwargs)
    assert _keys(again.batches(2, start=stop)) == full[stop:]
    assert again.state_dict()["position"] == SAMPLES


def test_resume_refuses_a_state_that_changes_the_order(shards):
    ds = ShardDataset(shards, batch_size=3, num_workers=2)
    state = {**ds.state_dict(), "position": 6}
    with pytest.raises(GeoprepError, match="num_workers 2 \\(now 0\\)"):
        ShardDataset(shards, batch_size=3).load_state_dict(state)
    with pytest.raises(GeoprepError, match="world_size 2 \\(now 1\\)"):
        ds.load_state_dict({**state, "world_size": 2})
    with pytest.raises(GeoprepError, match="not a batch boundary"):
        ds.load_state_dict({**state, "position": 4})
    with pytest.raises(GeoprepError, match="lacks \\['seed'\\]"):
        ds.load_state_dict({k: v for k, v in state.items() if k != "seed"})


def test_a_dataloader_with_other_workers_is_refused(shards):
    ds = ShardDataset(shards, batch_size=3, num_workers=2)
    with pytest.raises(GeoprepError, match="num_workers=0 but the dataset was made with "
                                           "num_workers=2"):
        next(iter(torch.utils.data.DataLoader(ds, batch_size=None)))


def _shard_records(shard, run):
    with ShardReader(shard) as reader:
        yield from reader.iter_records(run.start, run.stop)


def _streamed(stream, order):
    """The records of a sequential stream through a shuffle buffer emitting positions
    ``order``: how the reader read before it computed the order on positions."""
    pending, read = {}, 0
    for position in order:
        while position not in pending:
            pending[read] = next(stream)
            read += 1
        yield pending.pop(int(position))


@pytest.mark.parametrize("seed, epoch, world, rank, workers, buffer, start, fmt", [
    (0, 0, 1, 0, 0, 64, 0, "parquet"), (3, 1, 1, 0, 0, 4, 2, "parquet"),
    (5, 2, 2, 1, 0, 5, 1, "hdf5"), (1, 0, 1, 0, 2, 4, 3, "parquet"),
    (7, 3, 3, 2, 2, 2, 1, "parquet"), (2, 1, 2, 0, 2, 64, 0, "hdf5"),
])
def test_records_read_by_position_are_the_streaming_shuffle(shards, seed, epoch, world, rank,
                                                            workers, buffer, start, fmt):
    """Records fetched block by block as the position order needs them: the same batches
    as streaming every worker's records through its shuffle buffer, for seeds, epochs,
    ranks, workers, buffers, resume points and both formats."""
    kwargs = {"batch_size": 2, "num_workers": workers, "seed": seed, "shuffle_buffer": buffer,
              "rank": rank, "world_size": world, "fmt": fmt}
    ds = ShardDataset(shards, **kwargs)
    got = _keys(ds.batches(epoch, start=start))
    ds.set_epoch(epoch)
    streams = []
    for worker in range(max(1, workers)):
        runs, order = ds._plan(worker)
        records = (r for run in runs for r in _shard_records(ds.shards[run.shard], run))
        streams.append(_streamed(records, order))
    expected = [[(r["drive"], r["frame"], r["side"]) for r in itertools.islice(streams[w], n)]
                for w, n in round_robin(ds.worker_samples(), 2, False)]
    assert got == expected[start:] and len(_flat(expected)) == sum(ds.worker_samples())


def test_the_first_batch_reads_only_the_blocks_of_its_records(shards, monkeypatch):
    """With the order computed on positions, the first batch waits only for the blocks
    (here one per shard) its own records are in, plus those read ahead - not for every
    block up to its furthest record, as a stream through the shuffle buffer would."""
    reads = []
    read_span = ShardReader.read_span

    def counted(self, *args, **kwargs):
        reads.append(self.shard.uri)
        return read_span(self, *args, **kwargs)

    monkeypatch.setattr(ShardReader, "read_span", counted)
    ds = ShardDataset(shards, batch_size=2, seed=1, shuffle_buffer=16)
    runs, order = ds._plan(0)
    batches = iter(ds.loader())
    next(batches)
    starts = np.cumsum([0] + [r.stop - r.start for r in runs])
    own = {int(np.searchsorted(starts, p, "right")) - 1 for p in order[:2]}
    streamed = int(np.searchsorted(starts, max(order[:2]), "right"))  # runs up to the furthest
    assert len(set(reads)) <= len(own) + READ_AHEAD < streamed
    # local Parquet is memory-mapped and read in the caller, nothing ahead: exactly its own
    assert len(set(reads)) == len(own)


def test_reading_batches_imports_neither_pandas_nor_pyarrow_compute(shards):
    """Each DataLoader worker of each epoch is a fresh fork: a module the reader imports
    on first use costs every worker that import (pandas with pyarrow.compute: ~0.26 s of
    CPU each, on this machine)."""
    code = ("import sys\nfrom geoprep.shards.dataset import ShardDataset\n"
            f"for depth in ('dense', 'sparse'):\n"
            f"    for fmt in ('parquet', 'hdf5'):\n"
            f"        ds = ShardDataset({str(shards)!r}, batch_size=4, fmt=fmt, depth=depth)\n"
            "        assert sum(len(b['frame']) for b in ds.batches(0)) > 0\n"
            "print(sorted(m for m in ('pandas', 'pyarrow.compute') if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert run.stdout.strip() == "[]"
