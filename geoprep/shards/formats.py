"""Shard files: streaming Parquet and HDF5 writers with fixed, timestamp-free options,
and an HDF5 -> Arrow reader that returns the same table as the Parquet file.

Both writers take Arrow tables (batches of records) and append them, so a shard is
never held in memory whole. Equal inputs give byte-identical files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geoprep.io.digest import Hash, file_digest
from geoprep.io.writeback import WritebackFile
from geoprep.shards.schema import (
    KEY_RECORD_SCHEMA,
    NULL_FREE,
    hdf5_type,
    record_document,
    record_schema,
    validate_hdf5,
)
from geoprep.shards.manifest import SUFFIX

Format = Literal["parquet", "hdf5"]
FORMATS: tuple[str, ...] = ("parquet", "hdf5")
IDENTITY = ("date", "drive", "frame", "side", "split")
HDF5_CHUNK_ROWS = 16
DEPTH_COLUMNS = ("depth_index.list.element", "depth_value.list.element")
"""Parquet leaf columns of the sparse depth (stored PLAIN and uncompressed)."""


def _parquet_paths(name: str, kind: pa.DataType) -> list[str]:
    """Parquet column paths (``path_in_schema``) of an Arrow field ``name`` of type
    ``kind``: struct members as ``name.member``, list and fixed-size list values as
    ``name.list.element`` (pyarrow's default compliant nested types). Per-column writer
    options take these paths; a bare list field name matches no column."""
    if pa.types.is_struct(kind):
        return [p for m in kind for p in _parquet_paths(f"{name}.{m.name}", m.type)]
    if pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind):
        return _parquet_paths(f"{name}.list.element", kind.value_type)
    return [name]


def _parquet_options(schema: pa.Schema) -> dict:
    """Fixed writer options (pyarrow.parquet.ParquetWriter keywords).

    Compression, per leaf column: none for image and mask bytes (PNG and JPEG are
    compressed already; raw uint8 RGB would be ~10% smaller with zstd but read ~5x
    slower: 1.7 against 0.35 ms for a record's four 640x192 images, from page cache),
    and none for the sparse depth (``depth_index``, ``depth_value``: PLAIN, 4 bytes a
    value), so that the reader takes a batch's rows of a block in place
    (:func:`~geoprep.shards.parquet_pages.list_values`) instead of decoding all of them,
    and the writer spends half the CPU on them (0.21 against 0.45 ms a KITTI-size sample
    with delta / byte-stream-split and zstd, which made them 28 kB a sample against 145
    kB now: 4% of a sample's native images); zstd at Arrow's default level 1 elsewhere.
    Statistics and dictionaries only on identity columns."""
    compression = {path: "none" if path.endswith(".bytes") or path in DEPTH_COLUMNS else "zstd"
                   for field in schema for path in _parquet_paths(field.name, field.type)}
    return {"compression": compression,
            "use_dictionary": ["date", "drive", "side", "split"],
            "write_statistics": list(IDENTITY), "version": "2.6",
            "data_page_size": 1 << 20, "store_schema": True}

class ParquetShard:
    """Append record batches to one Parquet file (one row group per batch); checksummed
    with ``algorithm`` (:mod:`geoprep.io.digest`)."""

    def __init__(self, path: Path, schema: pa.Schema, algorithm: Hash):
        # hashed while written: Parquet is written front to back, so no read-back (which
        # cost ~0.15 ms a sample); written to the disk (direct I/O) while it is encoded
        # (the fsync before the rename had idled a core for ~0.7 ms a sample, 2 workers
        # on 2 cores)
        self._sink = WritebackFile(path, algorithm)
        self._writer = pq.ParquetWriter(self._sink, schema, **_parquet_options(schema))

    def write(self, table: pa.Table) -> None:
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))

    def close(self) -> str:
        """Finish the file; its hex digest."""
        self._writer.close()
        self._sink.close()
        return self._sink.hexdigest()


def _hdf5_dtype(kind: pa.DataType):
    if pa.types.is_string(kind):
        return h5py.string_dtype("utf-8"), ()
    if pa.types.is_binary(kind):
        return h5py.vlen_dtype(np.uint8), ()
    if pa.types.is_list(kind):
        return h5py.vlen_dtype(_numpy_dtype(kind.value_type)), ()
    if pa.types.is_fixed_size_list(kind):
        return _numpy_dtype(kind.value_type), (kind.list_size,)
    return _numpy_dtype(kind), ()


def _numpy_dtype(kind: pa.DataType) -> np.dtype:
    """The numpy dtype of a primitive Arrow type (``to_pandas_dtype`` would import pandas
    on pyarrow < 17)."""
    return pa.array([], type=kind).to_numpy(zero_copy_only=False).dtype


def _leaf_types(schema: pa.Schema) -> dict[str, pa.DataType]:
    """HDF5 dataset path -> Arrow type of the values it holds."""
    out: dict[str, pa.DataType] = {}
    for field in schema:
        if pa.types.is_struct(field.type):
            out.update({f"{field.name}/{m.name}": m.type for m in field.type})
        else:
            out[field.name] = hdf5_type(field)
        if field.name not in NULL_FREE:
            out[f"valid/{field.name}"] = pa.bool_()
    return out


def _group(file: h5py.File, name: str) -> None:
    """Create group ``name`` without modification times (h5py offers no flag for it)."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gcpl.set_link_creation_order(h5py.h5p.CRT_ORDER_TRACKED | h5py.h5p.CRT_ORDER_INDEXED)
    h5py.h5g.create(file.id, name.encode(), gcpl=gcpl)


def _hdf5_values(column: pa.ChunkedArray | pa.Array, kind: pa.DataType) -> np.ndarray:
    """Numpy values of one leaf column for h5py (nulls as empty / NaN / zero); ``kind``
    the dataset's type (:func:`~geoprep.shards.schema.hdf5_type`: a fixed-size list also
    for a list column of fixed length)."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_string(kind):
        return np.array([v or "" for v in array.to_pylist()], dtype=object)
    out = np.empty(len(array), dtype=object)
    if pa.types.is_binary(kind):
        for i, v in enumerate(array.to_pylist()):
            out[i] = np.frombuffer(v or b"", np.uint8)
        return out
    if pa.types.is_list(kind):
        offsets = array.offsets.to_numpy()
        offsets = offsets - offsets[0]
        flat = array.flatten().to_numpy(zero_copy_only=False)
        for i in range(len(array)):
            out[i] = flat[offsets[i]:offsets[i + 1]]
        return out
    if pa.types.is_fixed_size_list(kind):
        flat = array.fill_null([np.nan] * kind.list_size) if array.null_count else array
        return flat.flatten().to_numpy(zero_copy_only=False).reshape(len(array), kind.list_size)
    return array.to_numpy(zero_copy_only=False)


def _equal_sized_arrays(values: np.ndarray) -> bool:
    """Whether an object array holds numpy arrays all of one size (vlen rows that h5py
    would read as one (n, size) array and fail to broadcast)."""
    return all(isinstance(v, np.ndarray) for v in values) and len({v.size for v in values}) == 1


class Hdf5Shard:
    """Append record batches to one HDF5 file in the layout of ``schemas/shard_record.json``;
    checksummed with ``algorithm`` (:mod:`geoprep.io.digest`)."""

    def __init__(self, path: Path, schema: pa.Schema, algorithm: Hash):
        self._path, self._algorithm = path, algorithm
        self._file = h5py.File(path, "w", track_order=True, libver=("earliest", "v110"))
        self._leaves = _leaf_types(schema)
        for key, value in schema.metadata.items():
            self._file.attrs[key.decode()] = value.decode()
        self._file.attrs[KEY_RECORD_SCHEMA] = json.dumps(record_document(), sort_keys=True)
        for path, kind in self._leaves.items():
            group = path.rpartition("/")[0]
            if group and group not in self._file:
                _group(self._file, group)
            dtype, tail = _hdf5_dtype(kind)
            self._file.create_dataset(path, shape=(0, *tail), maxshape=(None, *tail),
                                      chunks=(HDF5_CHUNK_ROWS, *tail), dtype=dtype,
                                      track_times=False)
        self._rows = 0

    def write(self, table: pa.Table) -> None:
        n = table.num_rows
        for path, kind in self._leaves.items():
            if path.startswith("valid/"):
                values = table.column(path[len("valid/"):]).is_valid().to_numpy(
                    zero_copy_only=False)
            else:
                field, _, member = path.partition("/")
                column = table.column(field).combine_chunks()
                if member:
                    column = column.field(member)
                values = _hdf5_values(column, kind)
            dataset = self._file[path]
            dataset.resize(self._rows + n, axis=0)
            if values.dtype == object and (n == 1 or _equal_sized_arrays(values)):
                for i, row in enumerate(values):  # h5py takes these for one 2-D array
                    dataset[self._rows + i] = row
            else:
                dataset[self._rows:self._rows + n] = values
        self._rows += n

    def close(self) -> str:
        """Finish the file; its hex digest (read back: HDF5 rewrites its header)."""
        self._file.close()
        return file_digest(self._path, self._algorithm)


def read_hdf5_table(path: str | Path) -> pa.Table:
    """The Arrow table of an HDF5 shard: equal to ``pq.read_table`` of its Parquet twin.

    Raises:
        GeoprepError: the file does not match the record schema (version, datasets).
    """
    with h5py.File(path, "r") as f:
        codec, mode, n = validate_hdf5(f, path)
        schema = record_schema(codec, mode)
        columns = []
        for field in schema:
            valid = None if field.name in NULL_FREE else f[f"valid/{field.name}"][:]
            if pa.types.is_struct(field.type):
                members = [_arrow_leaf(f[f"{field.name}/{m.name}"], m.type) for m in field.type]
                columns.append(pa.StructArray.from_arrays(
                    members, fields=list(field.type),
                    mask=None if valid is None else pa.array(~valid)))
            else:
                columns.append(_arrow_leaf(f[field.name], field.type, valid))
        return pa.Table.from_arrays(columns, schema=schema)


def _arrow_leaf(dataset: h5py.Dataset, kind: pa.DataType, valid: np.ndarray | None = None
                ) -> pa.Array:
    """The Arrow array of ``kind`` of one HDF5 dataset; ``valid`` (N,) bool: which rows
    are not null (None: all)."""
    values = dataset[:]
    mask = None if valid is None else pa.array(~valid)
    if pa.types.is_list(kind) and values.ndim == 2:  # a list of fixed length: (N, k)
        values = [row if ok else row[:0] for row, ok in
                  zip(values, np.ones(len(values), bool) if valid is None else valid)]
    if pa.types.is_string(kind):
        return pa.array([v.decode("utf-8") for v in values], kind, mask=mask)
    if pa.types.is_binary(kind):
        return pa.array([v.tobytes() for v in values], kind, mask=mask)
    if pa.types.is_list(kind):
        lengths = np.array([v.size for v in values], dtype=np.int64)
        offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
        flat = np.concatenate(list(values)) if len(values) else np.zeros(0)
        return pa.ListArray.from_arrays(offsets, pa.array(flat, kind.value_type), mask=mask)
    if pa.types.is_fixed_size_list(kind):
        array = pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), kind.value_type),
                                                  kind.list_size)
        if mask is None:
            return array
        return pa.FixedSizeListArray.from_arrays(array.values, kind.list_size, mask=mask)
    return pa.array(values, kind, mask=mask)
