"""WritebackFile: what it writes is the file, its digest (BLAKE3 or sha256) is the
file's, it writes to the disk while the file is still being written (direct I/O where
the file system takes it, else the page cache and an early fdatasync), and a failed
background write is raised in the writer's thread."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import gc
import hashlib
import os

import blake3
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from geoprep.io import writeback
from geoprep.io.digest import file_digest
from geoprep.io.writeback import BLOCK, WritebackFile

MODES = [pytest.param(True, id="direct"), pytest.param(False, id="page-cache")]


@pytest.fixture
def small_buffers(monkeypatch) -> None:
    """Background writes of 64 kB (16 blocks)."""
    monkeypatch.setattr(writeback, "WRITE_BYTES", 16 * BLOCK)


@pytest.fixture
def synced(monkeypatch, small_buffers) -> list[int]:
    """File sizes at each background fdatasync."""
    sizes: list[int] = []
    monkeypatch.setattr(writeback, "_sync_data", lambda fd: sizes.append(os.fstat(fd).st_size))
    return sizes


REFERENCE = {"sha256": lambda data: hashlib.sha256(data).hexdigest(),
             "blake3": lambda data: blake3.blake3(data).hexdigest()}
CHUNKS = [1, 50_000, 70_000, 3, 200_000, 9, 3 * BLOCK]


@pytest.mark.parametrize("direct", MODES)
@pytest.mark.parametrize("algorithm", sorted(REFERENCE))
def test_bytes_and_digest_are_the_files(tmp_path, small_buffers, algorithm, direct):
    chunks = [np.random.default_rng(i).bytes(n) for i, n in enumerate(CHUNKS)]
    path = tmp_path / "out.bin"
    sink = WritebackFile(path, algorithm, direct=direct)
    assert all(sink.write(c) == len(c) for c in chunks)
    sink.close()
    data = path.read_bytes()
    assert data == b"".join(chunks)
    assert sink.hexdigest() == REFERENCE[algorithm](data) == file_digest(path, algorithm)


def test_through_the_page_cache_write_back_starts_before_close(tmp_path, synced):
    chunks = [np.random.default_rng(i).bytes(n) for i, n in enumerate(CHUNKS)]
    sink = WritebackFile(tmp_path / "out.bin", "blake3", direct=False)
    for chunk in chunks:
        sink.write(chunk)
    sink.close()
    size = sum(CHUNKS)
    # write-back ran on each full buffer as it was written, not at the end
    assert synced and all(0 < s < size for s in synced) and synced[0] >= 16 * BLOCK
    assert not sink.direct


@pytest.mark.parametrize("size", [0, 1, BLOCK - 1, BLOCK, BLOCK + 1, 16 * BLOCK,
                                  16 * BLOCK + 5, 40 * BLOCK + 7])
def test_direct_writes_are_used_where_the_file_system_takes_them_and_sizes_are_exact(
        tmp_path, small_buffers, size):
    data = np.random.default_rng(size).bytes(size)
    path = tmp_path / "out.bin"
    sink = WritebackFile(path, "blake3")
    if not sink.direct:
        sink.close()
        pytest.skip("this file system refuses O_DIRECT (the page-cache path is tested above)")
    assert fcntl.fcntl(sink.fileno(), fcntl.F_GETFL) & os.O_DIRECT
    sink.write(data)
    sink.close()
    assert path.read_bytes() == data and path.stat().st_size == size


@pytest.mark.parametrize("where", ["open", "first write"])
def test_a_file_system_that_refuses_direct_io_gets_the_page_cache(tmp_path, monkeypatch,
                                                                   small_buffers, where):
    real_open, real_pwrite = os.open, os.pwrite

    def refuse_open(path, flags, *args):
        if flags & writeback._O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_open(path, flags, *args)

    def refuse_write(fd, data, offset):  # takes the flag at open, refuses the write
        if fcntl.fcntl(fd, fcntl.F_GETFL) & writeback._O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_pwrite(fd, data, offset)

    monkeypatch.setattr(writeback, "_direct_devices", {})  # a device not probed yet
    if where == "open":
        monkeypatch.setattr(os, "open", refuse_open)
    else:
        monkeypatch.setattr(os, "pwrite", refuse_write)
    data = np.random.default_rng(0).bytes(100_000)
    for name in ("out.bin", "second.bin"):  # the second takes the device's probe result
        path = tmp_path / name
        sink = WritebackFile(path, "sha256")
        sink.write(data)
        sink.close()
        assert not sink.direct
        assert path.read_bytes() == data and sink.hexdigest() == hashlib.sha256(data).hexdigest()
    assert list(writeback._direct_devices.values()) == [False]


def test_a_device_is_probed_once(tmp_path, monkeypatch, small_buffers):
    """The first file on a device probes direct I/O with a one-block write; later files
    on it are opened for direct writes without one, and write the same bytes."""
    if not writeback._O_DIRECT:
        pytest.skip("no O_DIRECT on this platform")
    monkeypatch.setattr(writeback, "_direct_devices", {})
    probes, real_pwrite = [], os.pwrite

    def counted(fd, data, offset):
        probes.append(len(data)) if len(data) == BLOCK and offset == 0 else None
        return real_pwrite(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", counted)
    data = np.random.default_rng(1).bytes(40 * BLOCK + 123)
    sinks = []
    for name in ("a.bin", "b.bin", "c.bin"):
        sink = WritebackFile(tmp_path / name, "blake3")
        sink.write(data)
        sink.close()
        sinks.append(sink)
        assert (tmp_path / name).read_bytes() == data
    if sinks[0].direct:  # a file system that takes direct I/O
        assert all(s.direct for s in sinks) and len(probes) == 1


@pytest.mark.parametrize("direct", MODES)
def test_a_failed_background_write_is_raised_in_the_writers_thread(tmp_path, monkeypatch,
                                                                    small_buffers, direct):
    real_pwrite = os.pwrite

    def full(fd, data, offset):  # the disk fills after the first buffer
        if offset >= 16 * BLOCK:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_pwrite(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", full)
    sink = WritebackFile(tmp_path / "out.bin", "blake3", direct=direct)
    with pytest.raises(OSError) as raised:
        for _ in range(10):
            sink.write(bytes(8 * BLOCK))
        sink.close()
    assert raised.value.errno == errno.ENOSPC
    with contextlib.suppress(OSError):  # the rest fails too; the file is closed either way
        sink.close()
    assert sink.closed


@pytest.mark.parametrize("direct", MODES)
def test_a_parquet_file_written_through_it_reads_back(tmp_path, small_buffers, direct):
    table = pa.table({"blob": [np.random.default_rng(i).bytes(30_000) for i in range(20)]})
    path = tmp_path / "t.parquet"
    sink = WritebackFile(path, "blake3", direct=direct)
    pq.write_table(table, sink, compression="none")
    sink.close()
    assert pq.read_table(path).equals(table)
    assert sink.hexdigest() == blake3.blake3(path.read_bytes()).hexdigest()


def test_without_an_algorithm_there_is_no_digest(tmp_path):
    sink = WritebackFile(tmp_path / "x")
    sink.write(b"abc")
    sink.close()
    assert (tmp_path / "x").read_bytes() == b"abc"
    with pytest.raises(ValueError, match="without a hash algorithm"):
        sink.hexdigest()


def test_a_failing_background_sync_loses_no_bytes_and_is_left_to_the_final_fsync(
        tmp_path, monkeypatch):
    def refuse(fd: int) -> None:
        raise OSError(22, "sync not supported")
    monkeypatch.setattr(writeback, "WRITE_BYTES", 1 << 10)
    monkeypatch.setattr(writeback, "_sync_data", refuse)
    errors: list = []
    monkeypatch.setattr("threading.excepthook", errors.append)
    sink = WritebackFile(tmp_path / "x", "blake3", direct=False)
    data = np.random.default_rng(0).bytes(10_000)
    for start in range(0, len(data), 1000):
        sink.write(data[start:start + 1000])
    sink.close()
    assert (tmp_path / "x").read_bytes() == data and not errors


def test_a_file_abandoned_after_a_failed_write_is_closed_without_a_second_report(
        tmp_path, monkeypatch, small_buffers):
    """A shard that failed leaves its file to the garbage collector: closing it (its
    tail's write fails again) prints nothing (io.IOBase's finalizer)."""
    real_pwrite = os.pwrite

    def full(fd, data, offset):
        if offset >= 16 * BLOCK:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_pwrite(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", full)
    reports: list = []
    monkeypatch.setattr("sys.unraisablehook", reports.append)
    sink = WritebackFile(tmp_path / "out.bin", "blake3")
    with pytest.raises(OSError):
        for _ in range(10):
            sink.write(bytes(8 * BLOCK))
    fd = sink.fileno()
    del sink
    gc.collect()
    assert not reports
    with pytest.raises(OSError):  # its descriptor was closed
        os.fstat(fd)
