"""The dataset seam: what the stages read from a dataset, as a protocol.

A dataset is drives of frames captured by a rig of rectified cameras, a LiDAR and an
IMU/GNSS unit. The stages ask a :class:`Dataset` for its drives, each drive for the
frames of a sensor and the file of a frame (images are PNG, scans KITTI ``.bin``: the
readers in :mod:`geoprep.io` and :mod:`geoprep.kitti.velodyne` take them), and the dataset
for a drive's rig calibration, per-frame scan motion and gravity source. The KITTI raw
reader (:class:`geoprep.kitti.raw.KittiRaw`) implements it; a second dataset (KITTI-360,
VISMA, VOID) is a new reader package beside ``geoprep/kitti/``, not a copy of the stages.

Sensors are named as in KITTI raw: ``image_02`` (left colour), ``image_03`` (right
colour), ``velodyne_points``, ``oxts`` (one IMU/GNSS packet per frame).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from geoprep.errors import OnError
from geoprep.kitti.calib import Calibration
from geoprep.kitti.oxts import OxtsTable
from geoprep.kitti.scan_motion import DriveMotion


class Drive(Protocol):
    """One drive: ``date`` and ``name`` (as split files name it: ``date/name frame side``)."""

    date: str
    name: str

    def frames(self, sensor: str) -> np.ndarray:
        """(F,) int frame numbers that ``sensor`` has files for, ascending."""
        ...

    def sensor_file(self, sensor: str, frame: int) -> Path:
        """The file of ``sensor`` at ``frame`` (it may not exist)."""
        ...

    def inventory(self) -> dict[str, int]:
        """Frames per sensor present (for reports)."""
        ...


class Dataset(Protocol):
    """A dataset the stages can read (see the module docstring)."""

    root: Path
    """Where its files are; shard records name sources relative to it."""

    def drives(self) -> list[Drive]:
        """Every drive, in a stable order (raises GeoprepError if there are none)."""
        ...

    def calibration(self, drive: Drive) -> Calibration:
        """The rig calibration of ``drive``: its rectified cameras
        (:class:`~geoprep.geometry.camera.CameraCalib`), LiDAR and IMU extrinsics."""
        ...

    def motion(self, drive: Drive, compensate: bool, on_error: OnError,
               oxts: OxtsTable | None = None) -> DriveMotion:
        """Per-frame scan motion of ``drive`` for LiDAR motion compensation (none if not
        ``compensate``); ``oxts``: the drive's packets if already read."""
        ...

    def gravity_source(self, drive: Drive, on_error: OnError) -> OxtsTable:
        """The drive's IMU/GNSS packets, from which gravity is computed."""
        ...
