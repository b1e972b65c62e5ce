"""Per-frame Velodyne motion of a drive, for motion compensation: the OXTS packet of
each frame and the spin period from ``velodyne_points/timestamps_{start,end}.txt``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.geometry.scan_depth import NOMINAL_SPIN_PERIOD, ScanMotion
from geoprep.kitti.calib import Calibration
from geoprep.kitti.discovery import DriveRef
from geoprep.kitti.oxts import OxtsTable, read_oxts
from geoprep.kitti.timestamps import MISSING, read_timestamps


def _timestamps_or_empty(path) -> np.ndarray:
    try:
        return read_timestamps(path).ns
    except GeoprepError:
        return np.zeros(0, dtype=np.int64)


def spin_periods(drive: DriveRef) -> np.ndarray:
    """(F,) seconds per spin from ``timestamps_end - timestamps_start`` (NaN where unknown)."""
    folder = drive.path / "velodyne_points"
    start = _timestamps_or_empty(folder / "timestamps_start.txt")
    end = _timestamps_or_empty(folder / "timestamps_end.txt")
    n = min(start.size, end.size)
    valid = (start[:n] != MISSING) & (end[:n] != MISSING)
    return np.where(valid, (end[:n] - start[:n]) / 1e9, np.nan)


@dataclass
class DriveMotion:
    """Per-frame scan motion of one drive, or why there is none.

    Attributes:
        oxts: the drive's packets (None: no compensation). periods: (F,) spin periods (s,
            NaN unknown). triggers_ns: (F,) scan trigger times (``MISSING`` unknown).
    """

    oxts: OxtsTable | None
    periods: np.ndarray
    triggers_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    warning: str | None = None

    @classmethod
    def of(cls, drive: DriveRef, oxts: OxtsTable) -> DriveMotion:
        """From packets already read and the drive's Velodyne timestamp files."""
        folder = drive.path / "velodyne_points"
        return cls(oxts=oxts, periods=spin_periods(drive),
                   triggers_ns=_timestamps_or_empty(folder / "timestamps.txt"))

    def motion(self, frame: int, calib: Calibration, at_packet_time: bool = False
               ) -> ScanMotion | None:
        """The scan motion of ``frame`` from its OXTS packet; None without one.

        ``at_packet_time``: compensate to the packet's timestamp instead of the scan's
        trigger (where both are known), e.g. to compare with that packet's gravity.
        """
        if self.oxts is None:
            return None
        hit = np.flatnonzero(self.oxts.frames == frame)
        if hit.size == 0:
            return None
        i = int(hit[0])
        finite = self.periods[np.isfinite(self.periods)]
        period = (self.periods[frame] if frame < self.periods.size
                  and np.isfinite(self.periods[frame])
                  else float(np.median(finite)) if finite.size else NOMINAL_SPIN_PERIOD)
        offset = 0.0
        if at_packet_time and frame < self.triggers_ns.size and self.triggers_ns[frame] != MISSING:
            offset = (int(self.oxts.timestamps_ns[i]) - int(self.triggers_ns[frame])) / 1e9
        return ScanMotion.from_oxts(
            float(self.oxts.column("roll")[i]), float(self.oxts.column("pitch")[i]),
            self.oxts.columns("vf", "vl", "vu")[i], self.oxts.columns("wx", "wy", "wz")[i],
            calib.T_velo_imu, float(period), reference_offset=offset)


def drive_motion(drive: DriveRef, compensate: bool) -> DriveMotion:
    """OXTS and Velodyne timing for compensation; without OXTS a warning and none."""
    if not compensate:
        return DriveMotion(oxts=None, periods=np.zeros(0))
    try:
        oxts = read_oxts(drive.path, on_error="skip")
    except GeoprepError as error:
        return DriveMotion(oxts=None, periods=np.zeros(0),
                           warning=f"no motion compensation for {drive.name}: {error}")
    return DriveMotion.of(drive, oxts)
