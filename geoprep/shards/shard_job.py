"""One shard as one runner task: build its records in batches, stream them into the
Parquet and/or HDF5 file under a temporary name and rename when complete; the runner
then writes its ``.done`` completion record (checksums, skipped samples), which lets a
re-run skip the shard.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from geoprep.errors import GeoprepError, Policy
from geoprep.io.atomic import atomic_path
from geoprep.io.digest import DEFAULT_HASH, Hash
from geoprep.runner import Task, TaskRecords
from geoprep.shards.formats import SUFFIX, Format, Hdf5Shard, ParquetShard
from geoprep.shards.records import Encoding, SampleJob, build_record, window_depths
from geoprep.shards.schema import Mode, record_schema
from geoprep.shards.table import records_table

WRITERS = {"parquet": ParquetShard, "hdf5": Hdf5Shard}
DONE_DIR = ".done"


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


def shard_task(job: ShardJob, policy: Policy) -> dict:
    """Write one shard atomically (runner task; its ``.done`` completion record is the
    runner's); bad samples go to ``policy``.

    Returns:
        ``{"split", "name", "files": [manifest entries], "samples": n}``.
    """
    schema = record_schema(job.encoding.codec, job.mode)
    count = 0
    with contextlib.ExitStack() as stack:
        paths = [stack.enter_context(atomic_path(job.file(fmt))) for fmt in job.formats]
        writers = [WRITERS[fmt](path, schema, job.hash)
                   for fmt, path in zip(job.formats, paths)]
        for start in range(0, len(job.samples), job.batch_rows):
            window = job.samples[start:start + job.batch_rows]
            batch: list[dict] = []
            stored: dict[str, bytes] = {}  # image bytes of the window, by source path
            for sample, depth in zip(window, window_depths(window)):
                try:
                    if isinstance(depth, GeoprepError):
                        raise depth
                    batch.append(build_record(sample, job.encoding, depth, stored))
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


def files_intact(task: Task, record: dict) -> bool:
    """Whether the files a shard's ``.done`` record lists exist with their sizes and
    carry the checksum the job asks for."""
    folder = Path(task.payload.folder)
    return all((folder / f["file"]).is_file() and (folder / f["file"]).stat().st_size
               == f["bytes"] and task.payload.hash in f for f in record.get("files", []))


def shard_records(folder: Path) -> TaskRecords:
    """The shards' completion records, ``<folder>/.done/<name>.json``."""
    return TaskRecords(folder / DONE_DIR, valid=files_intact)
