"""Reader throughput: decoded samples/s into tensors from shards (ShardDataset) against
a folder-of-PNG loader over the same samples, both through a DataLoader with
``--workers`` workers, in the same run.

Builds a synthetic workdir (two drives of ``--frames`` frames at ``--size``, gravity,
truth masks, ``geoprep depth`` PNGs), then shards natively (PNG bytes copied) and with
``--resize`` (the build's default codec for resized images, raw uint8), mode both, and
times full shuffled epochs (best of ``--repeat``, worker start-up included) of:

  folder-of-PNG   the usual map-style Dataset: per sample, PIL opens the 4 images
                  (target, stereo, previous, next), the mask and the KITTI depth PNG,
                  and for resized training resizes the images (LANCZOS, as monodepth2)
                  and the mask (nearest) at load time; uint8 (3, H, W) tensors, depth in
                  metres, default collate
  folder (small)  the same loader over PNGs already resized to --resize (written once)
  shards          ShardDataset over the native / resized Parquet shards

A sample is the same in all three: 4 images (3, H, W) uint8, mask (H, W) uint8,
dense depth (375, 1242) float32. Goal: resized shards >= 5x folder-of-PNG. Usage:
  python benchmarks/bench_reader.py [--frames 22] [--size 1242x375] [--resize 640x192]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.shards.dataset import ShardDataset  # noqa: E402
from geoprep.shards.reader import iter_records  # noqa: E402
from geoprep.stages.depth import DepthOptions, run_depth  # noqa: E402
from geoprep.workdir import depth_png_path  # noqa: E402
from geoprep.stages.shards import ShardOptions, run_build_shards  # noqa: E402
from geoprep.stages.oracle import synth_workdir  # noqa: E402

GOAL = 5.0
IMAGES = ("image", "image_stereo", "image_prev", "image_next")
CAMERA = {"l": 2, "r": 3}


class PngFolder(Dataset):
    """Map-style folder-of-PNG dataset: ``items`` are per-sample dicts of file paths
    (``IMAGES``, ``mask``, ``depth``); ``resize`` (W, H) or None."""

    def __init__(self, items: list[dict[str, Path]], resize: tuple[int, int] | None):
        self.items, self.resize = items, resize

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = self.items[index]
        out = {}
        for name in IMAGES:
            image = Image.open(item[name]).convert("RGB")
            if self.resize is not None and image.size != self.resize:
                image = image.resize(self.resize, Image.LANCZOS)
            out[name] = torch.from_numpy(np.asarray(image)).permute(2, 0, 1)
        mask = Image.open(item["mask"])
        if self.resize is not None and mask.size != self.resize:
            mask = mask.resize(self.resize, Image.NEAREST)
        out["mask"] = torch.from_numpy(np.asarray(mask))
        depth = np.asarray(Image.open(item["depth"]), dtype=np.float32) / 256.0
        out["depth"] = torch.from_numpy(depth)
        return out


def folder_items(shards: Path, raw: Path, work: Path) -> list[dict[str, Path]]:
    """The files of each sample of the shards, as a folder-of-PNG loader would list them."""
    items = []
    for record in iter_records(shards):
        item = {name: raw / record[name]["path"] for name in IMAGES}
        item["mask"] = work / record["mask"]["path"]
        item["depth"] = depth_png_path(work, record["drive"], CAMERA[record["side"]],
                                       record["frame"])
        items.append(item)
    return items


def small_copies(items: list[dict[str, Path]], out: Path, size: tuple[int, int]
                 ) -> list[dict[str, Path]]:
    """Write each image and mask resized to ``size`` (INTER_AREA / nearest) as PNG."""
    copies = []
    for i, item in enumerate(items):
        copy = {"depth": item["depth"]}
        for name in (*IMAGES, "mask"):
            path = out / f"{i:05d}_{name}.png"
            flags = cv2.IMREAD_UNCHANGED if name == "mask" else cv2.IMREAD_COLOR
            interp = cv2.INTER_NEAREST_EXACT if name == "mask" else cv2.INTER_AREA
            cv2.imwrite(str(path), cv2.resize(cv2.imread(str(item[name]), flags), size,
                                              interpolation=interp))
            copy[name] = path
        copies.append(copy)
    return copies


def samples_per_s(epoch: Callable[[], Iterable[dict]], repeat: int) -> float:
    """Best samples/s over ``repeat`` full epochs (after a warm-up epoch)."""
    best = 0.0
    for trial in range(repeat + 1):
        start = time.perf_counter()
        count = sum(len(batch["image"]) for batch in epoch())
        rate = count / (time.perf_counter() - start)
        best = max(best, rate) if trial else best
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=22)
    parser.add_argument("--size", default="1242x375")
    parser.add_argument("--resize", default="640x192")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    resize = tuple(int(v) for v in args.resize.split("x"))
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        raw, work = synth_workdir(Path(tmp), frames=args.frames, drives=(1, 2), size=size)
        run_depth(raw, work, DepthOptions(cameras=(2, 3), workers=args.workers),
                  progress=False)
        built = {}
        for name, option in (("native", None), ("resized", resize)):
            out = Path(tmp) / name
            out.mkdir()
            for item in work.iterdir():
                (out / item.name).symlink_to(item)
            run_build_shards(raw, out, ShardOptions(samples_per_shard=16, val_fraction=0.0,
                                                    workers=args.workers, resize=option),
                             progress=False, command="bench")
            built[name] = out / "shards"
        items = folder_items(built["native"], raw, work)
        small_dir = Path(tmp) / "small"
        small_dir.mkdir()
        small = small_copies(items, small_dir, resize)

        def folder(entries, target) -> Callable[[], Iterable[dict]]:
            return lambda: DataLoader(PngFolder(entries, target), batch_size=args.batch_size,
                                      shuffle=True, num_workers=args.workers)

        def shards(root: Path) -> Callable[[], Iterable[dict]]:
            dataset = ShardDataset(root, batch_size=args.batch_size, num_workers=args.workers)
            return lambda: dataset.batches(0, start=0)

        rates = {
            "native": {"folder-of-PNG": samples_per_s(folder(items, None), args.repeat),
                       "shards": samples_per_s(shards(built["native"]), args.repeat)},
            "resized": {"folder-of-PNG": samples_per_s(folder(items, resize), args.repeat),
                        "folder (small)": samples_per_s(folder(small, resize), args.repeat),
                        "shards": samples_per_s(shards(built["resized"]), args.repeat)},
        }
    print(f"{len(items)} samples (2 drives x {args.frames} frames {args.size}, mode both), "
          f"{args.workers} DataLoader workers, batch {args.batch_size}, best of "
          f"{args.repeat} epochs")
    for name, row in rates.items():
        label = f"{name} ({args.resize}, raw codec)" if name == "resized" else \
            f"{name} ({args.size}, PNG bytes)"
        print(f"  {label}")
        base = row["folder-of-PNG"]
        for loader, rate in row.items():
            print(f"    {loader:15s} {rate:8.1f} samples/s  {rate / base:6.2f}x")
    ratio = rates["resized"]["shards"] / rates["resized"]["folder-of-PNG"]
    print(f"  resized shards vs folder-of-PNG: {ratio:.1f}x (goal >= {GOAL:.0f}x)")


if __name__ == "__main__":
    main()
