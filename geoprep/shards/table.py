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
        else:
            columns.append(pa.array(values, field.type))
    table = pa.Table.from_arrays(columns, schema=schema)
    validate_table(table, where)
    return table
