"""Stage ``geoprep verify <workdir>/shards``: re-check every shard the manifest lists.

For each file: it exists, its size and checksum (BLAKE3 or sha256, as its entry says;
manifests of version 1 and 2) equal the manifest's, its schema and version match
``schemas/shard_record.json``, its record count is the manifest's, and every record
decodes (images and mask to their stated sizes, depth indices inside the
native image and ascending, one value each). Problems are listed with shard and record.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geoprep.errors import GeoprepError
from geoprep.shards.codec import decode_image, decode_mask
from geoprep.shards.formats import read_hdf5_table
from geoprep.io.confine import inside
from geoprep.io.digest import file_digest
from geoprep.shards.manifest import MANIFEST, entry_digest, read_manifest
from geoprep.shards.schema import IMAGE_FIELDS, Codec, validate_table


@dataclass
class VerifyReport:
    """Outcome of a verification: files and records checked, and every problem."""

    folder: Path
    files: int = 0
    records: int = 0
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems


def read_shard(path: Path, fmt: str | None = None) -> pa.Table:
    """The table of a Parquet or HDF5 shard (schema-checked); ``fmt`` (the manifest's
    ``parquet``/``hdf5``) decides the reader, else the suffix does."""
    hdf5 = fmt == "hdf5" if fmt else path.suffix == ".h5"
    table = read_hdf5_table(path) if hdf5 else pq.read_table(path)
    validate_table(table, path)
    return table


def record_problems(record: dict, codec: Codec, where: str) -> list[str]:
    """What is wrong with one decoded record (empty list: it is sound)."""
    problems = []
    size = tuple(record["image_size"])
    for name in IMAGE_FIELDS:
        if record[name] is not None:
            try:
                decode_image(record[name]["bytes"], codec, size, where)
            except GeoprepError as error:
                problems.append(f"{where}: field {name}: {error.reason}")
    try:
        decode_mask(record["mask"]["bytes"], size, where)
    except GeoprepError as error:
        problems.append(f"{where}: field mask: {error.reason}")
    index = np.asarray(record["depth_index"], dtype=np.int64)
    width, height = record["depth_size"]
    if len(index) != len(record["depth_value"]):
        problems.append(f"{where}: depth_index and depth_value lengths differ")
    elif index.size and (index.max() >= width * height or (np.diff(index) <= 0).any()):
        problems.append(f"{where}: depth_index outside {width}x{height} or not ascending")
    return problems


def _check_file(folder: Path, entry: dict, codec: Codec) -> tuple[int, list[str]]:
    try:
        path = inside(folder, entry["file"], "shard file", folder / MANIFEST)
    except GeoprepError as error:
        return 0, [f"{entry['file']}: {error.reason}"]
    if not path.is_file():
        return 0, [f"{entry['file']}: listed in the manifest but missing"]
    if path.stat().st_size != entry["bytes"]:
        return 0, [f"{entry['file']}: {path.stat().st_size} bytes, manifest says "
                   f"{entry['bytes']} (truncated or replaced)"]
    algorithm, digest = entry_digest(entry)
    if file_digest(path, algorithm) != digest:
        problems = [f"{entry['file']}: {algorithm} differs from the manifest (corrupted)"]
    else:
        problems = []
    try:
        table = read_shard(path, entry["format"])
    except (GeoprepError, OSError, pa.ArrowException) as error:
        return 0, problems + [f"{entry['file']}: unreadable as {entry['format']}: {error}"]
    if table.num_rows != entry["samples"]:
        problems.append(f"{entry['file']}: {table.num_rows} records, manifest says "
                        f"{entry['samples']}")
    for i, record in enumerate(table.to_pylist()):
        where = f"{entry['file']} record {i} ({record['drive']} {record['frame']} " \
                f"{record['side']})"
        problems += record_problems(record, codec, where)
    return table.num_rows, problems


def run_verify(folder: Path) -> VerifyReport:
    """Verify every shard of the manifest in ``folder``.

    Raises:
        GeoprepError: no or invalid manifest (shard problems are returned, not raised).
    """
    started = time.perf_counter()
    manifest = read_manifest(folder)
    report = VerifyReport(folder=folder)
    for split in sorted(manifest["splits"]):
        for entry in manifest["splits"][split]["shards"]:
            records, problems = _check_file(folder, entry, manifest["image_codec"])
            report.files += 1
            report.records += records
            report.problems += problems
    report.seconds = time.perf_counter() - started
    return report


def format_report(report: VerifyReport) -> str:
    """A one-screen summary: OK, or every problem."""
    head = (f"verify: {report.files} file(s), {report.records} record(s) in "
            f"{report.seconds:.1f} s -> {report.folder}")
    if report.ok:
        return head + "\n  OK: checksums, schema and every record decode"
    return "\n".join([head, f"  {len(report.problems)} problem(s):"]
                     + [f"    {p}" for p in report.problems])


def report_json(report: VerifyReport) -> str:
    """The report as one JSON object: ok, folder, files, records, problems, seconds."""
    return json.dumps({"ok": report.ok, **asdict(report), "folder": str(report.folder)},
                      sort_keys=True)
