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

:meth:`ShardReader.blocks` is the batch decoder's path (``ShardDataset``): the rows of one
read (a Parquet row group, an HDF5 slice) column-wise, only the fields asked for, with
image and mask bytes as read-only uint8 views of the read buffer instead of Python
``bytes`` (no copy, no per-row object); :class:`Row` is one row of a block, read like a
record.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from geoprep.errors import GeoprepError
from geoprep.shards.parquet_pages import list_values, value_ranges
from geoprep.shards.schema import (
    ENCODED_FIELDS,
    NULL_FREE,
    Codec,
    Mode,
    hdf5_type,
    record_schema,
    validate_hdf5,
    validate_table,
)
from geoprep.shards.source import Location, ShardFile, resolve_shards

FIXED_SHAPES: dict[str, tuple[int, ...]] = {"K": (3, 3), "T_prev_cur": (4, 4),
                                            "T_next_cur": (4, 4), "gravity_cam": (3,)}
SIZE_FIELDS = ("image_size", "depth_size")
IN_PLACE_LISTS = ("depth_index", "depth_value")
"""List fields read in place where their pages allow (the only large ones)."""
HDF5_READ_ROWS = 32
"""Rows read per HDF5 slice (twice the writer's chunk rows)."""

Columns = dict[str, list[Any]]
"""Per-field row values of a block (see :meth:`ShardReader.blocks`)."""


class Row:
    """Row ``index`` of a block: ``row[field]`` is ``columns[field][index]``."""

    __slots__ = ("columns", "index")

    def __init__(self, columns: Columns, index: int):
        self.columns, self.index = columns, index

    def __getitem__(self, name: str) -> Any:
        return self.columns[name][self.index]


def _fixed(name: str, matrix: np.ndarray, valid: np.ndarray) -> list[Any]:
    """Per-row values of a fixed-size-list column, (n, k) -> shaped arrays or tuples."""
    if name in SIZE_FIELDS:
        return [(int(w), int(h)) for w, h in matrix]
    shape = FIXED_SHAPES[name]
    return [row.reshape(shape) if ok else None for row, ok in zip(matrix, valid)]


def _structs(members: dict[str, Sequence[Any]], valid: np.ndarray) -> list[Any]:
    """Per-row ``{member: value}`` dicts of a struct column (None where null)."""
    names = list(members)
    return [dict(zip(names, values)) if ok else None
            for values, ok in zip(zip(*members.values()), valid)]


NUMPY_TYPES = {pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32,
               pa.int64(): np.int64, pa.uint8(): np.uint8, pa.uint16(): np.uint16,
               pa.uint32(): np.uint32, pa.uint64(): np.uint64, pa.float32(): np.float32,
               pa.float64(): np.float64}


def _numpy(array: pa.Array) -> np.ndarray:
    """(n,) read-only view of a primitive array's values (no copy; values under nulls
    are whatever the buffer holds). Read from the buffers: pyarrow's ``to_numpy`` (and,
    before pyarrow 17, ``to_pandas_dtype``) imports pandas, ~0.2 s in every new
    DataLoader worker."""
    dtype = np.dtype(NUMPY_TYPES[array.type])
    return np.frombuffer(array.buffers()[1], dtype, len(array), array.offset * dtype.itemsize)


def _valid(array: pa.Array) -> np.ndarray:
    """(n,) bool: which rows of ``array`` are not null (from its validity bitmap)."""
    if array.null_count == 0:
        return np.ones(len(array), dtype=bool)
    bits = np.unpackbits(np.frombuffer(array.buffers()[0], np.uint8), bitorder="little")
    return bits[array.offset:array.offset + len(array)].astype(bool)


