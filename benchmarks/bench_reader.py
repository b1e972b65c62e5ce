"""Reader throughput: geoprep's ``ShardDataset`` against Hugging Face ``datasets``,
MosaicML streaming (MDS) and webdataset on the same records, in the same run.

Builds (or reuses, ``--workdir``) a synthetic workdir of two drives of ``--frames``
frames at ``--size``, shards it with ``--resize`` (raw uint8 images, mode both, Parquet
and HDF5), then converts the shards into each peer's format inside the benchmark:

  geoprep          ShardDataset over the Parquet shards, and over the HDF5 shards
  HF datasets      ``load_dataset("parquet")`` of the same files (its Arrow cache),
                   a map-style dataset decoding each row
  MDS              the records written with ``streaming.MDSWriter`` (uncompressed),
                   read by a ``StreamingDataset`` decoding each sample
  webdataset       the records written as tar shards (``webdataset.ShardWriter``), read
                   by ``webdataset.WebDataset`` with a shuffle buffer, decoding each sample
  folder-of-PNG    the usual map-style loader of the native PNGs (PIL, LANCZOS resize at
                   load, as monodepth2), for the ratio against a plain folder

Every loader yields batches of ``--batch-size`` through a ``torch`` DataLoader: four
images (B, 3, H, W) uint8, the mask (B, H, W) uint8, dense depth (B, Hd, Wd) float32
metres, K (B, 3, 3), gravity (B, 3), poses (B, 4, 4) float32. The peers decode a sample
with one shared function (raw bytes -> channels-first copies, the mask PNG with OpenCV,
the depth scattered into a zeroed map) and batch with torch's default collate. One
unshuffled batch of each loader is checked bit-identical to geoprep's (folder-of-PNG
excepted: it resizes the native PNGs itself).

Printed: per loader and DataLoader workers (``--workers``, default 0 and 2) samples/s
best / median over ``--rounds`` alternating rounds of one shuffled epoch each (worker
start-up included), the ratio to geoprep's Parquet reader, and the median time to the
first batch (from ``iter(loader)``; datasets made beforehand); with them, at 0 workers,
the floor: the same per-sample decode from the records' fields in memory, alone and
with torch's collate into batches.

The peers are benchmark-only dependencies, in their own venv (``import streaming``
needs torchvision, and PyPI's torchvision does not import beside the CPU torch wheel of
the repo's venv; torch 2.14.1 + torchvision 0.29.1 is a matching pair):

  python3.11 -m venv scratch/peers
  scratch/peers/bin/pip install -r benchmarks/requirements-peers.txt -e .
  scratch/peers/bin/python benchmarks/bench_reader.py [--frames 35] [--rounds 5]

A peer that is not installed is skipped, saying so. Usage:
  python benchmarks/bench_reader.py [--frames 35] [--size 1242x375] [--resize 640x192]
      [--batch-size 8] [--workers 0 2] [--rounds 5] [--workdir DIR] [--no-folder]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, default_collate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.shards.dataset import ShardDataset  # noqa: E402
from geoprep.shards.reader import iter_records  # noqa: E402
from geoprep.shards.schema import SCHEMA_VERSION  # noqa: E402
from geoprep.stages.depth import DepthOptions, run_depth  # noqa: E402
from geoprep.stages.oracle import synth_workdir  # noqa: E402
from geoprep.stages.shards import ShardOptions, run_build_shards  # noqa: E402
from geoprep.workdir import depth_png_path  # noqa: E402

IMAGES = ("image", "image_stereo", "image_prev", "image_next")
SHAPES = {"K": (3, 3), "gravity_cam": (3,), "T_prev_cur": (4, 4), "T_next_cur": (4, 4)}
COMPARED = IMAGES + ("mask", "depth") + tuple(SHAPES)
ARRAYS = {"image_size": np.int32, "depth_size": np.int32, "K": np.float64,
          "gravity_cam": np.float64, "T_prev_cur": np.float64, "T_next_cur": np.float64,
          "depth_index": np.uint32, "depth_value": np.uint16}
"""The stored non-image fields and their dtypes (as in the shards)."""
CAMERA = {"l": 2, "r": 3}
FOLDER_GOAL = 5.0
FLOOR = ("floor: decode", "floor: +collate")
PEERS = ("HF datasets", "MDS", "webdataset")
Epoch = Callable[[], Iterable[dict]]


# -- the records and the one per-sample decode the peers share ----------------------
def stored_fields(record: dict[str, Any]) -> dict[str, Any]:
    """A record's stored fields as the peers keep them: image and mask bytes, arrays."""
    out: dict[str, Any] = {name: record[name]["bytes"] for name in (*IMAGES, "mask")}
    out.update({name: np.asarray(record[name], dtype) for name, dtype in ARRAYS.items()})
    return out


