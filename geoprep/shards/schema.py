"""The shard record schema (``schemas/shard_record.json``): Arrow schema, HDF5 layout,
version, and validation of written shards.

One record is one sample (a frame of one camera side). Writers build their tables
against :func:`record_schema`; readers and ``geoprep verify`` call
:func:`check_metadata` (version) and :func:`validate_table` / :func:`validate_hdf5`.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from geoprep.errors import GeoprepError
from geoprep.schemas import arrow_schema, load_schema

SCHEMA_NAME = "shard_record"
SCHEMA_VERSION: int = int(load_schema(SCHEMA_NAME)["version"])
"""Version of the record schema this geoprep writes and reads."""

Codec = Literal["png", "jpeg", "raw"]
CODECS: tuple[str, ...] = ("png", "jpeg", "raw")
Mode = Literal["stereo", "mono", "both"]
MODES: tuple[str, ...] = ("stereo", "mono", "both")

IMAGE_FIELDS: tuple[str, ...] = ("image", "image_stereo", "image_prev", "image_next")
"""Struct<bytes, path> columns holding camera images (encoded in the shard's codec)."""
ENCODED_FIELDS: tuple[str, ...] = IMAGE_FIELDS + ("mask",)
"""Every struct<bytes, path> column (the mask is always an 8-bit PNG)."""

KEY_SCHEMA, KEY_VERSION, KEY_CODEC, KEY_MODE = (
    "geoprep.schema", "geoprep.schema_version", "geoprep.image_codec", "geoprep.mode")
KEY_RECORD_SCHEMA = "geoprep.record_schema"
"""HDF5 root attribute holding the JSON of ``schemas/shard_record.json``."""

NULL_FREE: frozenset[str] = frozenset(
    c["name"] for c in load_schema(SCHEMA_NAME)["columns"]
    if not c["nullable"] or c.get("required", False))
"""Fields no record may leave null: the non-nullable ones and the nullable ones marked
``required`` (image and mask: nullable in Arrow only because Hugging Face ``datasets``
applies their ``Image`` feature to a field equal to its own, nullable, one). Only the
other fields have a ``/valid/<name>`` dataset in HDF5."""


LIST_LENGTHS: dict[str, int] = {c["name"]: int(c["length"])
                                for c in load_schema(SCHEMA_NAME)["columns"] if "length" in c}
"""List fields whose every non-null value holds exactly this many items (the poses:
variable-size lists in Arrow so that a null reads back at pyarrow < 26, apache/arrow
GH-35692; (N, k) datasets in HDF5)."""


def hdf5_type(field: pa.Field) -> pa.DataType:
    """The Arrow type an HDF5 dataset of ``field`` holds: ``fixed_size_list<T>[k]``
    ((N, k), NaN where null) for a list of :data:`LIST_LENGTHS`, else the field's own."""
    length = LIST_LENGTHS.get(field.name)
    return field.type if length is None else pa.list_(field.type.value_type, length)


def record_document() -> dict[str, Any]:
    """The parsed ``schemas/shard_record.json``."""
    return load_schema(SCHEMA_NAME)


def fields_required_by(mode: Mode) -> frozenset[str]:
    """Image fields a record of ``mode`` must fill (the others are null)."""
    return frozenset({"image"} | ({"image_stereo"} if mode in ("stereo", "both") else set())
                     | ({"image_prev", "image_next"} if mode in ("mono", "both") else set()))


def _hf_feature(name: str, kind: pa.DataType, codec: Codec) -> dict[str, Any]:
    """The Hugging Face ``datasets`` feature dict of one column."""
    if name == "mask" or (name in IMAGE_FIELDS and codec != "raw"):
        return {"_type": "Image"}
    if pa.types.is_struct(kind):
        return {f.name: _hf_feature(f.name, f.type, codec) for f in kind}
    if pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind):
        feature = {"_type": "Sequence", "feature": _hf_feature("", kind.value_type, codec)}
        if pa.types.is_fixed_size_list(kind):
            feature["length"] = kind.list_size
        return feature
    dtype = {"double": "float64", "float": "float32"}.get(str(kind), str(kind))
    return {"dtype": dtype, "_type": "Value"}


@cache
def record_schema(codec: Codec = "png", mode: Mode = "both") -> pa.Schema:
    """The Arrow schema of a shard, with its metadata (version, codec, mode, huggingface).

    Raises:
        GeoprepError: an unknown codec or mode.
    """
    if codec not in CODECS or mode not in MODES:
        raise GeoprepError(f"unknown image codec {codec!r} or mode {mode!r}: codecs "
                           f"{', '.join(CODECS)}; modes {', '.join(MODES)}")
    base = arrow_schema(SCHEMA_NAME)
    features = {f.name: _hf_feature(f.name, f.type, codec) for f in base}
    metadata = {**base.metadata, KEY_CODEC.encode(): codec.encode(),
                KEY_MODE.encode(): mode.encode(),
                b"huggingface": json.dumps({"info": {"features": features}},
                                           sort_keys=True).encode()}
    return base.with_metadata(metadata)


