"""One shard as one task: build its records in batches, stream them into the Parquet
and/or HDF5 file under a temporary name, rename when complete, then write a small
``.done`` record (checksums, skipped samples) that lets a re-run skip the shard.

The unit of parallel work for the process pool and for Dask workers alike.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from geoprep.errors import GeoprepError, OnError
from geoprep.io.atomic import atomic_path, atomic_write_text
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
    """

    folder: str
    split: str
    name: str
    samples: tuple[SampleJob, ...]
    formats: tuple[Format, ...]
    encoding: Encoding
    mode: Mode
    on_error: OnError
    batch_rows: int
    fingerprint: str

    def file(self, fmt: Format) -> Path:
        return Path(self.folder) / self.split / f"{self.name}{SUFFIX[fmt]}"

    @property
    def done_path(self) -> Path:
        return Path(self.folder) / DONE_DIR / f"{self.name}.json"


@dataclass(frozen=True)
class SkippedSample:
    """A sample left out of its shard, or (under ``fail``) the error that stopped it."""

    split: str
    sample: str
    path: str
    line: int | None
    reason: str


@dataclass(frozen=True)
class ShardResult:
    """What a shard task wrote (``files``: dicts as in the manifest) or why it stopped."""

    split: str
    name: str
    files: tuple[dict, ...] = ()
    samples: int = 0
    skipped: tuple[SkippedSample, ...] = ()
    error: SkippedSample | None = None
    reused: bool = False

    def to_json(self) -> dict:
        return {"split": self.split, "name": self.name, "files": list(self.files),
                "samples": self.samples, "skipped": [asdict(s) for s in self.skipped]}


def _skipped(job: SampleJob, error: GeoprepError) -> SkippedSample:
    sample = f"{job.date}/{job.drive} {job.frame:010d} {job.side}"
    return SkippedSample(split=job.split, sample=sample, path=str(error.path), line=error.line,
                         reason=error.reason)


class _Stop(Exception):
    """A sample failed under ``fail``: abandon the shard (its temp files are removed)."""

    def __init__(self, skipped: SkippedSample):
        self.skipped = skipped


def finished(job: ShardJob) -> ShardResult | None:
    """The result of an earlier run of ``job`` if its files and ``.done`` record match."""
    try:
        done = json.loads(job.done_path.read_text(encoding="utf-8"))
    except (FileNotFoundError, ValueError):  # ValueError: not UTF-8 or not JSON
        return None
    if not isinstance(done, dict) or done.get("fingerprint") != job.fingerprint:
        return None
    folder = Path(job.folder)
    if not all((folder / f["file"]).is_file() and (folder / f["file"]).stat().st_size
               == f["bytes"] for f in done["files"]):
        return None
    return ShardResult(split=job.split, name=job.name, files=tuple(done["files"]),
                       samples=done["samples"],
                       skipped=tuple(SkippedSample(**s) for s in done["skipped"]), reused=True)


def write_shard(job: ShardJob) -> ShardResult:
    """Write one shard (worker entry): reuse a finished one, else build it atomically."""
    previous = finished(job)
    if previous is not None:
        return previous
    schema = record_schema(job.encoding.codec, job.mode)
    skipped: list[SkippedSample] = []
    count = 0
    try:
        with contextlib.ExitStack() as stack:
            paths = [stack.enter_context(atomic_path(job.file(fmt))) for fmt in job.formats]
            writers = [WRITERS[fmt](path, schema) for fmt, path in zip(job.formats, paths)]
            for start in range(0, len(job.samples), job.batch_rows):
                window = job.samples[start:start + job.batch_rows]
                batch: list[dict] = []
                stored: dict[str, bytes] = {}  # image bytes of the window, by source path
                for sample, depth in zip(window, window_depths(window)):
                    try:
                        if isinstance(depth, GeoprepError):
                            raise depth
                        batch.append(build_record(sample, job.encoding, depth, stored))
                    except GeoprepError as error:
                        if job.on_error == "fail":
                            raise _Stop(_skipped(sample, error)) from None
                        skipped.append(_skipped(sample, error))
                if batch:
                    table = records_table(batch, schema, job.file(job.formats[0]))
                    for writer in writers:
                        writer.write(table)
                    count += len(batch)
            digests = [writer.close() for writer in writers]  # then fsync and rename
    except _Stop as stop:
        return ShardResult(split=job.split, name=job.name, error=stop.skipped)
    folder = Path(job.folder)
    files = tuple({"file": job.file(fmt).relative_to(folder).as_posix(), "format": fmt,
                   "samples": count, "bytes": job.file(fmt).stat().st_size,
                   "sha256": digest} for fmt, digest in zip(job.formats, digests))
    result = ShardResult(split=job.split, name=job.name, files=files, samples=count,
                         skipped=tuple(skipped))
    # not fsynced: a .done lost or emptied by a power loss reads as unfinished (the shard
    # is rebuilt), and the shard itself was fsynced before its rename
    atomic_write_text(job.done_path, json.dumps({**result.to_json(),
                                                 "fingerprint": job.fingerprint},
                                                indent=1, sort_keys=True) + "\n",
                      durable=False)
    return result
