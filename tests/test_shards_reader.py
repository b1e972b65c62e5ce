"""The shard reader: one record API for Parquet and HDF5, local paths and file:// URIs,
the schema version check, decoding to tensors, and the formats opened without geoprep
(plain pyarrow/pandas, plain h5py, Hugging Face datasets)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.shards.decode import decode_batch, decode_sample
from geoprep.shards.formats import Hdf5Shard, ParquetShard, read_hdf5_table
from geoprep.shards.manifest import MANIFEST, parse_manifest, read_manifest
from geoprep.shards.reader import ShardReader, iter_records, shard_layout
from geoprep.shards.schema import record_schema
from geoprep.shards.source import resolve_shards
from geoprep.shards.table import records_table
from tests.reader_fixtures import SAMPLES, built_shards


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return built_shards(tmp_path_factory)


def _equal(a, b) -> bool:
    """Deep equality of records: same types, numpy arrays of equal dtype and values."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def test_parquet_and_hdf5_give_identical_records(shards):
    parquet = list(iter_records(shards, fmt="parquet"))
    hdf5 = list(iter_records(shards, fmt="hdf5"))
    assert len(parquet) == len(hdf5) == SAMPLES
    for a, b in zip(parquet, hdf5):
        assert _equal(a, b), (a["drive"], a["frame"], a["side"])
    keys = {(r["drive"], r["frame"], r["side"]) for r in parquet}
    assert len(keys) == SAMPLES  # every sample once


def test_record_values_are_the_sources(shards):
    raw = Path(json.loads((shards / "manifest.json").read_text())["provenance"]["raw_root"])
    record = next(iter_records(shards))
    assert record["image"]["bytes"] == (raw / record["image"]["path"]).read_bytes()
    assert record["mask"]["bytes"] == (shards.parent / record["mask"]["path"]).read_bytes()
    assert record["K"].shape == (3, 3) and record["K"].dtype == np.float64
    assert record["T_prev_cur"].shape == (4, 4) and record["gravity_cam"].shape == (3,)
    assert abs(np.linalg.norm(record["gravity_cam"]) - 1) < 1e-9
    assert record["image_size"] == record["depth_size"] == (160, 64)
    assert record["depth_index"].dtype == np.uint32 and record["depth_value"].dtype == np.uint16
    assert np.all(np.diff(record["depth_index"].astype(np.int64)) > 0)
    table = pq.read_table(resolve_shards(shards)[0].path).slice(0, 1).to_pylist()[0]
    assert table["depth_value"] == record["depth_value"].tolist()
    assert table["K"] == record["K"].ravel().tolist()


def test_roots_files_and_file_uris_read_the_same(shards):
    files = sorted(str(p) for p in (shards / "train").glob("*.parquet"))
    by_root = list(iter_records(shards, split="train"))
    by_uri = list(iter_records(shards.as_uri(), split="train"))
    by_files = list(iter_records([Path(f).as_uri() for f in files]))
    assert len(by_root) == SAMPLES
    assert all(_equal(a, b) for a, b in zip(by_root, by_uri))
    assert sorted((r["drive"], r["frame"], r["side"]) for r in by_files) == \
        sorted((r["drive"], r["frame"], r["side"]) for r in by_root)
    h5 = next(iter(resolve_shards(shards, fmt="hdf5")))
    assert resolve_shards(Path(h5.path).as_uri())[0].format == "hdf5"
    by_h5_uri = list(iter_records(shards.as_uri(), fmt="hdf5"))  # h5py on a pyarrow stream
    assert all(_equal(a, b) for a, b in zip(by_root, by_h5_uri))


@pytest.mark.parametrize("suffix", [".parquet", ".h5"])
def test_a_truncated_shard_is_refused_naming_it(shards, tmp_path, suffix):
    source = sorted((shards / "train").glob(f"*{suffix}"))[0]
    bad = tmp_path / f"cut{suffix}"
    bad.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    with pytest.raises(GeoprepError, match="cannot read") as info:
        list(iter_records(bad))
    assert str(bad) in str(info.value)


