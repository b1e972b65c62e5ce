"""KITTI raw as a :class:`geoprep.datasets.Dataset`: the readers of this package behind
the dataset seam, unchanged in behaviour."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from geoprep.errors import OnError
from geoprep.kitti.calib import Calibration, load_calibration
from geoprep.kitti.discovery import DriveRef, find_drives
from geoprep.kitti.oxts import OxtsTable, read_oxts
from geoprep.kitti.scan_motion import DriveMotion, drive_motion


@dataclass
class KittiRaw:
    """The KITTI raw tree at ``root`` (a folder of date folders, one date folder or one
    drive folder); calibrations are read once per date folder."""

    root: Path
    _calibs: dict[Path, Calibration] = field(default_factory=dict, repr=False)

    def drives(self) -> list[DriveRef]:
        return find_drives(self.root)

    def calibration(self, drive: DriveRef) -> Calibration:
        if drive.date_dir not in self._calibs:
            self._calibs[drive.date_dir] = load_calibration(drive.date_dir)
        return self._calibs[drive.date_dir]

    def motion(self, drive: DriveRef, compensate: bool, on_error: OnError,
               oxts: OxtsTable | None = None) -> DriveMotion:
        if oxts is not None:
            return DriveMotion.of(drive, oxts)
        return drive_motion(drive, compensate, on_error)

    def gravity_source(self, drive: DriveRef, on_error: OnError) -> OxtsTable:
        return read_oxts(drive.path, on_error=on_error)
