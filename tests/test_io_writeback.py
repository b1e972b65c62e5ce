"""WritebackFile: what it writes is the file, its digest (BLAKE3 or sha256) is the
file's, and it starts the disk write-back while the file is still being written."""

from __future__ import annotations

import hashlib
import os

import blake3
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from geoprep.io import writeback
from geoprep.io.digest import file_digest
from geoprep.io.writeback import WritebackFile


@pytest.fixture
def synced(monkeypatch) -> list[int]:
    """File sizes at each background fdatasync (write-back every 64 kB)."""
    sizes: list[int] = []
    monkeypatch.setattr(writeback, "WRITEBACK_BYTES", 1 << 16)
    monkeypatch.setattr(writeback, "_sync_data", lambda fd: sizes.append(os.fstat(fd).st_size))
    return sizes


REFERENCE = {"sha256": lambda data: hashlib.sha256(data).hexdigest(),
             "blake3": lambda data: blake3.blake3(data).hexdigest()}


@pytest.mark.parametrize("algorithm", sorted(REFERENCE))
def test_bytes_and_digest_are_the_files_and_write_back_starts_before_close(tmp_path, synced,
                                                                            algorithm):
    chunks = [np.random.default_rng(i).bytes(n) for i, n in enumerate([1, 50_000, 70_000,
                                                                          3, 200_000, 9])]
    path = tmp_path / "out.bin"
    sink = WritebackFile(path, algorithm)
    assert all(sink.write(c) == len(c) for c in chunks)
    sink.close()
    data = path.read_bytes()
    assert data == b"".join(chunks)
    assert sink.hexdigest() == REFERENCE[algorithm](data) == file_digest(path, algorithm)
    # write-back ran on what had been written so far (flushed from the buffer), not at the end
    assert synced and all(0 < size < len(data) for size in synced)
    assert synced[0] >= 1 << 16


def test_a_parquet_file_written_through_it_reads_back(tmp_path, synced):
    table = pa.table({"blob": [np.random.default_rng(i).bytes(30_000) for i in range(20)]})
    path = tmp_path / "t.parquet"
    sink = WritebackFile(path, "blake3")
    pq.write_table(table, sink, compression="none")
    sink.close()
    assert pq.read_table(path).equals(table)
    assert sink.hexdigest() == blake3.blake3(path.read_bytes()).hexdigest()
    assert synced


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
    monkeypatch.setattr(writeback, "WRITEBACK_BYTES", 1 << 10)
    monkeypatch.setattr(writeback, "_sync_data", refuse)
    errors: list = []
    monkeypatch.setattr("threading.excepthook", errors.append)
    sink = WritebackFile(tmp_path / "x", "blake3")
    data = np.random.default_rng(0).bytes(10_000)
    for start in range(0, len(data), 1000):
        sink.write(data[start:start + 1000])
    sink.close()
    assert (tmp_path / "x").read_bytes() == data and not errors
