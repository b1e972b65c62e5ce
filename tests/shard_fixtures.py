"""Synthetic workdirs for the build-shards tests: a synthetic drive, its gravity table,
and masks written from the truth labels (no segmentation model needed)."""

from __future__ import annotations

from pathlib import Path

import cv2

from geoprep.segment.categories import category_map
from geoprep.stages.gravity import run_gravity
from geoprep.stages.segment import mask_path
from geoprep.stages.synth import run_synth

SIZE = (160, 64)


def truth_masks(raw: Path, workdir: Path, drive: str, frames: int) -> None:
    """Write ``<workdir>/masks/<drive>/image_0X/<frame>.png`` from the synthetic labels."""
    mapping = category_map("cityscapes19")
    for camera in (2, 3):
        for frame in range(frames):
            labels = cv2.imread(str(raw / "truth" / drive / f"labels_0{camera}"
                                    / f"{frame:010d}.png"), cv2.IMREAD_UNCHANGED)
            path = mask_path(workdir, drive, camera, frame)
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), mapping.to_categories(labels))


def synth_workdir(root: Path, frames: int = 5, drives: tuple[int, ...] = (1,),
                  size: tuple[int, int] = SIZE, seed: int = 0) -> tuple[Path, Path]:
    """(raw root, workdir) with ``drives`` synthetic drives, gravity and masks."""
    raw, workdir = root / "raw", root / "work"
    for number in drives:
        summary = run_synth(raw, frames=frames, size=size, seed=seed + number, drive=number,
                            progress=False)
        truth_masks(raw, workdir, summary.drive_dir.name, frames)
    run_gravity(raw, workdir, progress=False)
    return raw, workdir
