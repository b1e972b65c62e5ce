"""The dataset seam: a toy dataset with its own layout, implementing the protocol, runs
``gravity``, ``depth``, ``segment`` and ``build-shards`` to the same values as the KITTI
reader on the same drive."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow.parquet as pq

from geoprep.kitti.discovery import find_drives
from geoprep.kitti.raw import KittiRaw
from geoprep.stages.depth import DepthOptions, run_depth
from geoprep.stages.gravity import GravityOptions, run_gravity
from geoprep.stages.oracle import write_truth_masks
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.synth import run_synth
from tests.toy_dataset import toy_from_kitti

FRAMES = 4
MODEL = Path(__file__).resolve().parents[1] / "geoprep" / "models" / "demo_segmenter.onnx"
SAME = ("frame", "side", "split", "image", "image_stereo", "image_prev", "image_next",
        "image_size", "depth_size", "K", "baseline_m", "gravity_cam", "T_prev_cur",
        "T_next_cur", "mask", "depth_index", "depth_value")
"""Record columns that do not name the dataset (``date``, ``scan_path`` do)."""


def _chain(raw, work, dataset, synth, drive_name):
    """gravity, depth, oracle masks (from the synthetic truth under ``synth``) and
    build-shards of ``dataset`` (at ``raw``) into ``work``."""
    options = {"workers": 1}
    run_gravity(raw, work, GravityOptions(**options), progress=False, dataset=dataset)
    depth = run_depth(raw, work, DepthOptions(cameras=(2, 3), deskew=False, **options),
                      progress=False, dataset=dataset)
    run_segment(raw, work, SegmentOptions(model=MODEL, cameras=(2, 3), threads=1),
                progress=False, dataset=dataset)
    masks = digests(work, "masks/*/*/*.png")
    write_truth_masks(synth, work, drive_name, FRAMES)
    shards = run_build_shards(raw, work, ShardOptions(val_fraction=0.3, **options),
                              progress=False, command="test", dataset=dataset)
    return depth, masks, shards


def digests(work: Path, pattern: str) -> dict[str, str]:
    return {p.relative_to(work).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(work.glob(pattern))}


def _unnamed(value):
    """A record value without the source paths (images and masks are structs holding
    their bytes and the path they came from)."""
    if isinstance(value, dict):
        return {k: v for k, v in value.items() if k != "path"}
    return value


def _tables(shards) -> dict[str, dict]:
    out = {}
    for path in sorted(shards.folder.glob("*/*.parquet")):
        table = pq.read_table(path)
        out[path.name] = {c: [_unnamed(v) for v in table.column(c).to_pylist()] for c in SAME}
    return out


def test_toy_dataset_runs_depth_and_build_shards_through_the_seam(tmp_path):
    raw = tmp_path / "raw"
    run_synth(raw, frames=FRAMES, size=(160, 64), seed=3, lidar="instant", progress=False)
    (drive,) = find_drives(raw)
    toy = toy_from_kitti(drive.path, tmp_path / "toy", drive.name)
    assert not (toy.root / drive.date).exists()  # its own layout: no date folders

    kitti_depth, kitti_masks, kitti_shards = _chain(raw, tmp_path / "kitti-work", KittiRaw(raw), raw,
                                       drive.name)
    toy_depth, toy_masks, toy_shards = _chain(toy.root, tmp_path / "toy-work", toy, raw, drive.name)
    assert toy_depth.written == kitti_depth.written == FRAMES
    depth_maps = "depth/*/proj_depth/**/*.png"
    assert digests(tmp_path / "toy-work", depth_maps) == digests(tmp_path / "kitti-work",
                                                                  depth_maps)
    assert len(toy_masks) == 2 * FRAMES and toy_masks == kitti_masks
    assert toy_shards.samples == kitti_shards.samples > 0
    assert _tables(toy_shards) == _tables(kitti_shards)
    first = next(toy_shards.folder.glob("*/*.parquet"))
    assert set(pq.read_table(first).column("date").to_pylist()) == {"toy"}
