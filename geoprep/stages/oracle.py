"""Workdirs from synthetic drives with *oracle* masks: the category masks written from
the truth labels, so that build-shards, training and benchmarks can run with no
segmentation model and no segmentation error."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_bytes, atomic_write_text
from geoprep.segment.categories import category_map
from geoprep.stages.gravity import run_gravity
from geoprep.workdir import mask_path, oracle_masks_path
from geoprep.stages.synth import run_synth


def write_truth_masks(raw: Path, workdir: Path, drive: str, frames: int) -> None:
    """Write ``<workdir>/masks/<drive>/image_0X/<frame>.png`` (cameras 2 and 3) from the
    Cityscapes train-id labels in ``<raw>/truth/<drive>/labels_0X/``, and record the map
    in ``<workdir>/masks/oracle.json`` (build-shards copies it into the manifest where
    ``geoprep segment`` has not recorded its own)."""
    mapping = category_map("cityscapes19")
    atomic_write_text(oracle_masks_path(workdir), json.dumps(
        {"model_sha256": None, "category_map": mapping.name, "oracle": "truth labels"}, indent=2) + "\n")
    for camera in (2, 3):
        for frame in range(frames):
            source = raw / "truth" / drive / f"labels_0{camera}" / f"{frame:010d}.png"
            labels = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
            if labels is None:
                raise GeoprepError("truth labels missing or unreadable", source)
            ok, data = cv2.imencode(".png", mapping.to_categories(labels))
            if not ok:
                raise GeoprepError("PNG encoding failed", mask_path(workdir, drive, camera, frame))
            atomic_write_bytes(mask_path(workdir, drive, camera, frame), data.tobytes())


def synth_workdir(root: Path, frames: int = 5, drives: tuple[int, ...] = (1,),
                  size: tuple[int, int] = (160, 64), seed: int = 0) -> tuple[Path, Path]:
    """(``root/raw``, ``root/work``): ``drives`` synthetic drives (drive n with seed
    ``seed + n``), their gravity table and oracle masks."""
    raw, workdir = root / "raw", root / "work"
    for number in drives:
        summary = run_synth(raw, frames=frames, size=size, seed=seed + number, drive=number,
                            progress=False)
        write_truth_masks(raw, workdir, summary.drive_dir.name, frames)
    run_gravity(raw, workdir, progress=False)
    return raw, workdir