def decode_fields(fields: dict[str, Any]) -> dict[str, torch.Tensor]:
    """One sample's tensors from its stored fields (raw RGB image bytes, mask PNG bytes,
    sparse depth * 256): what every peer loader runs per sample."""
    width, height = (int(v) for v in fields["image_size"])
    out = {}
    for name in IMAGES:
        rgb = np.frombuffer(fields[name], np.uint8).reshape(height, width, 3)
        out[name] = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))
    out["mask"] = torch.from_numpy(cv2.imdecode(np.frombuffer(fields["mask"], np.uint8),
                                                cv2.IMREAD_UNCHANGED))
    depth_w, depth_h = (int(v) for v in fields["depth_size"])
    depth = np.zeros(depth_w * depth_h, np.float32)
    depth[np.asarray(fields["depth_index"], np.int64)] = \
        np.asarray(fields["depth_value"], np.float32) / 256.0
    out["depth"] = torch.from_numpy(depth.reshape(depth_h, depth_w))
    for name, shape in SHAPES.items():
        out[name] = torch.from_numpy(np.asarray(fields[name], np.float32).reshape(shape))
    return out


class Decoded(Dataset):
    """A map-style dataset decoding ``rows(i)`` (stored fields) with :func:`decode_fields`."""

    def __init__(self, count: int, rows: Callable[[int], dict[str, Any]]):
        self.count, self.rows = count, rows

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return decode_fields(self.rows(index))


# -- peers: conversion and loaders ----------------------------------------------------
def hf_loader(files: list[str], cache: Path, batch: int) -> Callable[[int, bool], DataLoader]:
    import datasets

    table = datasets.load_dataset("parquet", data_files=files, split="train",
                                  cache_dir=str(cache))
    table = table.cast_column("mask", datasets.Image(decode=False))
    table = table.select_columns([*IMAGES, "mask", *ARRAYS])

    def row(index: int) -> dict[str, Any]:
        item = table[index]
        return {k: v["bytes"] if isinstance(v, dict) else v for k, v in item.items()}

    return lambda workers, shuffle: DataLoader(Decoded(len(table), row), batch_size=batch,
                                               shuffle=shuffle, num_workers=workers)


def mds_loader(records: list[dict[str, Any]], out: Path, batch: int
               ) -> Callable[[int, bool], DataLoader]:
    from streaming import MDSWriter, StreamingDataset
    from streaming.base.util import clean_stale_shared_memory

    clean_stale_shared_memory()  # what an interrupted earlier run left
    columns = {**{name: "bytes" for name in (*IMAGES, "mask")},
               **{name: f"ndarray:{np.dtype(dtype).name}" for name, dtype in ARRAYS.items()}}
    with MDSWriter(out=str(out / "mds"), columns=columns) as writer:
        for record in records:
            writer.write(stored_fields(record))

    class Samples(StreamingDataset):
        def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
            return decode_fields(super().__getitem__(index))

    # a StreamingDataset serves one DataLoader worker count (its shared state is sized
    # by it), and a local folder one StreamingDataset per process: a copy for each
    made: dict[tuple[int, bool], StreamingDataset] = {}

    def loader(workers: int, shuffle: bool) -> DataLoader:
        if (workers, shuffle) not in made:
            local = out / f"mds-{workers}-{shuffle}"
            shutil.copytree(out / "mds", local)
            made[workers, shuffle] = Samples(local=str(local), batch_size=batch,
                                             shuffle=shuffle)
        return DataLoader(made[workers, shuffle], batch_size=batch, num_workers=workers)
    return loader


def wds_loader(records: list[dict[str, Any]], out: Path, batch: int
               ) -> Callable[[int, bool], DataLoader]:
    import webdataset as wds

    (out / "wds").mkdir()
    with wds.ShardWriter(str(out / "wds" / "%05d.tar"), maxcount=16, verbose=0) as writer:
        for i, record in enumerate(records):
            fields = stored_fields(record)
            writer.write({"__key__": f"{i:06d}",
                          **{f"{k.lower()}.bin": v if isinstance(v, bytes) else v.tobytes()
                             for k, v in fields.items()}})
    urls = sorted(str(p) for p in (out / "wds").glob("*.tar"))

    def decode(sample: dict[str, Any]) -> dict[str, torch.Tensor]:
        fields = {k: sample[f"{k}.bin"] for k in (*IMAGES, "mask")}  # wds lower-cases keys
        fields.update({k: np.frombuffer(sample[f"{k.lower()}.bin"], t) for k, t in ARRAYS.items()})
        return decode_fields(fields)

    def loader(workers: int, shuffle: bool) -> DataLoader:
        data = wds.WebDataset(urls, shardshuffle=len(urls) if shuffle else False,
                              empty_check=False)
        data = (data.shuffle(64) if shuffle else data).map(decode)
        return DataLoader(data, batch_size=batch, num_workers=workers)
    return loader


