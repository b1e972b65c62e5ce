"""A stand-in KITTI raw tree for full-scale planning: the real drive names and frame counts
of split files, every image and scan a hard link to one tiny file, calibration files in
each recording day's style (:mod:`geoprep.synth.calib`). Nothing in it can be read as an
image; it is for what reads listings and sizes only (``build-shards --dry-run``)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from geoprep.kitti.splits import read_split
from geoprep.synth.calib import cam_to_cam_text, imu_to_velo_text, make_calib, velo_to_cam_text
from geoprep.synth.rigs import rig_for

SENSORS = (("image_02", ".png"), ("image_03", ".png"), ("velodyne_points", ".bin"))


def split_frame_counts(split_files: Sequence[Path]) -> dict[str, int]:
    """``DATE/DRIVE`` -> frames the drive needs: one past its largest frame any split
    names, plus that frame's next neighbour (KITTI drives run 0..N-1)."""
    counts: dict[str, int] = {}
    for path in split_files:
        for s in read_split(path):
            key = f"{s.date}/{s.drive}"
            counts[key] = max(counts.get(key, 0), s.frame + 2)
    return counts


def standin_tree(root: Path, split_files: Sequence[Path]) -> dict[str, int]:
    """Write the stand-in tree of ``split_files`` under ``root``; returns its frame counts
    per ``DATE/DRIVE``."""
    counts = split_frame_counts(split_files)
    root.mkdir(parents=True, exist_ok=True)
    for date in sorted({k.split("/")[0] for k in counts}):
        calib = make_calib(rig_for(date).size, date)
        (root / date).mkdir(exist_ok=True)
        for name, text in (("calib_cam_to_cam.txt", cam_to_cam_text(calib)),
                           ("calib_velo_to_cam.txt", velo_to_cam_text(calib)),
                           ("calib_imu_to_velo.txt", imu_to_velo_text(calib))):
            (root / date / name).write_text(text)
    for key, frames in counts.items():
        for sensor, suffix in SENSORS:  # one file per sensor folder, linked (ext4 allows
            folder = root / key / sensor / "data"  # 65,000 links a file)
            folder.mkdir(parents=True)
            source = f"{folder}/{0:010d}{suffix}"
            Path(source).write_bytes(b"\0" * 64)
            for frame in range(1, frames):
                os.link(source, f"{folder}/{frame:010d}{suffix}")
    return counts
