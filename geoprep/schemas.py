"""Load the on-disk contracts in ``schemas/`` (shipped as ``geoprep/_schemas`` in wheels)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import pyarrow as pa

from geoprep.errors import GeoprepError

_PACKAGE = Path(__file__).resolve().parent


def schema_dir() -> Path:
    """The folder holding the schema files: the wheel's copy, else the source tree's."""
    for candidate in (_PACKAGE / "_schemas", _PACKAGE.parent / "schemas"):
        if candidate.is_dir():
            return candidate
    raise GeoprepError("schema folder not found (broken installation)", _PACKAGE)


@cache
def load_schema(name: str) -> dict[str, Any]:
    """Parse ``schemas/<name>.json``."""
    path = schema_dir() / f"{name}.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GeoprepError("schema file missing", path) from None
    except json.JSONDecodeError as exc:
        raise GeoprepError(f"invalid JSON: {exc}", path, exc.lineno) from None


def _arrow_type(spec: str) -> pa.DataType:
    """``float64``, ``fixed_size_list<T>[k]``, ``list<T>`` or ``struct<a: T, b: U>``."""
    if spec.startswith("fixed_size_list<") and spec.endswith("]"):
        inner, size = spec[len("fixed_size_list<"):].split(">[")
        return pa.list_(_arrow_type(inner), int(size[:-1]))
    if spec.startswith("list<") and spec.endswith(">"):
        return pa.list_(_arrow_type(spec[len("list<"):-1]))
    if spec.startswith("struct<") and spec.endswith(">"):
        members = (m.split(":") for m in spec[len("struct<"):-1].split(","))
        return pa.struct([(name.strip(), _arrow_type(kind.strip())) for name, kind in members])
    simple = {"string": pa.string(), "float64": pa.float64(), "float32": pa.float32(),
              "int64": pa.int64(), "int32": pa.int32(), "int16": pa.int16(),
              "int8": pa.int8(), "uint8": pa.uint8(), "uint16": pa.uint16(),
              "uint32": pa.uint32(), "bool": pa.bool_(), "binary": pa.binary()}
    if spec not in simple:
        raise GeoprepError(f"unknown column type {spec!r}", schema_dir())
    return simple[spec]


@cache
def arrow_schema(name: str) -> pa.Schema:
    """The Arrow schema described by ``schemas/<name>.json``, with its version in metadata."""
    doc = load_schema(name)
    fields = [pa.field(c["name"], _arrow_type(c["type"]), nullable=c.get("nullable", True))
              for c in doc["columns"]]
    return pa.schema(fields, metadata={"geoprep.schema": doc["name"],
                                       "geoprep.schema_version": str(doc["version"])})


def validate_table(table: pa.Table, name: str) -> pa.Table:
    """Cast ``table`` to the named schema; raise if a column is missing, extra or null."""
    schema = arrow_schema(name)
    missing = set(schema.names) - set(table.column_names)
    extra = set(table.column_names) - set(schema.names)
    if missing or extra:
        raise GeoprepError(f"table does not match schema {name!r}: missing {sorted(missing)}, "
                           f"extra {sorted(extra)}")
    table = table.select(schema.names).cast(schema)
    for field in schema:
        if not field.nullable and table.column(field.name).null_count:
            raise GeoprepError(f"column {field.name!r} of schema {name!r} has nulls")
    return table
