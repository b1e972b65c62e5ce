"""Records (dicts from :func:`geoprep.shards.records.build_record`) <-> Arrow tables."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

LIST_FIELDS = ("depth_index", "depth_value")


def _list_column(arrays: Sequence[np.ndarray], kind: pa.DataType) -> pa.Array:
    """A list<T> column from one numpy array per row, without per-element Python work."""
    lengths = np.array([a.size for a in arrays], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    values = np.concatenate(arrays) if arrays else np.zeros(0)
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()),
                                    pa.array(values, kind.value_type))


def records_table(records: Sequence[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    """An Arrow table of ``schema`` with one row per record (in order)."""
    columns = []
    for field in schema:
        values = [r[field.name] for r in records]
        if field.name in LIST_FIELDS:
            columns.append(_list_column(values, field.type))
        else:
            columns.append(pa.array(values, field.type))
    return pa.Table.from_arrays(columns, schema=schema)