def test_a_bad_manifest_reads_alike_from_a_path_and_a_uri(tmp_path):
    root = tmp_path / "shards"
    root.mkdir()
    (root / MANIFEST).write_text('{"formats": ["parquet"],\n}')
    with pytest.raises(GeoprepError) as local:
        read_manifest(root)
    with pytest.raises(GeoprepError) as remote:
        resolve_shards(root.as_uri())
    assert local.value.reason == remote.value.reason
    assert local.value.reason.startswith("invalid JSON") and local.value.line == remote.value.line == 2
    assert local.value.path == root / MANIFEST
    assert str(remote.value).startswith(f"{root.as_uri()}/{MANIFEST}:2: invalid JSON")
    with pytest.raises(GeoprepError, match="m.json: manifest does not match .*/schema: missing"):
        parse_manifest('{"formats": ["parquet"]}', "m.json")


def test_bad_sources_name_what_is_wrong(shards, tmp_path):
    with pytest.raises(GeoprepError, match="no such shard file"):
        resolve_shards(tmp_path / "nothing")
    with pytest.raises(GeoprepError, match="no manifest: run `geoprep build-shards`"):
        resolve_shards(tmp_path)
    with pytest.raises(GeoprepError, match=r"split\(s\) \['val'\] not in the manifest"):
        resolve_shards(shards, split="val")
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(GeoprepError, match="not a shard file"):
        resolve_shards(tmp_path / "a.txt")
    with pytest.raises(GeoprepError, match="cannot open URI"):
        resolve_shards("nosuchscheme://bucket/shards")


def _rewrite_version(src: Path, dst: Path, version: str) -> None:
    if src.suffix == ".parquet":
        table = pq.read_table(src)
        meta = {**table.schema.metadata, b"geoprep.schema_version": version.encode()}
        pq.write_table(table.replace_schema_metadata(meta), dst)
    else:
        shutil.copy(src, dst)
        with h5py.File(dst, "a") as f:
            f.attrs["geoprep.schema_version"] = version


@pytest.mark.parametrize("fmt", ["parquet", "hdf5"])
def test_another_schema_version_is_refused_naming_file_and_versions(shards, tmp_path, fmt):
    shard = resolve_shards(shards, fmt=fmt)[0]
    bad = tmp_path / f"old{Path(shard.path).suffix}"
    _rewrite_version(Path(shard.path), bad, "1")  # the schema before v2
    with pytest.raises(GeoprepError, match="version '1', but this geoprep reads version 2") as info:
        list(iter_records(bad))
    assert str(bad) in str(info.value)