def check_metadata(metadata: dict[bytes, bytes] | dict[str, str] | None,
                   path: str | Path) -> tuple[Codec, Mode]:
    """Check a shard's schema name and version; return its codec and mode.

    Raises:
        GeoprepError: not a geoprep shard, another schema version, or bad codec/mode.
    """
    meta = {(k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes)
                                                          else str(v))
            for k, v in (metadata or {}).items()}
    if meta.get(KEY_SCHEMA) != SCHEMA_NAME:
        raise GeoprepError(f"not a geoprep shard: metadata {KEY_SCHEMA!r} is "
                           f"{meta.get(KEY_SCHEMA)!r}, expected {SCHEMA_NAME!r}", path)
    if meta.get(KEY_VERSION) != str(SCHEMA_VERSION):
        raise GeoprepError(f"shard record schema version {meta.get(KEY_VERSION)!r}, but this "
                           f"geoprep reads version {SCHEMA_VERSION}: rebuild the shards with "
                           "`geoprep build-shards --force` or use a matching geoprep", path)
    codec, mode = meta.get(KEY_CODEC), meta.get(KEY_MODE)
    if codec not in CODECS or mode not in MODES:
        raise GeoprepError(f"bad shard metadata: image codec {codec!r}, mode {mode!r}", path)
    return codec, mode  # type: ignore[return-value]


def validate_table(table: pa.Table | pa.Schema, path: str | Path) -> tuple[Codec, Mode]:
    """Check a shard table's (or schema's) fields, types, nullability and metadata.

    Raises:
        GeoprepError: naming ``path`` and the first field that differs.
    """
    schema = table if isinstance(table, pa.Schema) else table.schema
    codec, mode = check_metadata(schema.metadata, path)
    expected = arrow_schema(SCHEMA_NAME)
    if schema.names != expected.names:
        missing = [n for n in expected.names if n not in schema.names]
        extra = [n for n in schema.names if n not in expected.names]
        raise GeoprepError(f"shard fields differ from schema {SCHEMA_NAME} v{SCHEMA_VERSION}: "
                           f"missing {missing}, extra {extra}, order {schema.names}", path)
    for field in expected:
        got = schema.field(field.name)
        if not got.type.equals(field.type):
            raise GeoprepError(f"field {field.name!r} has type {got.type}, schema says "
                               f"{field.type}", path)
    if isinstance(table, pa.Table):
        required = NULL_FREE | fields_required_by(mode)
        for field in expected:
            if field.name in required and table.column(field.name).null_count:
                raise GeoprepError(f"field {field.name!r} has nulls (mode {mode})", path)
        for name, length in LIST_LENGTHS.items():
            for chunk in table.column(name).chunks:
                lengths = np.diff(chunk.offsets.to_numpy())
                valid = chunk.is_valid().to_numpy(zero_copy_only=False)
                if np.any(lengths[valid] != length):
                    raise GeoprepError(f"field {name!r} has a value of other than {length} "
                                       "items", path)
    return codec, mode


def hdf5_datasets() -> dict[str, list[str]]:
    """Field name -> the HDF5 dataset paths it maps to (``/valid/<f>`` for the fields
    that may hold nulls: not in :data:`NULL_FREE`)."""
    out: dict[str, list[str]] = {}
    for field in arrow_schema(SCHEMA_NAME):
        if pa.types.is_struct(field.type):
            paths = [f"{field.name}/{m.name}" for m in field.type]
        else:
            paths = [field.name]
        if field.name not in NULL_FREE:
            paths.append(f"valid/{field.name}")
        out[field.name] = paths
    return out


def validate_hdf5(file: Any, path: str | Path) -> tuple[Codec, Mode, int]:
    """Check an open ``h5py.File`` against the layout; return codec, mode and N.

    Raises:
        GeoprepError: wrong version or metadata, a missing dataset, or unequal lengths.
    """
    codec, mode = check_metadata({k: file.attrs[k] for k in file.attrs}, path)
    lengths = {}
    for name, datasets in hdf5_datasets().items():
        for dataset in datasets:
            if dataset not in file:
                raise GeoprepError(f"HDF5 dataset /{dataset} of field {name!r} missing", path)
            lengths[dataset] = file[dataset].shape[0]
    if len(set(lengths.values())) != 1:
        raise GeoprepError(f"HDF5 datasets have unequal lengths {sorted(set(lengths.values()))}",
                           path)
    return codec, mode, next(iter(lengths.values()))