def _binary_views(array: pa.Array) -> list[np.ndarray]:
    """Per-row read-only uint8 views of a binary array's value buffer (no copy)."""
    _, offsets, data = array.buffers()
    bounds = np.frombuffer(offsets, np.int32, len(array) + 1, array.offset * 4)
    values = np.frombuffer(data, np.uint8) if data is not None else np.empty(0, np.uint8)
    return [values[a:b] for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist())]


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
        column = table.column(field.name)  # one chunk per row group: no copy
        array = column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()
        valid = _valid(array)
        kind = _kind(field.type)
        if kind == "struct":
            members = {m.name: (_binary_views(a) if pa.types.is_binary(m.type) else
                                a.to_pylist()) for m, a in zip(field.type, array.flatten())}
            out[field.name] = _structs(members, valid)
        elif kind == "fixed":
            k = field.type.list_size
            flat = array.values.slice(array.offset * k, len(array) * k)
            matrix = _numpy(flat).reshape(len(array), k)
            out[field.name] = _fixed(field.name, matrix, valid)
        elif kind == "list":
            offsets = np.frombuffer(array.buffers()[1], np.int32, len(array) + 1,
                                    array.offset * 4).tolist()
            values = _numpy(array.values)
            rows = [values[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
            shape = FIXED_SHAPES.get(field.name)
            out[field.name] = rows if shape is None else [
                row.reshape(shape) if ok else None for row, ok in zip(rows, valid)]
        else:
            out[field.name] = array.to_pylist()
    return out


def _hdf5_columns(file: h5py.File, fields: Sequence[pa.Field], start: int, stop: int
                  ) -> Columns:
    """Per-field row values of rows ``start:stop`` of an HDF5 shard."""
    out: Columns = {}
    rows = slice(start, stop)
    for field in fields:
        name = field.name
        valid = (np.ones(stop - start, dtype=bool) if name in NULL_FREE
                 else file[f"valid/{name}"][rows])
        kind = _kind(hdf5_type(field))
        if kind == "struct":
            members = {m.name: (list(file[f"{name}/{m.name}"][rows])
                                if pa.types.is_binary(m.type) else
                                file[f"{name}/{m.name}"].asstr()[rows].tolist())
                       for m in field.type}
            out[name] = _structs(members, valid)
        elif kind == "fixed":
            out[name] = _fixed(name, file[name][rows], valid)
        elif kind == "list":
            out[name] = list(file[name][rows])
        elif pa.types.is_string(field.type):
            out[name] = file[name].asstr()[rows].tolist()
        else:
            out[name] = file[name][rows].tolist()
    return out


def _selected(schema: pa.Schema, fields: Sequence[str] | None) -> list[pa.Field]:
    """The fields of ``schema`` to read: ``fields`` (struct fields without their
    ``path`` member: the decoder reads bytes only), or every field whole."""
    if fields is None:
        return list(schema)
    out = []
    for name in fields:
        field = schema.field(name)
        if pa.types.is_struct(field.type):
            field = field.with_type(pa.struct([field.type.field("bytes")]))
        out.append(field)
    return out


def _parquet_columns(fields: Sequence[pa.Field]) -> list[str]:
    """Parquet column selections of ``fields`` (``name.member`` for struct members)."""
    return [f"{f.name}.{m.name}" if pa.types.is_struct(f.type) else f.name
            for f in fields for m in (f.type if pa.types.is_struct(f.type) else [None])]


def _records(columns: Columns) -> Iterator[dict[str, Any]]:
    """Records (image bytes as ``bytes``) of a block of every field."""
    names = list(columns)
    for values in zip(*columns.values()):
        record = dict(zip(names, values))
        for name in ENCODED_FIELDS:
            if record[name] is not None:
                record[name] = {**record[name], "bytes": record[name]["bytes"].tobytes()}
        yield record


def mapped(shard: ShardFile) -> bool:
    """Whether ``shard`` is read from a memory map (a local Parquet file): its images,
    mask and depth then come in place (:meth:`ShardReader.blocks`), and a block read
    costs little beside decoding its rows."""
    return shard.format == "parquet" and isinstance(shard.fs, pafs.LocalFileSystem)


class ShardReader:
    """One open shard (use as a context manager). ``codec``, ``mode``: the shard's
    ``geoprep.image_codec`` and ``geoprep.mode``; ``num_rows``: its record count.

    Raises (on open):
        GeoprepError: unreadable file, another schema version (names file and versions),
            fields that differ from the schema, or a count other than the manifest's.
    """

    def __init__(self, shard: ShardFile):
        self.shard = shard
        local = isinstance(shard.fs, pafs.LocalFileSystem)
        self._stream: pa.NativeFile | None = None
        self._mapped: memoryview | None = None
        try:
            if shard.format == "parquet":
                # local files memory-mapped: a quarter less time per row group than a
                # buffered read (the column chunks are copied once, from the page cache)
                self._stream = (pa.memory_map(shard.path) if mapped(shard)
                                else shard.fs.open_input_file(shard.path))
                # the whole mapped file, for the values read in place (parquet_pages)
                self._mapped = (memoryview(np.frombuffer(self._stream.read_buffer(), np.uint8))
                                if mapped(shard) else None)
                self._parquet: pq.ParquetFile | None = pq.ParquetFile(self._stream)
                self._hdf5: h5py.File | None = None
                self.codec, self.mode = validate_table(self._parquet.schema_arrow, shard.uri)
                self.num_rows = self._parquet.metadata.num_rows
            else:
                self._parquet = None
                # local files through HDF5's own driver; others through the pyarrow
                # stream (h5py calls back into Python for every read)
                if not local:
                    self._stream = shard.fs.open_input_file(shard.path)
                self._hdf5 = h5py.File(self._stream if not local else shard.path, "r")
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
        if self._stream is not None:
            self._stream.close()

    def _in_place(self, group: int, fields: Sequence[pa.Field]) -> Columns:
        """Per field of ``fields`` that the column chunks allow, its values in row group
        ``group`` read in place from the mapped file (:mod:`geoprep.shards.parquet_pages`;
        the others are left to pyarrow): a struct's (bytes member only) as ``{"bytes":
        view}`` per row, a list's (the sparse depth) as a view per row."""
        if self._mapped is None:
            return {}
        metadata, schema = self._parquet.metadata, self._parquet.schema
        columns = {schema.column(j).path: j for j in range(len(schema))}
        chunks, rows = metadata.row_group(group), metadata.row_group(group).num_rows
        out: Columns = {}
        array = np.frombuffer(self._mapped, np.uint8)
        for field in fields:
            if pa.types.is_struct(field.type) and field.type.num_fields == 1:
                j = columns.get(f"{field.name}.bytes")
                ranges = None if j is None else value_ranges(
                    self._mapped, chunks.column(j), schema.column(j), rows)
                if ranges is not None:
                    out[field.name] = [{"bytes": array[a:b]} for a, b in ranges]
            elif pa.types.is_list(field.type) and field.type.value_type in NUMPY_TYPES \
                    and field.name in IN_PLACE_LISTS:
                j = columns.get(f"{field.name}.list.element")
                found = None if j is None else list_values(
                    self._mapped, chunks.column(j), schema.column(j), rows)
                if found is not None:
                    dtype = np.dtype(NUMPY_TYPES[field.type.value_type]).newbyteorder("<")
                    # a narrower integer (uint16 in Parquet's INT32): the low bytes of each
                    # little-endian value, a strided view (the truncation pyarrow applies)
                    out[field.name] = [v.view(dtype)[::v.dtype.itemsize // dtype.itemsize]
                                       for v in found]
        return out

    def _spans(self, start: int, stop: int) -> Iterator[tuple[int, int, int]]:
        """(read, lo, hi) of each read that rows ``start:stop`` take, in file order: a
        Parquet row group, or an HDF5 slice of ``HDF5_READ_ROWS`` from ``start``, and the
        rows ``lo:hi`` of it that are wanted."""
        if self._parquet is None:
            for lo in range(start, stop, HDF5_READ_ROWS):
                yield lo, lo, min(stop, lo + HDF5_READ_ROWS)
            return
        first = 0
        for group in range(self._parquet.metadata.num_row_groups):
            count = self._parquet.metadata.row_group(group).num_rows
            lo, hi = max(start, first), min(stop, first + count)
            if lo < hi:
                yield group, lo, hi
            first += count

    def _read(self, read: int, lo: int, hi: int, fields: Sequence[str] | None) -> Columns:
        """Rows ``lo:hi`` of one read of :meth:`_spans` (see :meth:`blocks`)."""
        selected = _selected(record_schema(self.codec, self.mode), fields)
        if self._parquet is None:
            return _hdf5_columns(self._hdf5, selected, lo, hi)
        first = lo - sum(self._parquet.metadata.row_group(g).num_rows for g in range(read))
        # the decoder's fields: image and mask bytes in place where they can be
        direct = {} if fields is None else self._in_place(read, selected)
        rest = [f for f in selected if f.name not in direct]
        columns = None if fields is None else _parquet_columns(rest)
        table = self._parquet.read_row_group(read, columns=columns)
        block = _arrow_columns(table.slice(first, hi - lo))
        for name, values in direct.items():
            block[name] = values[first:first + hi - lo]
        return block

    def _named(self, start: int, stop: int, exc: Exception) -> GeoprepError:
        return GeoprepError(f"cannot read records {start}:{stop}: {exc}", self.shard.uri)

    def blocks(self, start: int = 0, stop: int | None = None,
               fields: Sequence[str] | None = None) -> Iterator[Columns]:
        """Rows ``start:stop`` in file order, a block per read: per-field row values as
        in records, except that the struct fields (images, mask) hold their bytes as
        ``(n,) uint8`` read-only views; ``fields``: the fields to read (struct fields
        then without their ``path``), None: all.

        Raises:
            GeoprepError: an unreadable row group or slice (names the shard).
        """
        stop = self.num_rows if stop is None else min(stop, self.num_rows)
        try:
            for read, lo, hi in self._spans(start, stop):
                yield self._read(read, lo, hi, fields)
        except (OSError, pa.ArrowInvalid, KeyError) as exc:
            raise self._named(start, stop, exc) from None

    def span_at(self, row: int, start: int, stop: int) -> tuple[int, int, int]:
        """(read, lo, hi): the read of :meth:`blocks` ``(start, stop)`` that holds row
        ``row``, and its rows ``lo:hi`` (nothing is read; see :meth:`read_span`)."""
        return next(s for s in self._spans(start, stop) if s[1] <= row < s[2])

    def read_span(self, read: int, lo: int, hi: int, fields: Sequence[str] | None = None
                  ) -> Columns:
        """The block of rows ``lo:hi`` of a read of :meth:`span_at`, as :meth:`blocks`
        gives it (for reading records in an order other than the file's). Reads of
        different spans may run in several threads at once.

        Raises:
            GeoprepError: as :meth:`blocks`.
        """
        try:
            return self._read(read, lo, hi, fields)
        except (OSError, pa.ArrowInvalid, KeyError) as exc:
            raise self._named(lo, hi, exc) from None

    def iter_records(self, start: int = 0, stop: int | None = None) -> Iterator[dict[str, Any]]:
        """Records ``start:stop`` in file order (see the module docstring for values)."""
        for columns in self.blocks(start, stop):
            yield from _records(columns)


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
