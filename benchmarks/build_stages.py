"""Per-stage milliseconds per sample of a build-shards run, measured on the real code path.

:func:`stage_timings` wraps the functions the shard worker calls (names looked up where
they are used) with a timer, writes every shard of a plan inline in this process, and
returns the time spent in each per sample. Indented stages run inside the one above.
"""

from __future__ import annotations

import contextlib
import importlib
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from geoprep.shards.allocator import reuse_freed_memory
from geoprep.errors import Policy
from geoprep.shards.shard_job import ShardJob, group_shards, group_task

STAGES: tuple[tuple[str, str, str], ...] = (
    ("depth (ScanDepths.window)", "geoprep.shards.records", "ScanDepths.window"),
    ("  depth PNG read (cv2)", "cv2", "imread"),
    ("  scan read", "geoprep.shards.records", "load_velodyne"),
    ("  scan_depths_points", "geoprep.shards.records", "scan_depths_points"),
    ("    frustum mask", "geoprep.geometry.scan_depth", "frustum_mask"),
    ("    motion compensation", "geoprep.geometry.scan_depth", "compensate"),
    ("    projection + nearest", "geoprep.geometry.scan_depth", "sparse_depth_points"),
    ("record (build_record)", "geoprep.shards.shard_job", "build_record"),
    ("  images: read + check", "geoprep.shards.records", "stored_image"),
    ("  mask: read + check", "geoprep.shards.records", "stored_mask"),
    ("    PNG structure + CRC", "geoprep.io.png_check", "check_png"),
    ("Arrow table", "geoprep.shards.shard_job", "records_table"),
    ("Parquet write", "geoprep.shards.formats", "ParquetShard.write"),
    ("Parquet close", "geoprep.shards.formats", "ParquetShard.close"),
    ("  file: hash + copy", "geoprep.io.writeback", "WritebackFile.write"),
    ("fsync (shard)", "os", "fsync"),
)
"""(label, module, attribute) of each timed stage; ``Class.method`` for methods."""


def _clock() -> np.ndarray:
    """(wall, CPU of this thread) seconds."""
    return np.array([time.perf_counter(), time.thread_time()])


def _timed(fn: Callable, totals: dict[str, np.ndarray], label: str) -> Callable:
    def wrapper(*args, **kwargs):
        start = _clock()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[label] += _clock() - start
    return wrapper


@contextlib.contextmanager
def _instrumented(totals: dict[str, np.ndarray]) -> Iterator[None]:
    """Replace every stage's function by its timed wrapper; restore them on exit."""
    restore = []
    for label, module, attr in STAGES:
        owner = importlib.import_module(module)
        *path, name = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        original = getattr(owner, name)
        restore.append((owner, name, original))
        setattr(owner, name, _timed(original, totals, label))
    try:
        yield
    finally:
        for owner, name, original in reversed(restore):
            setattr(owner, name, original)


def stage_timings(shards: list[ShardJob]) -> dict[str, np.ndarray]:
    """(wall, CPU) ms per sample of each stage, plus ``total`` (all of the inline writes),
    for writing ``shards`` afresh (their folder is emptied first), in the groups an
    inline build writes them in (each scan read once per group)."""
    for folder in {Path(job.folder) for job in shards}:
        shutil.rmtree(folder, ignore_errors=True)
    reuse_freed_memory()  # as the build does inline and in its pool workers
    totals = {label: np.zeros(2) for label, _, _ in STAGES}
    samples = sum(len(job.samples) for job in shards)
    with _instrumented(totals):
        start = np.array([time.perf_counter(), time.process_time()])  # CPU of all threads
        for group in group_shards(shards, processes=1):
            group_task(group, Policy("fail"))
        totals["total"] = np.array([time.perf_counter(), time.process_time()]) - start
    return {label: 1e3 * seconds / samples for label, seconds in totals.items()}