def test_a_manifest_count_that_differs_from_the_file_is_refused(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    doc = json.loads((copy / "manifest.json").read_text())
    doc["splits"]["train"]["shards"][0]["samples"] += 1
    (copy / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(GeoprepError, match="the manifest says 4"):
        list(iter_records(copy))


def test_decode_native_sample(shards):
    record = next(iter_records(shards))
    sample = decode_sample(record, "png", "both")
    expected = cv2.imdecode(np.frombuffer(record["image"]["bytes"], np.uint8), cv2.IMREAD_COLOR)
    for name in ("image", "image_stereo", "image_prev", "image_next"):
        assert sample[name].shape == (3, 64, 160) and sample[name].dtype == torch.uint8
    assert torch.equal(sample["image"], torch.from_numpy(expected[..., ::-1].copy()).permute(2, 0, 1))
    assert sample["mask"].shape == (64, 160) and sample["mask"].dtype == torch.uint8
    depth = sample["depth"].numpy()
    assert depth.shape == (64, 160) and depth.dtype == np.float32
    flat = depth.ravel()
    np.testing.assert_array_equal(np.flatnonzero(flat), record["depth_index"])
    np.testing.assert_allclose(flat[record["depth_index"]], record["depth_value"] / 256.0)
    assert sample["K"].dtype == torch.float32 and sample["T_next_cur"].shape == (4, 4)
    sparse = decode_sample(record, "png", "both", depth="sparse")
    dense = np.zeros(64 * 160, np.float32)  # the sparse layout, densified by hand
    dense[sparse["depth_index"].numpy()] = np.asarray(record["depth_value"], np.float32) / 256
    assert "depth" not in sparse and torch.equal(torch.from_numpy(dense.reshape(64, 160)),
                                                 sample["depth"])
    batch = decode_batch([record, record], "png", "both", depth="sparse")
    assert batch["image"].shape == (2, 3, 64, 160) and batch["frame"].dtype == torch.int64
    assert isinstance(batch["depth_index"], list) and batch["drive"] == [record["drive"]] * 2


def test_stereo_mode_without_stereo_image_is_refused(shards):
    record = next(iter_records(shards))
    decode_sample({**record, "image_prev": None}, "png", "stereo")  # not needed in stereo
    with pytest.raises(GeoprepError, match="'image_stereo' is null"):
        decode_sample({**record, "image_stereo": None}, "png", "stereo")


@pytest.mark.parametrize("codec, formats", [("raw", ("parquet",)), ("jpeg", ("parquet", "hdf5"))])
def test_resized_shards_decode_at_the_stored_size(tmp_path_factory, shards, codec, formats):
    resized = built_shards(tmp_path_factory, resize=(80, 32), codec=codec, formats=formats)
    counts, got_codec, mode = shard_layout(resolve_shards(resized))
    assert (sum(counts), got_codec, mode) == (SAMPLES, codec, "both")
    native = {(r["drive"], r["frame"], r["side"]): r for r in iter_records(shards)}
    for fmt in formats:
        for record in iter_records(resized, fmt=fmt):
            sample = decode_sample(record, codec, mode)
            assert sample["image"].shape == (3, 32, 80) and sample["mask"].shape == (32, 80)
            assert sample["depth"].shape == (64, 160)  # depth stays native
            source = native[(record["drive"], record["frame"], record["side"])]
            rgb = cv2.imdecode(np.frombuffer(source["image"]["bytes"], np.uint8),
                               cv2.IMREAD_COLOR)[..., ::-1]
            small = cv2.resize(rgb, (80, 32), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
            error = np.abs(sample["image"].numpy().astype(int) - small).mean()
            assert error < (0.01 if codec == "raw" else 6.0), error


def test_a_shard_opens_with_plain_pyarrow_and_pandas(shards):
    path = sorted((shards / "train").glob("*.parquet"))[0]
    frame = pq.read_table(path).to_pandas()
    row = frame.iloc[0]
    assert pq.read_schema(path).metadata[b"geoprep.schema_version"] == b"2"
    image = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (64, 160, 3)
    K = np.asarray(row["K"]).reshape(3, 3)
    assert K[2, 2] == 1 and K[0, 0] > 0
    width, height = row["depth_size"]
    depth = np.zeros(height * width, np.float32)
    depth[np.asarray(row["depth_index"])] = np.asarray(row["depth_value"]) / 256.0
    record = next(iter_records(path))
    assert np.array_equal(depth.reshape(height, width),
                          decode_sample(record, "png", "both")["depth"].numpy())


def test_a_shard_opens_with_plain_h5py(shards):
    path = sorted((shards / "train").glob("*.h5"))[0]
    record = next(iter_records(path))
    with h5py.File(path, "r") as f:
        assert f.attrs["geoprep.schema_version"] == "2"
        assert f.attrs["geoprep.image_codec"] == "png"
        assert f["image/bytes"][0].tobytes() == record["image"]["bytes"]
        assert f["drive"].asstr()[0] == record["drive"]
        np.testing.assert_array_equal(f["K"][0].reshape(3, 3), record["K"])
        np.testing.assert_array_equal(f["depth_value"][0], record["depth_value"])
        assert bool(f["valid/T_prev_cur"][0])


def _hf_list(datasets, dtype: str, length: int = -1):
    """The ``datasets`` feature of a list of ``dtype``: ``List`` since datasets 4,
    ``Sequence`` before (the dev floor is 2.14)."""
    kind = getattr(datasets, "List", datasets.Sequence)
    return kind(datasets.Value(dtype), length=length)


def test_parquet_shards_load_with_hugging_face_datasets(shards, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets", reason="Hugging Face datasets not installed "
                                   "(optional test dependency)")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    files = sorted(str(p) for p in (shards / "train").glob("*.parquet"))
    ds = datasets.load_dataset("parquet", data_files=files, split="train",
                               cache_dir=str(tmp_path / "hf"))
    assert len(ds) == SAMPLES
    written = json.loads(pq.read_schema(files[0]).metadata[b"huggingface"])["info"]["features"]
    # every column, lists ("Sequence") included, loads as the feature the shard declares
    assert ds.features == datasets.Features.from_dict(written)
    for name in ("image", "image_stereo", "mask"):
        assert isinstance(ds.features[name], datasets.Image), name
    assert ds.features["K"] == _hf_list(datasets, "float64", 9)
    assert ds.features["depth_index"] == _hf_list(datasets, "uint32")
    record = next(iter_records(files[0]))
    row = ds[0]
    assert (row["drive"], row["frame"], row["side"]) == \
        (record["drive"], record["frame"], record["side"])
    assert np.asarray(row["K"]).reshape(3, 3).tolist() == record["K"].tolist()
    assert row["depth_index"] == record["depth_index"].tolist()
    assert row["depth_value"] == record["depth_value"].tolist()
    for name in ("image", "image_stereo"):
        bgr = cv2.imdecode(np.frombuffer(record[name]["bytes"], np.uint8), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(np.asarray(row[name].convert("RGB")), bgr[..., ::-1])
    mask = cv2.imdecode(np.frombuffer(record["mask"]["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(np.asarray(row["mask"]), mask)


def test_reader_closes_and_reports_its_layout(shards):
    shard = resolve_shards(shards)[0]
    with ShardReader(shard) as reader:
        assert (reader.codec, reader.mode, reader.num_rows) == ("png", "both", 3)
        tail = list(reader.iter_records(1))
        assert [r["frame"] for r in tail] == [r["frame"] for r in list(reader.iter_records())[1:]]


def _writer_row(record: dict) -> dict:
    """A record of the reader back in the writer's form (matrices as row-major lists)."""
    return {k: v.ravel().tolist() if k in ("K", "gravity_cam", "T_prev_cur", "T_next_cur")
            and v is not None else v for k, v in record.items()}


@pytest.fixture(scope="module")
def missing_neighbour(shards, tmp_path_factory) -> Path:
    """Parquet and HDF5 shards of the fixture's records, where the first lacks its
    previous frame's pose and the second its next (as a frame whose neighbour's OXTS
    packet is missing): poses null among poses that are not."""
    records = [_writer_row(r) for r in iter_records(shards, fmt="parquet")][:4]
    records[0]["T_prev_cur"] = None
    records[1]["T_next_cur"] = None
    out = tmp_path_factory.mktemp("missing-neighbour")
    schema = record_schema("png", "both")
    table = records_table(records, schema, out)
    for shard in (ParquetShard(out / "s.parquet", schema, "blake3"),
                  Hdf5Shard(out / "s.h5", schema, "blake3")):
        shard.write(table)
        shard.close()
    return out


def test_a_shard_with_a_missing_neighbour_opens_with_plain_pyarrow_and_pandas(
        shards, missing_neighbour):
    """Null poses read back with pyarrow's own Parquet reader (at pyarrow < 26 a null
    fixed-size list did not: apache/arrow GH-35692; the poses are variable-size lists
    since schema v2), as None in pandas, and alike through geoprep's readers."""
    path = missing_neighbour / "s.parquet"
    frame = pq.read_table(path).to_pandas()
    assert frame["T_prev_cur"][0] is None and frame["T_next_cur"][1] is None
    kept = list(iter_records(path))
    assert kept[0]["T_prev_cur"] is None and kept[1]["T_next_cur"] is None
    np.testing.assert_array_equal(np.asarray(frame["T_next_cur"][0]).reshape(4, 4),
                                  kept[0]["T_next_cur"])
    originals = list(iter_records(shards, fmt="parquet"))[:4]
    np.testing.assert_array_equal(kept[2]["T_prev_cur"], originals[2]["T_prev_cur"])
    assert all(_equal(a, b) for a, b in zip(kept, iter_records(missing_neighbour / "s.h5")))
    assert read_hdf5_table(missing_neighbour / "s.h5").equals(pq.read_table(path))
    with h5py.File(missing_neighbour / "s.h5", "r") as f:  # the HDF5 layout is unchanged
        assert f["T_prev_cur"].shape == (4, 16) and np.isnan(f["T_prev_cur"][0]).all()
        assert f["valid/T_prev_cur"][:].tolist() == [False, True, True, True]


def test_a_shard_with_a_missing_neighbour_loads_with_hugging_face_datasets(
        missing_neighbour, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets", reason="Hugging Face datasets not installed "
                                   "(optional test dependency)")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    ds = datasets.load_dataset("parquet", data_files=[str(missing_neighbour / "s.parquet")],
                               split="train", cache_dir=str(tmp_path / "hf"))
    assert ds[0]["T_prev_cur"] is None and ds[1]["T_next_cur"] is None
    assert len(ds[0]["T_next_cur"]) == 16
    assert ds.features["T_prev_cur"] == _hf_list(datasets, "float64")
