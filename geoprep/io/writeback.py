"""A write-only file that checksums what it writes and writes it to the disk as it goes.

Writing a large file through the page cache costs the kernel more CPU than producing
it: the copy into the cache, page allocation (reclaiming old pages once the cache is
full) and the write-back, 1-2.5 ms of CPU a MB on the project's 2-core VM (13 MB files,
write + fdatasync) against 0.2-0.3 ms with direct I/O. :class:`WritebackFile` gathers
what it is given in page-aligned buffers of :data:`WRITE_BYTES` and hands each full one
to a background thread that writes it with ``O_DIRECT`` (the disk reads it from the
buffer: no copy, no page cache), while the producer (the Parquet encoder) fills the
other buffer. The last partial block goes through the page cache.

Where the file system refuses direct I/O (tmpfs, some FUSE and network file systems) or
the platform lacks it (macOS), each full buffer is written through the page cache and
its ``fdatasync`` started in the same background thread, so the disk still writes
while the file is produced and a final fsync waits only for the tail.
"""

from __future__ import annotations

import errno
import io
import mmap
import os
import threading
from pathlib import Path

from geoprep.io.digest import Hash, hasher

WRITE_BYTES = 4 << 20
"""Bytes gathered for one background write (a multiple of :data:`BLOCK`)."""
BLOCK = 4096
"""Alignment of direct writes' offsets, lengths and buffers: a multiple of the logical
block size of every common disk (512 or 4096 bytes)."""

_sync_data = getattr(os, "fdatasync", os.fsync)  # macOS has no fdatasync
_O_DIRECT = getattr(os, "O_DIRECT", 0)  # 0: the platform has none

_free: list[mmap.mmap] = []  # gather buffers of closed files, kept for reuse
_free_lock = threading.Lock()


def _buffer(size: int) -> mmap.mmap:
    """A page-aligned buffer of ``size`` bytes (one of a closed file's where it has that
    size: a fresh mapping page-faults every page in again, ~0.3 ms a MB)."""
    with _free_lock:
        for i, buffer in enumerate(_free):
            if len(buffer) == size:
                return _free.pop(i)
    return _anonymous(size)


def _anonymous(size: int) -> mmap.mmap:
    """Fresh page-aligned memory: private on POSIX (a shared anonymous mapping, mmap's
    default there, would be shared with forked pool workers, which inherit
    ``_free``)."""
    if hasattr(mmap, "MAP_PRIVATE"):
        return mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    return mmap.mmap(-1, size)  # Windows: no fork


def _release(buffers: list[mmap.mmap]) -> None:
    with _free_lock:
        _free.extend(buffers[:max(0, 4 - len(_free))])


_direct_devices: dict[int, bool] = {}
"""Per device (``st_dev`` of a file's folder), whether its file system took the probe
write of :func:`_open_direct`: probed once a process. A probe (a direct write of one
block, then ``ftruncate``) cost ~0.2 ms of CPU and ~3.5 ms of wall time a file on the
project's VM (ext4 with discard), i.e. per shard."""


def _open_direct(path: str | Path) -> int | None:
    """A new file at ``path`` open for direct writes, or None where the platform or
    the file system refuses them (probed by writing one block, once per device)."""
    if not _O_DIRECT:
        return None
    device = os.stat(Path(path).parent).st_dev
    if _direct_devices.get(device) is False:
        return None
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    try:
        fd = os.open(path, flags | _O_DIRECT, 0o644)
    except OSError as exc:
        if exc.errno != errno.EINVAL:
            raise
        _direct_devices[device] = False
        return None
    if _direct_devices.get(device):
        return fd
    probe = _anonymous(BLOCK)
    try:
        os.pwrite(fd, probe, 0)  # some file systems take the flag but refuse the write
    except OSError as exc:
        os.close(fd)
        if exc.errno != errno.EINVAL:
            raise
        _direct_devices[device] = False
        return None
    finally:
        probe.close()
    os.ftruncate(fd, 0)
    _direct_devices[device] = True
    return fd


