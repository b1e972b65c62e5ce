"""The shard record schema: the JSON loads into Arrow, versions are checked, and tables
or HDF5 files that differ from it are rejected with the file named."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pyarrow as pa
import pytest

from geoprep.errors import GeoprepError
from geoprep.shards.schema import (
    SCHEMA_VERSION,
    check_metadata,
    NULL_FREE,
    hdf5_datasets,
    record_document,
    record_schema,
    validate_hdf5,
    validate_table,
)
from geoprep.shards.table import records_table


def test_schema_json_is_versioned_and_documents_every_field():
    doc = record_document()
    assert doc["version"] == SCHEMA_VERSION == 2
    for column in doc["columns"]:
        assert column["description"] and column["hdf5"], column["name"]
    schema = record_schema("png", "both")
    assert schema.names == [c["name"] for c in doc["columns"]]
    assert schema.field("image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert schema.field("depth_value").type == pa.list_(pa.uint16())
    assert schema.field("K").type == pa.list_(pa.float64(), 9)
    assert not schema.field("frame").nullable and schema.field("T_prev_cur").nullable
    # nullable in Arrow (for Hugging Face Image features) but never null in a record
    assert schema.field("image").nullable and schema.field("mask").nullable
    assert {"image", "mask", "frame"} <= NULL_FREE and "T_prev_cur" not in NULL_FREE
    assert "valid/image" not in hdf5_datasets()["image"]


def test_huggingface_metadata_declares_images_only_for_decodable_codecs():
    png = json.loads(record_schema("png", "both").metadata[b"huggingface"])["info"]["features"]
    raw = json.loads(record_schema("raw", "both").metadata[b"huggingface"])["info"]["features"]
    assert png["image"] == {"_type": "Image"} and png["mask"] == {"_type": "Image"}
    assert raw["image"]["bytes"] == {"_type": "Value", "dtype": "binary"}
    assert raw["mask"] == {"_type": "Image"}
    assert png["K"] == {"_type": "Sequence", "length": 9,
                        "feature": {"_type": "Value", "dtype": "float64"}}
    assert set(png) == set(record_schema().names)


def test_wrong_version_or_foreign_file_is_rejected_with_the_path(tmp_path):
    meta = dict(record_schema("png", "stereo").metadata)
    assert check_metadata(meta, "x") == ("png", "stereo")
    meta[b"geoprep.schema_version"] = b"99"
    with pytest.raises(GeoprepError, match="version '99'.*reads version 2") as info:
        check_metadata(meta, tmp_path / "a.parquet")
    assert "a.parquet" in str(info.value)
    with pytest.raises(GeoprepError, match="not a geoprep shard"):
        check_metadata({}, "b.parquet")


def test_table_with_a_wrong_type_missing_field_or_null_is_rejected():
    schema = record_schema("png", "stereo")
    empty = schema.empty_table()
    assert validate_table(empty, "s.parquet") == ("png", "stereo")
    bad_type = schema.set(schema.get_field_index("frame"), pa.field("frame", pa.int64()))
    with pytest.raises(GeoprepError, match="'frame' has type int64"):
        validate_table(bad_type, "s.parquet")
    with pytest.raises(GeoprepError, match="missing \\['scan_path'\\]"):
        validate_table(schema.remove(schema.get_field_index("scan_path")), "s.parquet")


@pytest.mark.parametrize("field", ["image", "mask", "image_stereo"])
def test_a_record_without_its_image_or_mask_never_reaches_a_writer(field):
    schema = record_schema("png", "stereo")
    image = {"bytes": b"png", "path": "x.png"}
    row = dict(date="d", drive="v", frame=1, side="l", split="train", image=image,
               image_stereo=image, image_prev=None, image_next=None, image_size=[2, 1],
               depth_size=[2, 1], K=[0.0] * 9, baseline_m=0.5, gravity_cam=[0.0, 1.0, 0.0],
               T_prev_cur=None, T_next_cur=None, mask=image,
               depth_index=np.zeros(0, np.uint32), depth_value=np.zeros(0, np.uint16),
               scan_path="s.bin")
    assert records_table([row], schema, "s.parquet").num_rows == 1
    with pytest.raises(GeoprepError, match=f"s.parquet: field '{field}' has nulls"):
        records_table([{**row, field: None}], schema, "s.parquet")


def test_hdf5_layout_check(tmp_path):
    path = tmp_path / "s.h5"
    with h5py.File(path, "w") as f:
        for key, value in record_schema("raw", "mono").metadata.items():
            f.attrs[key.decode()] = value.decode()
        for datasets in hdf5_datasets().values():
            for name in datasets:
                f.create_dataset(name, shape=(3,), dtype="u1")
    with h5py.File(path, "r") as f:
        assert validate_hdf5(f, path) == ("raw", "mono", 3)
    with h5py.File(path, "a") as f:
        del f["mask/bytes"]
    with h5py.File(path, "r") as f, pytest.raises(GeoprepError, match="/mask/bytes of field"):
        validate_hdf5(f, path)


def test_poses_are_lists_of_16_that_may_be_null():
    """Variable-size lists (a null fixed-size list is unreadable from Parquet at pyarrow
    < 26, apache/arrow GH-35692) whose values writers hold to 16 items."""
    schema = record_schema("png", "stereo")
    assert schema.field("T_prev_cur").type == pa.list_(pa.float64())
    features = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert features["T_next_cur"] == {"_type": "Sequence",
                                      "feature": {"_type": "Value", "dtype": "float64"}}
    image = {"bytes": b"png", "path": "x.png"}
    row = dict(date="d", drive="v", frame=1, side="l", split="train", image=image,
               image_stereo=image, image_prev=None, image_next=None, image_size=[2, 1],
               depth_size=[2, 1], K=[0.0] * 9, baseline_m=0.5, gravity_cam=[0.0, 1.0, 0.0],
               T_prev_cur=[0.0] * 16, T_next_cur=None, mask=image,
               depth_index=np.zeros(0, np.uint32), depth_value=np.zeros(0, np.uint16),
               scan_path="s.bin")
    assert records_table([row, row], schema, "s.parquet").column("T_next_cur").null_count == 2
    with pytest.raises(GeoprepError, match="s.parquet: field 'T_prev_cur' has a value of "
                       "other than 16 items"):
        records_table([row, {**row, "T_prev_cur": [0.0] * 15}], schema, "s.parquet")