class PngFolder(Dataset):
    """Map-style folder-of-PNG dataset: per sample, PIL opens the 4 images, the mask and
    the KITTI depth PNG and resizes images (LANCZOS) and mask (nearest) to ``resize``."""

    def __init__(self, items: list[dict[str, Path]], resize: tuple[int, int]):
        self.items, self.resize = items, resize

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        from PIL import Image

        item = self.items[index]
        out = {}
        for name in IMAGES:
            image = Image.open(item[name]).convert("RGB").resize(self.resize, Image.LANCZOS)
            out[name] = torch.from_numpy(np.asarray(image)).permute(2, 0, 1)
        mask = Image.open(item["mask"]).resize(self.resize, Image.NEAREST)
        out["mask"] = torch.from_numpy(np.asarray(mask))
        depth = np.asarray(Image.open(item["depth"]), dtype=np.float32) / 256.0
        out["depth"] = torch.from_numpy(depth)
        return out


def folder_loader(records: list[dict[str, Any]], raw: Path, work: Path,
                  resize: tuple[int, int], batch: int) -> Callable[[int, bool], DataLoader]:
    items = []
    for record in records:
        item = {name: raw / record[name]["path"] for name in IMAGES}
        item["mask"] = work / record["mask"]["path"]
        item["depth"] = depth_png_path(work, record["drive"], CAMERA[record["side"]],
                                       record["frame"])
        items.append(item)
    return lambda workers, shuffle: DataLoader(PngFolder(items, resize), batch_size=batch,
                                               shuffle=shuffle, num_workers=workers)


# -- timing -----------------------------------------------------------------------------
def timed_epoch(loader: Iterable[dict]) -> tuple[float, float]:
    """(samples/s of one full pass, seconds to the first batch), from ``iter(loader)``."""
    start = time.perf_counter()
    first, count = None, 0
    for batch in loader:
        first = first if first is not None else time.perf_counter() - start
        count += len(batch["image"])
    return count / (time.perf_counter() - start), first or 0.0


def floor_loaders(records: list[dict[str, Any]], batch: int
                  ) -> dict[str, Callable[[int, bool], Iterable[dict]]]:
    """The floor, in one process from the records' stored fields in memory: the per-sample
    decode alone (batches of ``batch`` decoded samples, not stacked), and decode + collate."""
    fields = [stored_fields(r) for r in records]

    def decode(workers: int, shuffle: bool) -> Iterator[dict]:
        for i in range(0, len(fields), batch):
            yield {"image": [decode_fields(f) for f in fields[i:i + batch]]}

    def collate(workers: int, shuffle: bool) -> Iterator[dict]:
        for i in range(0, len(fields), batch):
            yield default_collate([decode_fields(f) for f in fields[i:i + batch]])
    return {FLOOR[0]: decode, FLOOR[1]: collate}


def check_identical(batches: dict[str, dict[str, Any]]) -> list[str]:
    """The loaders whose first unshuffled batch differs from geoprep's (dtype, shape or a
    byte) in any compared key."""
    reference = batches["geoprep"]
    bad = []
    for name, batch in batches.items():
        for key in COMPARED:
            a, b = reference[key], batch[key]
            if a.dtype != b.dtype or a.shape != b.shape or not torch.equal(a, b):
                bad.append(f"{name}: {key}")
    return bad


