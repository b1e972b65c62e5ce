"""Read shard records, Parquet or HDF5, through ``pyarrow.fs``: one API for both formats.

A record is a dict keyed by the fields of ``schemas/shard_record.json``, with values:

- ``date``, ``drive``, ``side``, ``split``, ``scan_path``: str; ``frame``: int;
  ``baseline_m``: float;
- ``image``, ``image_stereo``, ``image_prev``, ``image_next``, ``mask``:
  ``{"bytes": bytes, "path": str}`` or None (null), bytes in the shard's image codec
  (the mask is always PNG);
- ``image_size``, ``depth_size``: (width, height) tuples of int;
- ``K``: (3, 3) float64; ``T_prev_cur``, ``T_next_cur``: (4, 4) float64 or None;
  ``gravity_cam``: (3,) float64, rectified camera frame;
- ``depth_index``: (M,) uint32 row-major pixel indices at ``depth_size``;
  ``depth_value``: (M,) uint16, depth * 256 (read-only views of the read buffer).

Parquet and HDF5 shards of the same build give equal records.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geoprep.errors import GeoprepError
from geoprep.shards.schema import (
    NULL_FREE,
    Codec,
    Mode,
    record_schema,
    validate_hdf5,
    validate_table,
)
from geoprep.shards.source import Location, ShardFile, resolve_shards

FIXED_SHAPES: dict[str, tuple[int, ...]] = {"K": (3, 3), "T_prev_cur": (4, 4),
                                            "T_next_cur": (4, 4), "gravity_cam": (3,)}
SIZE_FIELDS = ("image_size", "depth_size")
HDF5_READ_ROWS = 32
"""Rows read per HDF5 slice (twice the writer's chunk rows)."""

Columns = dict[str, list[Any]]


def _fixed(name: str, matrix: np.ndarray, valid: np.ndarray) -> list[Any]:
    """Per-row values of a fixed-size-list column, (n, k) -> shaped arrays or tuples."""
    if name in SIZE_FIELDS:
        return [(int(w), int(h)) for w, h in matrix]
    shape = FIXED_SHAPES[name]
    return [row.reshape(shape) if ok else None for row, ok in zip(matrix, valid)]


def _structs(data: Sequence[bytes], paths: Sequence[str], valid: np.ndarray) -> list[Any]:
    return [{"bytes": b, "path": p} if ok else None for b, p, ok in zip(data, paths, valid)]


def _kind(kind: pa.DataType) -> str:
    for name, test in (("struct", pa.types.is_struct), ("fixed", pa.types.is_fixed_size_list),
                       ("list", pa.types.is_list)):
        if test(kind):
            return name
    return "scalar"


def _arrow_columns(table: pa.Table) -> Columns:
    """Per-field row values of an Arrow table of the record schema."""
    out: Columns = {}
    for field in table.schema:
        array = table.column(field.name).combine_chunks()
        valid = array.is_valid().to_numpy(zero_copy_only=False)
        kind = _kind(field.type)
        if kind == "struct":
            data, paths = (m.to_pylist() for m in array.flatten())
            out[field.name] = _structs(data, paths, valid)
        elif kind == "fixed":
            k = field.type.list_size
            flat = array.values.slice(array.offset * k, len(array) * k)
            matrix = flat.to_numpy(zero_copy_only=False).reshape(len(array), k)
            out[field.name] = _fixed(field.name, matrix, valid)
        elif kind == "list":
            offsets = array.offsets.to_numpy()
            values = array.values.to_numpy(zero_copy_only=False)
            out[field.name] = [values[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
        else:
            out[field.name] = array.to_pylist()
    return out


def _hdf5_columns(file: h5py.File, schema: pa.Schema, start: int, stop: int) -> Columns:
    """Per-field row values of rows ``start:stop`` of an HDF5 shard."""
    out: Columns = {}
    rows = slice(start, stop)
    for field in schema:
        name = field.name
        valid = (np.ones(stop - start, dtype=bool) if name in NULL_FREE
                 else file[f"valid/{name}"][rows])
        kind = _kind(field.type)
        if kind == "struct":
            data = [v.tobytes() for v in file[f"{name}/bytes"][rows]]
            out[name] = _structs(data, file[f"{name}/path"].asstr()[rows].tolist(), valid)
        elif kind == "fixed":
            out[name] = _fixed(name, file[name][rows], valid)
        elif kind == "list":
            out[name] = list(file[name][rows])
        elif pa.types.is_string(field.type):
            out[name] = file[name].asstr()[rows].tolist()
        else:
            out[name] = file[name][rows].tolist()
    return out


def _rows(columns: Columns) -> Iterator[dict[str, Any]]:
    names = list(columns)
    for values in zip(*columns.values()):
        yield dict(zip(names, values))


class ShardReader:
    """One open shard (use as a context manager). ``codec``, ``mode``: the shard's
    ``geoprep.image_codec`` and ``geoprep.mode``; ``num_rows``: its record count.

    Raises (on open):
        GeoprepError: unreadable file, another schema version (names file and versions),
            fields that differ from the schema, or a count other than the manifest's.
    """

    def __init__(self, shard: ShardFile):
        self.shard = shard
        try:
            self._stream = shard.fs.open_input_file(shard.path)
            if shard.format == "parquet":
                self._parquet: pq.ParquetFile | None = pq.ParquetFile(self._stream)
                self._hdf5: h5py.File | None = None
                self.codec, self.mode = validate_table(self._parquet.schema_arrow, shard.uri)
                self.num_rows = self._parquet.metadata.num_rows
            else:
                self._parquet = None
                self._hdf5 = h5py.File(self._stream, "r")
                self.codec, self.mode, self.num_rows = validate_hdf5(self._hdf5, shard.uri)
        except (OSError, pa.ArrowInvalid) as exc:
            raise GeoprepError(f"cannot read {shard.format} shard: {exc}", shard.uri) from None
        if shard.samples is not None and shard.samples != self.num_rows:
            raise GeoprepError(f"shard has {self.num_rows} records, the manifest says "
                               f"{shard.samples}: rebuild or re-run `geoprep verify`", shard.uri)

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._hdf5 is not None:
            self._hdf5.close()
        self._stream.close()

    def _chunks(self, start: int, stop: int) -> Iterator[Columns]:
        if self._parquet is not None:
            first = 0
            for group in range(self._parquet.metadata.num_row_groups):
                count = self._parquet.metadata.row_group(group).num_rows
                lo, hi = max(start, first), min(stop, first + count)
                if lo < hi:
                    table = self._parquet.read_row_group(group)
                    yield _arrow_columns(table.slice(lo - first, hi - lo))
                first += count
        else:
            schema = record_schema(self.codec, self.mode)
            for lo in range(start, stop, HDF5_READ_ROWS):
                yield _hdf5_columns(self._hdf5, schema, lo, min(stop, lo + HDF5_READ_ROWS))

    def iter_records(self, start: int = 0, stop: int | None = None) -> Iterator[dict[str, Any]]:
        """Records ``start:stop`` in file order (see the module docstring for values)."""
        stop = self.num_rows if stop is None else min(stop, self.num_rows)
        try:
            for columns in self._chunks(start, stop):
                yield from _rows(columns)
        except (OSError, pa.ArrowInvalid, KeyError) as exc:
            raise GeoprepError(f"cannot read records {start}:{stop}: {exc}",
                               self.shard.uri) from None


def shard_layout(shards: Sequence[ShardFile]) -> tuple[list[int], Codec, Mode]:
    """Record counts of ``shards`` (from the manifest, else each file's metadata) and
    their common codec and mode (from the first shard).

    Raises:
        GeoprepError: a shard unreadable, or shards of different codecs or modes.
    """
    if not shards:
        raise GeoprepError("no shards to read (an empty split?)")
    counts: list[int] = []
    layout: tuple[Codec, Mode] | None = None
    for i, shard in enumerate(shards):
        if shard.samples is not None and i:
            counts.append(shard.samples)
            continue
        with ShardReader(shard) as reader:
            counts.append(reader.num_rows)
            if layout is None:
                layout = (reader.codec, reader.mode)
            elif (reader.codec, reader.mode) != layout:
                raise GeoprepError(f"shard has codec {reader.codec!r}, mode {reader.mode!r}; "
                                   f"{shards[0].uri} has {layout}: read them separately",
                                   shard.uri)
    return counts, *layout  # type: ignore[misc]


def iter_records(source: Location | Sequence[Location], split: str | Sequence[str] | None = None,
                 fmt: str | None = None) -> Iterator[dict[str, Any]]:
    """Every record of ``source`` (see :func:`geoprep.shards.source.resolve_shards`),
    shard after shard in manifest order, each in file order.

    Raises:
        GeoprepError: as :func:`resolve_shards` and :class:`ShardReader`.
    """
    for shard in resolve_shards(source, split, fmt):  # type: ignore[arg-type]
        with ShardReader(shard) as reader:
            yield from reader.iter_records()
