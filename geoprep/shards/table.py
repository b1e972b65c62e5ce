"""Records (dicts from :func:`geoprep.shards.records.build_record`) <-> Arrow tables."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from geoprep.shards.schema import validate_table

LIST_FIELDS = ("depth_index", "depth_value")


def _list_column(arrays: Sequence[np.ndarray], kind: pa.DataType) -> pa.Array:
    """A list<T> column from one numpy array per row, without per-element Python work."""
    lengths = np.array([a.size for a in arrays], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    values = np.concatenate(arrays) if arrays else np.zeros(0)
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()),
                                    pa.array(values, kind.value_type))


def _binary_column(items: Sequence[bytes | None]) -> pa.Array:
    """A binary column of ``items`` (None = null): one ``bytes.join`` into its data
    buffer, wrapped without a copy. ``pa.array`` grew the buffer value by value: ~1.6x
    the time for a window's images."""
    lengths = np.array([0 if v is None else len(v) for v in items], dtype=np.int64)
    if lengths.sum() >= 2 ** 31:  # int32 offsets: a window this large is left to pa.array
        return pa.array(items, pa.binary())
    offsets = np.zeros(len(items) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    valid = np.array([v is not None for v in items])
    validity = None if valid.all() else pa.py_buffer(np.packbits(valid, bitorder="little"))
    data = pa.py_buffer(b"".join(v for v in items if v is not None))
    return pa.Array.from_buffers(pa.binary(), len(items), [validity, pa.py_buffer(offsets), data])


def _struct_column(values: Sequence[dict | None], kind: pa.StructType
                   ) -> pa.Array | pa.ChunkedArray:
    """A struct column from one dict (or None = null) per row, built member by member
    (binary members by :func:`_binary_column`): one chunk per row where a row holds
    bytes, so that each row's bytes are wrapped, not copied (a ``bytes.join`` of a
    window's images cost ~0.2 ms a KITTI-size sample; Parquet copies them into its pages
    either way)."""
    if len(values) > 1 and any(v is not None for v in values):
        return pa.chunked_array([_struct_column([v], kind) for v in values], kind)
    members = []
    for member in kind:
        items = [None if v is None else v[member.name] for v in values]
        members.append(_binary_column(items) if pa.types.is_binary(member.type)
                       else pa.array(items, member.type))
    nulls = np.array([v is None for v in values])
    return pa.StructArray.from_arrays(members, fields=list(kind),
                                      mask=pa.array(nulls) if nulls.any() else None)


def records_table(records: Sequence[dict[str, Any]], schema: pa.Schema,
                  where: str | Path) -> pa.Table:
    """An Arrow table of ``schema`` with one row per record (in order), checked by
    :func:`~geoprep.shards.schema.validate_table` so that no writer gets a null where a
    record must have a value.

    Raises:
        GeoprepError: naming ``where`` (the shard), a field with nulls it may not hold.
    """
    columns = []
    for field in schema:
        values = [r[field.name] for r in records]
        if field.name in LIST_FIELDS:
            columns.append(_list_column(values, field.type))
        elif pa.types.is_struct(field.type):
            columns.append(_struct_column(values, field.type))
        else:
            columns.append(pa.array(values, field.type))
    table = pa.Table.from_arrays(columns, schema=schema)
    validate_table(table, where)
    return table
