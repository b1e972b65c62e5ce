"""A toy dataset implementing :class:`geoprep.datasets.Dataset` with a layout of its own
(no KITTI folder names, no date folders, six-digit file names, packets in one .npy),
made from a synthetic KITTI drive: the seam test runs ``gravity``, ``depth`` and
``build-shards`` through it."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError, OnError
from geoprep.kitti.calib import Calibration, load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.oxts import OxtsTable, read_oxts
from geoprep.kitti.scan_motion import DriveMotion

FOLDERS = {"image_02": ("left", ".png"), "image_03": ("right", ".png"),
           "velodyne_points": ("lidar", ".bin")}


@dataclass(frozen=True)
class ToyDrive:
    date: str
    name: str
    path: Path

    def frames(self, sensor: str) -> np.ndarray:
        if sensor == "oxts":
            return np.load(self.path / "imu_frames.npy")
        folder, suffix = FOLDERS[sensor]
        return np.array(sorted(int(p.stem) for p in (self.path / folder).glob(f"*{suffix}")),
                        dtype=np.int32)

    def sensor_file(self, sensor: str, frame: int) -> Path:
        if sensor == "oxts":
            return self.path / "imu.npy"
        folder, suffix = FOLDERS[sensor]
        return self.path / folder / f"{frame:06d}{suffix}"

    def inventory(self) -> dict[str, int]:
        return {s: int(self.frames(s).size) for s in (*FOLDERS, "oxts")}


@dataclass
class ToyDataset:
    """``root/<name>/{left,right,lidar}/NNNNNN.*``, ``rig/`` (calibration files),
    ``imu.npy`` / ``imu_frames.npy`` / ``imu_ns.npy`` (packets, frames, timestamps) and
    ``spin.npy`` / ``trigger_ns.npy`` (LiDAR timing)."""

    root: Path

    def drives(self) -> list[ToyDrive]:
        drives = [ToyDrive("toy", p.name, p) for p in sorted(self.root.iterdir()) if p.is_dir()]
        if not drives:
            raise GeoprepError("no toy drive", self.root)
        return drives

    def calibration(self, drive: ToyDrive) -> Calibration:
        return load_calibration(drive.path / "rig")

    def motion(self, drive: ToyDrive, compensate: bool, on_error: OnError,
               oxts: OxtsTable | None = None) -> DriveMotion:
        """From the packets and ``spin.npy`` / ``trigger_ns.npy`` (per-frame spin period
        and scan trigger time); none if not ``compensate``."""
        if not compensate:
            return DriveMotion(oxts=None, periods=np.zeros(0))
        return DriveMotion(oxts=oxts or self.gravity_source(drive, on_error),
                           periods=np.load(drive.path / "spin.npy"),
                           triggers_ns=np.load(drive.path / "trigger_ns.npy"))

    def gravity_source(self, drive: ToyDrive, on_error: OnError) -> OxtsTable:
        return OxtsTable(drive_dir=drive.path, frames=np.load(drive.path / "imu_frames.npy"),
                         values=np.load(drive.path / "imu.npy"),
                         timestamps_ns=np.load(drive.path / "imu_ns.npy"))


def toy_from_kitti(drive_dir: Path, root: Path, name: str) -> ToyDataset:
    """Copy a (synthetic) KITTI drive into the toy layout under ``root/name``."""
    dest = root / name
    for sensor, (folder, suffix) in FOLDERS.items():
        (dest / folder).mkdir(parents=True)
        for path in sorted((drive_dir / sensor / "data").glob(f"*{suffix}")):
            shutil.copy(path, dest / folder / f"{int(path.stem):06d}{suffix}")
    (dest / "rig").mkdir()
    for calib in drive_dir.parent.glob("calib_*.txt"):
        shutil.copy(calib, dest / "rig")
    kitti = DriveMotion.of(find_drives(drive_dir)[0], read_oxts(drive_dir))
    np.save(dest / "spin.npy", kitti.periods)
    np.save(dest / "trigger_ns.npy", kitti.triggers_ns)
    oxts = read_oxts(drive_dir)
    np.save(dest / "imu.npy", oxts.values)
    np.save(dest / "imu_frames.npy", oxts.frames)
    np.save(dest / "imu_ns.npy", oxts.timestamps_ns)
    return ToyDataset(root)
