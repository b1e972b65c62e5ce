"""Atomic file writes: write to a temporary sibling, fsync, then rename over the target.

A reader never sees a half-written file, and an interrupted writer leaves the old
file (or none) in place, never a truncated one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(target: str | Path, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    The caller writes the whole file to the yielded path (for libraries that want a
    filename, e.g. pyarrow or cv2). On an exception the temporary file is removed and
    ``target`` is untouched. ``durable``: fsync the file before the rename, so that it
    survives a power loss too (a process kill needs no fsync); leave it False only for
    files whose loss or truncation their reader detects and recovers from.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if durable:
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp_path, 0o644)
        os.replace(tmp_path, target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def atomic_write_bytes(target: str | Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``target`` atomically (``durable`` as :func:`atomic_path`)."""
    with atomic_path(target, durable) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(target: str | Path, text: str, durable: bool = True) -> None:
    """Write UTF-8 ``text`` to ``target`` atomically (``durable`` as :func:`atomic_path`)."""
    atomic_write_bytes(target, text.encode("utf-8"), durable)
