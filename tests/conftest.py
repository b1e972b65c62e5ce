"""Shared fixtures: the real KITTI sample in ../shared (or $GEOPREP_SHARED), and copies of
it that a test may modify (../shared is read-only in CI)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0005_sync"


def shared_dir() -> Path:
    """``$GEOPREP_SHARED`` if set, else ``../shared`` beside the repository."""
    return Path(os.environ.get("GEOPREP_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """The real sample's raw root (holding ``2011_09_26/``); skips if absent."""
    root = shared_dir() / "kitti_sample"
    if not (root / DATE / DRIVE / "oxts").is_dir():
        pytest.skip(f"real KITTI sample not found at {root} (set GEOPREP_SHARED to the folder "
                    "holding kitti_sample/)")
    return root


@pytest.fixture(scope="session")
def shared_splits() -> Path:
    """The field's split files (``../shared/splits``); skips if absent."""
    root = shared_dir() / "splits"
    if not (root / "eigen_zhou" / "train_files.txt").is_file():
        pytest.skip(f"standard split files not found at {root} (set GEOPREP_SHARED to the "
                    "folder holding splits/)")
    return root


@pytest.fixture
def real_drive(kitti_sample: Path) -> Path:
    """The real drive folder (read-only)."""
    return kitti_sample / DATE / DRIVE


def copy_sample(kitti_sample: Path, dest: Path, scans: int = 1, images: int = 0) -> Path:
    """Copy calibration, all OXTS and the first ``scans`` scans / ``images`` image pairs of
    the real drive to ``dest``; return the copy's raw root."""
    src_date, dst_date = kitti_sample / DATE, dest / DATE
    dst_date.mkdir(parents=True)
    for calib in src_date.glob("calib_*.txt"):
        shutil.copy(calib, dst_date)
    src, dst = src_date / DRIVE, dst_date / DRIVE
    shutil.copytree(src / "oxts", dst / "oxts")
    for sensor, count, suffix in (("velodyne_points", scans, ".bin"), ("image_02", images, ".png"),
                                  ("image_03", images, ".png")):
        if count:
            (dst / sensor / "data").mkdir(parents=True)
            shutil.copy(src / sensor / "timestamps.txt", dst / sensor)
            for frame in range(count):
                shutil.copy(src / sensor / "data" / f"{frame:010d}{suffix}", dst / sensor / "data")
    return dest


@pytest.fixture
def sample_copy(kitti_sample: Path, tmp_path: Path) -> Path:
    """A writable copy (calibration, OXTS, one scan) of the real sample; its raw root."""
    return copy_sample(kitti_sample, tmp_path / "raw")
