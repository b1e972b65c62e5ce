"""A write-only file that checksums what it writes and starts its disk write-back early.

Writing a large file and then fsyncing it leaves the disk idle while the file is
produced and the writer idle while the disk catches up. :class:`WritebackFile` starts a
background ``fdatasync`` every :data:`WRITEBACK_BYTES`, so the disk writes while the
producer (the Parquet encoder) still works, and a final fsync waits only for the tail.
"""

from __future__ import annotations

import io
import os
import threading
from pathlib import Path

from geoprep.io.digest import Hash, hasher

WRITEBACK_BYTES = 4 << 20
"""Bytes written between two background ``fdatasync`` calls."""

_sync_data = getattr(os, "fdatasync", os.fsync)  # macOS has no fdatasync


def _start_writeback(fd: int) -> None:
    """Write back ``fd``'s dirty pages (background thread). An error is left to the
    final fsync, which raises it in the writer's thread (a file system that cannot
    sync at all fails there)."""
    try:
        _sync_data(fd)
    except OSError:
        pass


class WritebackFile(io.RawIOBase):
    """A new file at ``path``, written front to back (a sink for ``pyarrow.parquet``).

    Every ``WRITEBACK_BYTES`` written, a daemon thread ``fdatasync``s what is there,
    unless the previous one still runs; :meth:`close` waits for it. Durability still
    needs an fsync after the last write (:func:`geoprep.io.atomic.atomic_path` does it).
    ``algorithm``: keep the digest (:mod:`geoprep.io.digest`) of everything written
    (:meth:`hexdigest`), so the file need not be read back to checksum it.
    """

    def __init__(self, path: str | Path, algorithm: Hash | None = None):
        super().__init__()
        self._file = open(path, "wb")  # buffered: a write writes all its bytes, or raises
        self._hash = hasher(algorithm) if algorithm else None
        self._unsynced = 0
        self._writeback: threading.Thread | None = None

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._file.fileno()

    def write(self, data) -> int:
        if self._hash is not None:
            self._hash.update(data)
        written = self._file.write(data)
        self._unsynced += written
        if self._unsynced >= WRITEBACK_BYTES and not (self._writeback
                                                      and self._writeback.is_alive()):
            self._unsynced = 0
            self._file.flush()
            self._writeback = threading.Thread(target=_start_writeback, args=(self.fileno(),),
                                               daemon=True)
            self._writeback.start()
        return written

    def flush(self) -> None:
        if not self._file.closed:  # IOBase.close flushes after the file is closed
            self._file.flush()

    def close(self) -> None:
        if self.closed:
            return
        if self._writeback is not None:
            self._writeback.join()
        self._file.close()
        super().close()

    def hexdigest(self) -> str:
        """Hex digest of every byte written (the file's, once closed)."""
        if self._hash is None:
            raise ValueError("WritebackFile opened without a hash algorithm")
        return self._hash.hexdigest()
