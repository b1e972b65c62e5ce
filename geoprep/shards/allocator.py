"""Keep freed memory in the process for reuse, for the shard workers (glibc only).

A shard worker allocates and frees the same few MB per sample (a 2 MB scan, its (N, 4)
distances to the view's planes, image bytes). With glibc's defaults, blocks above the dynamic mmap
threshold are fresh mappings and the heap top is trimmed back to the OS, so each
sample page-faults its buffers in again: on the project's 2-core VM this cost ~2 ms of
the ~7 ms a record takes (frustum mask 1.6 -> 0.8 ms, scan read 1.0 -> 0.5 ms; see
``benchmarks/bench_build_shards.py``). Raising both thresholds makes freed blocks
reused instead. Peak RSS stays set by the working set (freed memory is reused, not
added to). Elsewhere (musl, macOS, Windows) this is a no-op.

Arrow's buffers (Parquet pages above all) come from pyarrow's C++ default pool, which it
picks once, from ``ARROW_DEFAULT_MEMORY_POOL``, when it first allocates. Its default,
mimalloc, kept more memory with every shard a build wrote: peak RSS 190 -> 222 MB from 6
to 60 frames, against 171 -> 178 MB on the system allocator
(``benchmarks/bench_build_rss.py``). :func:`arrow_on_system_allocator` picks the latter.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
"""``mallopt`` parameters from glibc's ``malloc.h``."""
MMAP_THRESHOLD = 64 << 20
TRIM_THRESHOLD = 128 << 20


def reuse_freed_memory() -> bool:
    """Set glibc's mmap threshold to 64 MiB and its trim threshold to 128 MiB in this
    process; True if applied (False where ``mallopt`` is unavailable)."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
        bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))


ARROW_POOL_VARIABLE = "ARROW_DEFAULT_MEMORY_POOL"


def arrow_on_system_allocator() -> None:
    """Make the system allocator pyarrow's default memory pool unless the environment
    already names one; it takes effect only before pyarrow's first allocation (the
    command line calls it before importing the stages)."""
    os.environ.setdefault(ARROW_POOL_VARIABLE, "system")
