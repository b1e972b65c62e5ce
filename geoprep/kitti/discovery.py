"""Find KITTI raw drives under a root, and inventory the frames of each sensor.

Accepted roots: a folder of date folders (``2011_09_26/``), one date folder, or one
drive folder (``2011_09_26_drive_0005_sync/``, its calibration in the parent).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.kitti.files import list_frame_files

DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_(sync|extract)$")
SENSORS: dict[str, tuple[str, str]] = {
    "oxts": ("oxts/data", ".txt"),
    "image_00": ("image_00/data", ".png"),
    "image_01": ("image_01/data", ".png"),
    "image_02": ("image_02/data", ".png"),
    "image_03": ("image_03/data", ".png"),
    "velodyne_points": ("velodyne_points/data", ".bin"),
}
"""Sensor name -> (data folder relative to the drive, file suffix)."""


@dataclass(frozen=True)
class DriveRef:
    """One drive on disk.

    Attributes:
        date: the date folder name, e.g. ``2011_09_26``.
        name: the drive folder name, e.g. ``2011_09_26_drive_0005_sync``.
        path: the drive folder.
    """

    date: str
    name: str
    path: Path

    @property
    def date_dir(self) -> Path:
        """The date folder holding the calibration files."""
        return self.path.parent

    @property
    def number(self) -> str:
        """The 4-digit drive number, as pykitti wants it (``"0005"``)."""
        match = DRIVE_RE.match(self.name)
        assert match is not None
        return match.group(2)

    def frames(self, sensor: str) -> np.ndarray:
        """(F,) int32 frame numbers that ``sensor`` has files for (file stems)."""
        folder, suffix = SENSORS[sensor]
        return list_frame_files(self.path / folder, suffix)[0]

    def sensor_file(self, sensor: str, frame: int) -> Path:
        """The path of ``sensor``'s file for ``frame`` (it may not exist)."""
        folder, suffix = SENSORS[sensor]
        return self.path / folder / f"{frame:010d}{suffix}"

    def inventory(self) -> dict[str, int]:
        """How many frames each sensor present in the drive has (absent sensors omitted)."""
        counts = {s: int(self.frames(s).size) for s in SENSORS}
        return {s: n for s, n in counts.items() if n}


def _drives_in_date(date_dir: Path) -> list[DriveRef]:
    out = []
    for child in sorted(date_dir.iterdir()):
        match = DRIVE_RE.match(child.name)
        if child.is_dir() and match and match.group(1) == date_dir.name:
            out.append(DriveRef(date=date_dir.name, name=child.name, path=child))
    return out


def find_drives(root: str | Path) -> list[DriveRef]:
    """All drives under ``root``, sorted by date then drive name.

    Raises:
        GeoprepError: ``root`` does not exist, or holds no KITTI drive.
    """
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise GeoprepError("raw root does not exist or is not a folder", root)
    if DRIVE_RE.match(root.name):
        drives = [DriveRef(date=root.parent.name, name=root.name, path=root)]
    elif DATE_RE.match(root.name):
        drives = _drives_in_date(root)
    else:
        drives = [d for child in sorted(root.iterdir())
                  if child.is_dir() and DATE_RE.match(child.name)
                  for d in _drives_in_date(child)]
    if not drives:
        raise GeoprepError("no KITTI raw drive found: expected date folders (2011_09_26/) "
                           "holding drive folders (2011_09_26_drive_0005_sync/), a date folder, "
                           "or a drive folder", root)
    return drives
