"""Atomic file writes: write to a temporary sibling, fsync, then rename over the target.

A reader never sees a half-written file, and an interrupted writer leaves the old
file (or none) in place, never a truncated one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from geoprep.errors import GeoprepError


@contextlib.contextmanager
def atomic_path(target: str | Path, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    The caller writes the whole file to the yielded path (for libraries that want a
    filename, e.g. pyarrow or cv2). On an exception the temporary file is removed and
    ``target`` is untouched. ``durable``: fsync the file before the rename, so that it
    survives a power loss too (a process kill needs no fsync); leave it False only for
    files whose loss or truncation their reader detects and recovers from.

    Raises:
        GeoprepError: the storage failed (disk full, quota, read-only; names ``target``).
    """
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        _raise_storage_error(exc, target)
        raise
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if durable:
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp_path, 0o644)
        os.replace(tmp_path, target)
    except OSError as exc:
        tmp_path.unlink(missing_ok=True)
        _raise_storage_error(exc, target)
        raise
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS})
"""Write failures that are the storage's, not the data's: disk full, quota, file too
large, read-only filesystem."""


def storage_errno(exc: BaseException) -> int | None:
    """The :data:`STORAGE_ERRNOS` code of ``exc``, also where a library (pyarrow, h5py)
    reports it only in its message; None for any other error."""
    if not isinstance(exc, OSError):
        return None
    if exc.errno in STORAGE_ERRNOS:
        return exc.errno
    text = str(exc)
    return next((code for code in sorted(STORAGE_ERRNOS) if os.strerror(code) in text), None)


def _raise_storage_error(exc: OSError, target: Path) -> None:
    """Raise a one-line GeoprepError naming ``target`` if ``exc`` is a storage failure."""
    code = storage_errno(exc)
    if code is not None:
        raise GeoprepError(f"cannot write: {os.strerror(code).lower()} (free space or use "
                           "another --workdir, then re-run)", target) from None


def atomic_write_bytes(target: str | Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``target`` atomically (``durable`` as :func:`atomic_path`)."""
    with atomic_path(target, durable) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(target: str | Path, text: str, durable: bool = True) -> None:
    """Write UTF-8 ``text`` to ``target`` atomically (``durable`` as :func:`atomic_path`)."""
    atomic_write_bytes(target, text.encode("utf-8"), durable)