def build(root: Path, frames: int, size: tuple[int, int], resize: tuple[int, int],
          workers: int) -> tuple[Path, Path]:
    """(raw root, workdir) of the synthetic drives, shards built in ``workdir/shards``
    (reused when already there, rebuilt when of another record schema version)."""
    raw, work = root / "raw", root / "work"
    manifest = work / "shards" / "manifest.json"
    if not manifest.is_file():
        raw, work = synth_workdir(root, frames=frames, drives=(1, 2), size=size)
        run_depth(raw, work, DepthOptions(cameras=(2, 3), workers=workers), progress=False)
    elif json.loads(manifest.read_text()).get("schema_version") == SCHEMA_VERSION:
        return raw, work
    run_build_shards(raw, work, ShardOptions(samples_per_shard=16, val_fraction=0.0,
                                             workers=workers, resize=resize,
                                             formats=("parquet", "hdf5")),
                     progress=False, command="bench_reader")
    return raw, work


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=35)
    parser.add_argument("--size", default="1242x375")
    parser.add_argument("--resize", default="640x192")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--workdir", type=Path, default=None,
                        help="build here, or reuse the build already there")
    parser.add_argument("--no-folder", action="store_true", help="skip folder-of-PNG")
    args = parser.parse_args()
    batch = args.batch_size
    size = tuple(int(v) for v in args.size.split("x"))
    resize = tuple(int(v) for v in args.resize.split("x"))
    torch.set_num_threads(1)
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        raw, work = build(args.workdir or scratch / "build", args.frames, size, resize, 2)
        shards = work / "shards"
        records = list(iter_records(shards))
        files = sorted(str(p) for p in (shards / "train").glob("*.parquet"))
        loaders: dict[str, Callable[[int, bool], Iterable[dict]]] = {}
        for fmt in ("parquet", "hdf5"):
            def geoprep(workers: int, shuffle: bool, fmt: str = fmt) -> Iterable[dict]:
                dataset = ShardDataset(shards, batch_size=batch, num_workers=workers, fmt=fmt,
                                       shuffle=shuffle)
                return dataset.loader()
            loaders["geoprep" if fmt == "parquet" else "geoprep HDF5"] = geoprep
        skipped = []
        for name, make in (("HF datasets", lambda: hf_loader(files, scratch / "hf", batch)),
                           ("MDS", lambda: mds_loader(records, scratch, batch)),
                           ("webdataset", lambda: wds_loader(records, scratch, batch))):
            try:
                loaders[name] = make()
            except ImportError as error:
                skipped.append(f"{name} ({error.name} not installed)")
        if not args.no_folder:
            loaders["folder-of-PNG"] = folder_loader(records, raw, work, resize, batch)

        firsts = {name: next(iter(make(0, False))) for name, make in loaders.items()
                  if name != "folder-of-PNG"}
        differ = check_identical(firsts)
        loaders.update(floor_loaders(records, batch))
        settings = [(name, w) for w in args.workers for name in loaders
                    if name not in FLOOR or w == 0]
        for name, workers in settings:  # warm-up: page cache, worker imports
            timed_epoch(loaders[name](workers, True))
        rates: dict[tuple[str, int], list[float]] = {s: [] for s in settings}
        ttfb: dict[tuple[str, int], list[float]] = {s: [] for s in settings}
        for round_ in range(args.rounds):
            for setting in settings if round_ % 2 == 0 else settings[::-1]:
                rate, first = timed_epoch(loaders[setting[0]](setting[1], True))
                rates[setting].append(rate)
                ttfb[setting].append(first)
    load = os.getloadavg()
    print(f"{len(records)} samples (2 drives x {args.frames} frames {args.size} -> "
          f"{args.resize} raw, mode both), batch {batch}, {args.rounds} alternating rounds "
          f"of one shuffled epoch; load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"torch {torch.__version__}")
    for line in skipped:
        print(f"  skipped: {line}")
    print("  one unshuffled batch bit-identical across " + ", ".join(firsts) + ": "
          + ("yes" if not differ else "NO: " + "; ".join(differ)))
    print(f"  {'loader':16s} {'workers':>7s} {'best':>7s} {'median':>7s} {'vs geoprep':>11s} "
          f"{'1st batch s':>11s}")
    best = {s: max(r) for s, r in rates.items()}
    median = {s: statistics.median(r) for s, r in rates.items()}
    for name, workers in settings:
        first = "" if name in FLOOR else f"{statistics.median(ttfb[name, workers]):11.3f}"
        print(f"  {name:16s} {workers:7d} {best[name, workers]:7.0f} {median[name, workers]:7.0f} "
              f"{median[name, workers] / median['geoprep', workers]:11.2f} {first}")
    print("  ratios, best / median:")
    for workers in args.workers:
        ours = ("geoprep", workers)
        peers = [(n, workers) for n in PEERS if n in loaders]
        if peers:
            top = max(peers, key=lambda p: median[p])
            print(f"  {workers} workers: geoprep / fastest peer ({top[0]}) "
                  f"{best[ours] / max(best[p] for p in peers):.2f} / "
                  f"{median[ours] / median[top]:.2f} (goal > 1)")
            print(f"  {workers} workers: time to first batch, geoprep / MDS "
                  f"{statistics.median(ttfb[ours]) / statistics.median(ttfb['MDS', workers]):.2f}"
                  " (goal <= 1)" if ("MDS", workers) in ttfb else "")
        if workers == 0:
            floor = (FLOOR[1], 0)
            print(f"  0 workers: geoprep / decode + collate floor {best[ours] / best[floor]:.2f} / "
                  f"{median[ours] / median[floor]:.2f} (goal >= 0.80)")
        if ("folder-of-PNG", workers) in rates:
            ratio = median[ours] / median["folder-of-PNG", workers]
            print(f"  {workers} workers: geoprep / folder-of-PNG {ratio:.1f}x "
                  f"(goal >= {FOLDER_GOAL:.0f}x)")
    print(json.dumps({"rates": {f"{n}|{w}": r for (n, w), r in rates.items()},
                      "first_batch_s": {f"{n}|{w}": t for (n, w), t in ttfb.items()}}))


if __name__ == "__main__":
    main()
