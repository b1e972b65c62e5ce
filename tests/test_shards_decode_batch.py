"""The batch decoder (``decode_batch``, the path of ``ShardDataset``): each batch equals,
bit for bit, a reference decode of the same records done the plain way (each record
decoded on its own with OpenCV and numpy, then stacked and padded), with and without
DataLoader workers (shared-memory batches), for native PNG, raw and on-the-fly resized
shards, both formats, dense and sparse depth, and batches mixing image sizes."""

from __future__ import annotations

import shutil
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.geometry.intrinsics import resized_intrinsics
from geoprep.shards.dataset import ShardDataset
from geoprep.shards.decode import batch_fields, decode_batch
from geoprep.shards.reader import Row, ShardReader, iter_records
from geoprep.shards.source import resolve_shards
from tests.reader_fixtures import SAMPLES, built_shards

VIEWS = {"both": ("image", "image_next", "image_prev", "image_stereo"),
         "stereo": ("image", "image_stereo"), "mono": ("image", "image_next", "image_prev")}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return built_shards(tmp_path_factory)


@pytest.fixture(scope="module")
def raw_shards(tmp_path_factory):
    return built_shards(tmp_path_factory, resize=(80, 32), codec="raw")


def _rgb(data: bytes, codec: str, size: tuple[int, int]) -> np.ndarray:
    if codec == "raw":
        return np.frombuffer(data, np.uint8).reshape(size[1], size[0], 3)
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _reference_sample(record: dict[str, Any], codec: str, views: str,
                      resize_to: tuple[int, int] | None) -> dict[str, np.ndarray]:
    size = tuple(record["image_size"])
    target = resize_to if resize_to is not None and resize_to != size else None
    out = {}
    for name in VIEWS[views]:
        rgb = _rgb(record[name]["bytes"], codec, size)
        if target is not None:
            rgb = cv2.resize(np.ascontiguousarray(rgb), target, interpolation=cv2.INTER_AREA)
        out[name] = rgb.transpose(2, 0, 1).copy()
    mask = cv2.imdecode(np.frombuffer(record["mask"]["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
    out["mask"] = mask if target is None else cv2.resize(mask, target,
                                                         interpolation=cv2.INTER_NEAREST_EXACT)
    K = np.asarray(record["K"], np.float32)
    out["K"] = K if target is None else resized_intrinsics(K, size, target).astype(np.float32)
    for name in ("gravity_cam",) + (("T_prev_cur", "T_next_cur") if views != "stereo" else ()):
        out[name] = np.asarray(record[name], np.float32)
    width, height = record["depth_size"]
    depth = np.zeros(width * height, np.float32)
    depth[record["depth_index"]] = record["depth_value"].astype(np.float32) / 256.0
    out["depth"] = depth.reshape(height, width)
    out["image_size"] = np.array(target or size, np.int64)
    out["depth_size"] = np.array(record["depth_size"], np.int64)
    return out


def _padded(arrays: list[np.ndarray], fill: int) -> np.ndarray:
    shape = np.max([a.shape for a in arrays], axis=0)
    out = np.full((len(arrays), *shape), fill, arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[(i, *(slice(0, n) for n in a.shape))] = a
    return out


def _assert_reference(batch: dict[str, Any], records: list[dict[str, Any]], codec: str,
                      views: str, resize_to: tuple[int, int] | None = None) -> None:
    """``batch`` is the plain decode of ``records``: same keys in the same order, dtypes,
    shapes and bytes."""
    samples = [_reference_sample(r, codec, views, resize_to) for r in records]
    keys = (["date", "drive", "frame", "side", "split", *VIEWS[views], "mask", "K",
             "gravity_cam"] + (["T_prev_cur", "T_next_cur"] if views != "stereo" else [])
            + ["baseline_m", "image_size", "depth_size", "depth"])
    assert list(batch) == keys
    for name in ("date", "drive", "side", "split"):
        assert batch[name] == [r[name] for r in records]
    assert torch.equal(batch["frame"], torch.tensor([r["frame"] for r in records]))
    assert torch.equal(batch["baseline_m"], torch.tensor([r["baseline_m"] for r in records],
                                                         dtype=torch.float32))
    for name in keys[5:]:
        if name == "baseline_m":
            continue
        expected = _padded([s[name] for s in samples], 255 if name == "mask" else 0)
        got = batch[name]
        assert got.dtype == torch.from_numpy(expected).dtype and got.is_contiguous(), name
        assert got.shape == expected.shape and np.array_equal(got.numpy(), expected), name


def _by_key(root, fmt="parquet") -> dict[tuple, dict[str, Any]]:
    return {(r["drive"], r["frame"], r["side"]): r for r in iter_records(root, fmt=fmt)}


def _records_of(batch, records) -> list[dict[str, Any]]:
    return [records[k] for k in zip(batch["drive"], batch["frame"].tolist(), batch["side"])]


@pytest.mark.parametrize("fmt, workers, views", [("parquet", 0, None), ("parquet", 2, None),
                                                 ("hdf5", 2, None), ("parquet", 0, "stereo"),
                                                 ("hdf5", 0, "mono")])
def test_dataset_batches_equal_the_plain_decode(shards, fmt, workers, views):
    records = _by_key(shards, fmt)
    ds = ShardDataset(shards, batch_size=3, num_workers=workers, fmt=fmt, views=views, seed=4)
    seen = 0
    for batch in ds.batches(0):
        _assert_reference(batch, _records_of(batch, records), "png", views or "both")
        seen += len(batch["frame"])
    assert seen == SAMPLES


@pytest.mark.parametrize("workers", [0, 2])
def test_raw_and_resized_on_the_fly_batches_equal_the_plain_decode(shards, raw_shards, workers):
    raw = _by_key(raw_shards)
    for batch in ShardDataset(raw_shards, batch_size=4, num_workers=workers).batches(0):
        _assert_reference(batch, _records_of(batch, raw), "raw", "both")
    native = _by_key(shards)
    ds = ShardDataset(shards, batch_size=4, num_workers=workers, resize_to=(96, 40))
    for batch in ds.batches(1):
        _assert_reference(batch, _records_of(batch, native), "png", "both", (96, 40))


@pytest.mark.parametrize("sizes", ["LSLL", "SLSL", "SSLS"])
def test_a_batch_of_mixed_sizes_is_padded_like_the_plain_decode(tmp_path_factory, shards, sizes):
    """Larger rows after smaller ones (the batch grows) and smaller after larger (it is
    padded), given as a list or, as ``ShardDataset`` does, as rows still being read."""
    small = built_shards(tmp_path_factory, resize=(80, 32), codec="png", formats=("parquet",))
    records = {"L": iter_records(shards), "S": iter_records(small)}
    records = [next(records[size]) for size in sizes]
    batch = decode_batch(records, "png", "both")
    assert batch["image"].shape == (4, 3, 64, 160)
    assert batch["image_size"][sizes.index("S")].tolist() == [80, 32]
    _assert_reference(batch, records, "png", "both")
    fed = decode_batch(iter(records), "png", "both", count=4)
    assert all(torch.equal(fed[k], batch[k]) if isinstance(batch[k], torch.Tensor)
               else fed[k] == batch[k] for k in batch)


def test_block_rows_decode_like_records_and_sparse_depth(shards):
    shard = resolve_shards(shards)[0]
    with ShardReader(shard) as reader:
        block = next(reader.blocks(fields=batch_fields("both")))
        records = list(reader.iter_records())
    assert "scan_path" not in block and set(block["image"][0]) == {"bytes"}
    assert block["image"][0]["bytes"].dtype == np.uint8  # a view, not Python bytes
    assert block["image"][0]["bytes"].tobytes() == records[0]["image"]["bytes"]
    rows = [Row(block, i) for i in range(len(block["frame"]))]
    fast, plain = decode_batch(rows, "png", "both"), decode_batch(records, "png", "both")
    assert all(torch.equal(fast[k], plain[k]) if isinstance(fast[k], torch.Tensor)
               else fast[k] == plain[k] for k in plain)
    sparse = decode_batch(rows, "png", "both", depth="sparse")
    for i, record in enumerate(records):
        assert sparse["depth_index"][i].dtype == torch.int64
        assert torch.equal(sparse["depth_index"][i], torch.from_numpy(
            record["depth_index"].astype(np.int64)))
        dense = fast["depth"][i].reshape(-1)
        assert torch.equal(dense[sparse["depth_index"][i]], sparse["depth_value"][i])
    with pytest.raises(GeoprepError, match="frame 1 side l: record field 'image_stereo' is null"):
        decode_batch([{**records[0], "image_stereo": None}], "png", "stereo")


@pytest.mark.parametrize("workers", [0, 2])
def test_a_shard_that_cannot_be_read_stops_the_epoch_naming_it(shards, tmp_path, workers):
    """The next block is read in a thread: its error still reaches the caller."""
    root = tmp_path / "shards"
    shutil.copytree(shards, root)
    files = sorted((root / "train").glob("*.parquet"))
    bad = files[-1]
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    ds = ShardDataset(root, batch_size=2, num_workers=workers, shuffle=False)
    with pytest.raises(GeoprepError, match="cannot read parquet shard") as info:
        list(ds.batches(0))
    assert bad.name in str(info.value)
