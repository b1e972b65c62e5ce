"""Shards as runner tasks: a group of consecutive shards is one task (:func:`group_task`),
which reads each scan once for all its samples in the group, and each image once while
it is held (:class:`~geoprep.shards.records.StoredImages`); each shard's records are
built in batches and streamed into the Parquet and/or HDF5 file under a temporary name,
renamed when complete, and then its ``.done`` completion record (checksums, skipped
samples) is written, which lets a re-run skip the shard.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError, Policy, Skipped
from geoprep.io.atomic import atomic_path
from geoprep.io.digest import DEFAULT_HASH, Hash
from geoprep.runner import Task, TaskRecords, TaskResult
from geoprep.shards.formats import SUFFIX, Format, Hdf5Shard, ParquetShard
from geoprep.shards.records import (
    Encoding,
    SampleJob,
    ScanDepths,
    StoredImages,
    build_record,
)
from geoprep.shards.schema import Mode, record_schema
from geoprep.shards.table import records_table

WRITERS = {"parquet": ParquetShard, "hdf5": Hdf5Shard}
DONE_DIR = ".done"
GROUP_SAMPLES = 256
"""Samples a group of shards (one task) aims at: the two sides of a frame lie about as
many samples apart as the build has drives (the interleaving), so a group this long
reads and compensates most scans once for both sides (and reads an image once for its
up to four samples, ~4x the drives apart, within the images' budget)."""


@dataclass(frozen=True)
class ShardJob:
    """Everything to write one shard (picklable).

    Attributes:
        folder: the shards folder (``<workdir>/shards``); files go to
            ``<folder>/<split>/<name><suffix>``.
        fingerprint: hash of the build's plan; a ``.done`` record with another one is
            stale.
        batch_rows: samples per window: a window's records make one Parquet row group /
            HDF5 write (this bounds memory), and its scans are read once for all
            their cameras.
        hash: the checksum its manifest entries carry (:mod:`geoprep.io.digest`); not
            part of ``fingerprint`` (it does not change the shard's bytes), but a
            ``.done`` record with another one is not reused.
    """

    folder: str
    split: str
    name: str
    samples: tuple[SampleJob, ...]
    formats: tuple[Format, ...]
    encoding: Encoding
    mode: Mode
    batch_rows: int
    fingerprint: str
    hash: Hash = DEFAULT_HASH

    def file(self, fmt: Format) -> Path:
        return Path(self.folder) / self.split / f"{self.name}{SUFFIX[fmt]}"

    @property
    def done_path(self) -> Path:
        return Path(self.folder) / DONE_DIR / f"{self.name}.json"


def shard_task(job: ShardJob, policy: Policy, depths: ScanDepths | None = None,
               offset: int = 0, images: StoredImages | None = None) -> dict:
    """Write one shard atomically; bad samples go to ``policy``.

    ``depths``: the ground truth of a group of shards whose samples from ``offset`` on
    are this shard's (default: of this shard alone); ``images``: their image bytes
    (default: this shard's).

    Returns:
        ``{"split", "name", "files": [manifest entries], "samples": n}``.
    """
    if depths is None:
        depths, offset = ScanDepths(job.samples), 0
    if images is None:
        images = StoredImages(job.samples, job.encoding)
    schema = record_schema(job.encoding.codec, job.mode)
    count = 0
    with contextlib.ExitStack() as stack:
        paths = [stack.enter_context(atomic_path(job.file(fmt))) for fmt in job.formats]
        writers = [WRITERS[fmt](path, schema, job.hash)
                   for fmt, path in zip(job.formats, paths)]
        for start in range(0, len(job.samples), job.batch_rows):
            window = job.samples[start:start + job.batch_rows]
            batch: list[dict] = []
            first = offset + start
            for sample, depth in zip(window, depths.window(first, first + len(window))):
                try:
                    if isinstance(depth, GeoprepError):
                        raise depth
                    batch.append(build_record(sample, job.encoding, depth, images))
                except GeoprepError as error:  # under fail: the temp files are removed
                    policy.reject(error, job.split, f"{sample.date}/{sample.drive} "
                                  f"{sample.frame:010d} {sample.side}")
            if batch:
                table = records_table(batch, schema, job.file(job.formats[0]))
                for writer in writers:
                    writer.write(table)
                count += len(batch)
        digests = [writer.close() for writer in writers]  # then fsync and rename
    folder = Path(job.folder)
    files = [{"file": job.file(fmt).relative_to(folder).as_posix(), "format": fmt,
              "samples": count, "bytes": job.file(fmt).stat().st_size, job.hash: digest}
             for fmt, digest in zip(job.formats, digests)]
    return {"split": job.split, "name": job.name, "files": files, "samples": count}


def shard_as_task(job: ShardJob) -> Task:
    """The runner task of one shard (its key names its ``.done`` record)."""
    return Task(key=job.name, units=len(job.samples), payload=job, fingerprint=job.fingerprint)


@dataclass(frozen=True)
class ShardGroup:
    """Consecutive shards written by one task (picklable), so that a scan used by
    samples of several of them is read and compensated once."""

    jobs: tuple[ShardJob, ...]

    @property
    def key(self) -> str:
        return self.jobs[0].name if len(self.jobs) == 1 else \
            f"{self.jobs[0].name}..{self.jobs[-1].name}"


def group_shards(jobs: list[ShardJob], processes: int) -> list[ShardGroup]:
    """``jobs`` in plan order as groups of consecutive shards of at most about
    :data:`GROUP_SAMPLES` samples, but at least two groups per process while there are
    enough shards (so the pool stays busy). Each group ends, among the shard boundaries
    from half its size to its size, at one that the fewest scans straddle (a frame's two
    sides lie about as many samples apart as the build has drives; a scan straddling two
    groups is read and compensated in each)."""
    if not jobs:
        return []
    samples = sum(len(j.samples) for j in jobs)
    per_shard = max(1, samples // len(jobs))
    size = max(1, min(-(-GROUP_SAMPLES // per_shard), len(jobs) // (2 * max(1, processes))))
    shared = _straddling_scans(jobs)
    cuts, start = [0], 0
    while len(jobs) - start > size:
        window = range(start + max(1, size // 2), start + size + 1)
        start = min(window, key=lambda cut: (shared[cut], -cut))
        cuts.append(start)
    cuts.append(len(jobs))
    return [ShardGroup(tuple(jobs[a:b])) for a, b in zip(cuts, cuts[1:])]


def _straddling_scans(jobs: list[ShardJob]) -> np.ndarray:
    """(len(jobs) + 1,) int: at each shard boundary (before ``jobs[i]``), how many scans
    are used by samples on both sides."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    for i, job in enumerate(jobs):
        for sample in job.samples:
            first.setdefault(sample.scan.path, i)
            last[sample.scan.path] = i
    change = np.zeros(len(jobs) + 2, dtype=np.int64)
    for path, i in first.items():  # straddles the boundaries first + 1 .. last
        change[i + 1] += 1
        change[last[path] + 1] -= 1
    return np.cumsum(change)[:len(jobs) + 1]


def group_task(group: ShardGroup, policy: Policy) -> dict:
    """Write the shards of ``group`` in order (runner task), each atomically and then its
    ``.done`` completion record, as the runner writes a task's (a shard finished before a
    failure later in the group is kept and reused by a re-run); bad samples go to a
    policy of each shard's own.

    Returns:
        ``{"shards": [{"value": shard_task's value, "skipped": [skip JSON]}]}``.
    """
    samples = [s for job in group.jobs for s in job.samples]
    depths, images = ScanDepths(samples), StoredImages(samples, group.jobs[0].encoding)
    out, offset = [], 0
    for job in group.jobs:
        own = Policy(policy.on_error)
        value = shard_task(job, own, depths, offset, images)
        offset += len(job.samples)
        task = shard_as_task(job)
        shard_records(Path(job.folder)).save(
            task, TaskResult(task.key, task.units, value, tuple(own.skipped)))
        out.append({"value": value, "skipped": [s.to_json() for s in own.skipped]})
    return {"shards": out}


def shard_results(group: ShardGroup, result: dict) -> list[TaskResult]:
    """The per-shard results of a :func:`group_task` value."""
    return [TaskResult(job.name, len(job.samples), one["value"],
                       tuple(Skipped(**s) for s in one["skipped"]))
            for job, one in zip(group.jobs, result["shards"])]


def files_intact(task: Task, record: dict) -> bool:
    """Whether the files a shard's ``.done`` record lists exist with their sizes and
    carry the checksum the job asks for."""
    folder = Path(task.payload.folder)
    return all((folder / f["file"]).is_file() and (folder / f["file"]).stat().st_size
               == f["bytes"] and task.payload.hash in f for f in record.get("files", []))


def shard_records(folder: Path) -> TaskRecords:
    """The shards' completion records, ``<folder>/.done/<name>.json``."""
    return TaskRecords(folder / DONE_DIR, valid=files_intact)