def _write_all(fd: int, data: memoryview, offset: int) -> None:
    while data:
        if hasattr(os, "pwrite"):
            written = os.pwrite(fd, data, offset)
        else:  # Windows; one thread writes a file at a time
            os.lseek(fd, offset, os.SEEK_SET)
            written = os.write(fd, data)
        if not written:
            raise OSError(errno.EIO, "write made no progress")
        data, offset = data[written:], offset + written


class WritebackFile(io.RawIOBase):
    """A new file at ``path``, written front to back (a sink for ``pyarrow.parquet``).

    What :meth:`write` is given is copied into one of two :data:`WRITE_BYTES` buffers;
    each full one is written at its offset by a daemon thread (direct I/O, else page
    cache + ``fdatasync``) while the other fills; :meth:`close` writes the rest and
    waits. An error of the background write (a full disk) is raised by the next
    :meth:`write` or :meth:`close`. Durability still needs an fsync after the last
    write (:func:`geoprep.io.atomic.atomic_path` does it).

    ``algorithm``: keep the digest (:mod:`geoprep.io.digest`) of everything written
    (:meth:`hexdigest`), so the file need not be read back to checksum it. ``direct``:
    False to write through the page cache even where direct I/O works.
    """

    def __init__(self, path: str | Path, algorithm: Hash | None = None, direct: bool = True):
        super().__init__()
        fd = _open_direct(path) if direct else None
        self.direct = fd is not None
        self._fd = fd if fd is not None else os.open(
            path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o644)
        self._hash = hasher(algorithm) if algorithm else None
        self._size = WRITE_BYTES
        self._buffers = [_buffer(self._size), _buffer(self._size)]
        self._used = 0  # bytes in self._buffers[0], the one being filled
        self._offset = 0  # file offset of self._buffers[0]
        self._background: threading.Thread | None = None
        self._error: OSError | None = None

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._fd

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        if self._hash is not None:
            self._hash.update(view)
        size, start = len(view), 0
        while start < size:
            take = min(size - start, self._size - self._used)
            self._buffers[0][self._used:self._used + take] = view[start:start + take]
            self._used += take
            start += take
            if self._used == self._size:
                self._hand_over()
        return size

    def _hand_over(self) -> None:
        """Start the background write of the full buffer, once the previous one is done
        (its buffer is the next to fill)."""
        self._wait()
        full, offset = self._buffers[0], self._offset
        self._background = threading.Thread(target=self._write_buffer, args=(full, offset),
                                            daemon=True)
        self._background.start()
        self._buffers.reverse()
        self._offset += self._size
        self._used = 0

    def _write_buffer(self, buffer: mmap.mmap, offset: int) -> None:
        """Background thread: write one full buffer; its error is kept for the writer's
        thread to raise."""
        try:
            with memoryview(buffer) as view:
                _write_all(self._fd, view, offset)
        except OSError as exc:
            self._error = exc
            return
        if not self.direct:
            try:
                _sync_data(self._fd)  # start the write-back
            except OSError:
                pass  # left to the final fsync, which raises it in the writer's thread
                # (a file system that cannot sync at all fails there)

    def _wait(self) -> None:
        if self._background is not None:
            self._background.join()
            self._background = None
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def flush(self) -> None:
        pass  # bytes reach the file in buffers of WRITE_BYTES, and at close

    def close(self) -> None:
        if self.closed:
            return
        try:
            self._wait()
            with memoryview(self._buffers[0]) as view:
                aligned = self._used - self._used % BLOCK if self.direct else 0
                _write_all(self._fd, view[:aligned], self._offset)
                if aligned < self._used:  # the tail, through the page cache
                    if self.direct:
                        import fcntl  # POSIX only, as O_DIRECT is
                        fcntl.fcntl(self._fd, fcntl.F_SETFL,
                                    fcntl.fcntl(self._fd, fcntl.F_GETFL) & ~_O_DIRECT)
                    _write_all(self._fd, view[aligned:self._used], self._offset + aligned)
        finally:
            os.close(self._fd)
            _release(self._buffers)
            self._buffers = []
            super().close()

    def hexdigest(self) -> str:
        """Hex digest of every byte written (the file's, once closed)."""
        if self._hash is None:
            raise ValueError("WritebackFile opened without a hash algorithm")
        return self._hash.hexdigest()

