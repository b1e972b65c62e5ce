"""File checksums: BLAKE3 (the shard manifest's default) or sha256.

BLAKE3 (the ``blake3`` package, Rust with SIMD) is a cryptographic 256-bit hash like
sha256, at ~5.6x its speed on this project's VM (2.1 against 0.38 GB/s on one core at
load 5; see ``benchmarks/bench_build_shards.py``); sha256 stays available where a
provenance tool expects it. Both are hex digests of 64 lower-case digits.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import blake3

Hash = Literal["blake3", "sha256"]
HASHES: tuple[str, ...] = ("blake3", "sha256")
DEFAULT_HASH: Hash = "blake3"
_CONSTRUCTORS: dict[str, Callable] = {"blake3": blake3.blake3, "sha256": hashlib.sha256}


def hasher(algorithm: Hash):
    """A new incremental hash object (``update``, ``hexdigest``) of ``algorithm``.

    Raises:
        ValueError: an algorithm not in :data:`HASHES`.
    """
    if algorithm not in _CONSTRUCTORS:
        raise ValueError(f"unknown hash {algorithm!r}: one of {', '.join(HASHES)}")
    return _CONSTRUCTORS[algorithm]()


def file_digest(path: str | Path, algorithm: Hash) -> str:
    """Hex digest of a file (``hashlib.file_digest``: one reused buffer)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, lambda: hasher(algorithm)).hexdigest()
