"""Per-frame Velodyne motion of a drive, for motion compensation: the OXTS packet of
each frame and the spin period from ``velodyne_points/timestamps_{start,end}.txt``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoprep.errors import OnError, Skipped
from geoprep.geometry.scan_depth import NOMINAL_SPIN_PERIOD, ScanMotion
from geoprep.kitti.calib import Calibration
from geoprep.kitti.discovery import DriveRef
from geoprep.kitti.oxts import OxtsTable, read_oxts
from geoprep.kitti.timestamps import MISSING, read_timestamps


def _timestamps_or_empty(path: Path) -> np.ndarray:
    """(F,) ns of an optional Velodyne timestamps file; none if the file is absent.

    Raises:
        GeoprepError: the file exists but is malformed (never silently uncompensated).
    """
    if not path.exists():
        return np.zeros(0, dtype=np.int64)
    return read_timestamps(path).ns


def spin_periods(drive: DriveRef) -> np.ndarray:
    """(F,) seconds per spin from ``timestamps_end - timestamps_start`` (NaN where unknown)."""
    folder = drive.path / "velodyne_points"
    start = _timestamps_or_empty(folder / "timestamps_start.txt")
    end = _timestamps_or_empty(folder / "timestamps_end.txt")
    n = min(start.size, end.size)
    valid = (start[:n] != MISSING) & (end[:n] != MISSING)
    return np.where(valid, (end[:n] - start[:n]) / 1e9, np.nan)


VELODYNE_TIMESTAMPS = ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt")


def _uncovered_warning(drive: DriveRef) -> str | None:
    """A warning naming each present Velodyne timestamps file that leaves scans without a
    time (a blank line, or the file ends before them): those scans fall back to the
    packet time or the median spin period, which is said, not silent."""
    scans = drive.frames("velodyne_points")
    folder = drive.path / "velodyne_points"
    gaps = []
    for name in VELODYNE_TIMESTAMPS:
        if not scans.size or not (folder / name).exists():
            continue
        ns = _timestamps_or_empty(folder / name)
        inside = scans < ns.size
        count = int((~inside).sum() + (ns[scans[inside]] == MISSING).sum())
        if count:
            gaps.append(f"{name} ({count} scan(s))")
    if not gaps:
        return None
    return (f"{drive.name}: velodyne_points/ {', '.join(gaps)} without a time (blank line or "
            "past the file's end): compensated with the OXTS packet time and the median "
            "spin period")


@dataclass
class DriveMotion:
    """Per-frame scan motion of one drive, or why there is none.

    Attributes:
        oxts: the drive's packets (None: no compensation). periods: (F,) spin periods (s,
            NaN unknown). triggers_ns: (F,) scan trigger times (``MISSING`` unknown).
        lost_frames: frame -> why its packet (file or timestamp line) was skipped as bad.
    """

    oxts: OxtsTable | None
    periods: np.ndarray
    triggers_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    warning: str | None = None
    lost_frames: dict[int, Skipped] = field(default_factory=dict)

    @classmethod
    def of(cls, drive: DriveRef, oxts: OxtsTable) -> DriveMotion:
        """From packets already read and the drive's Velodyne timestamp files."""
        folder = drive.path / "velodyne_points"
        lost = oxts.lost
        triggers = _timestamps_or_empty(folder / "timestamps.txt")
        return cls(oxts=oxts, periods=spin_periods(drive), triggers_ns=triggers,
                   lost_frames=lost, warning=_uncovered_warning(drive))

    def motion(self, frame: int, calib: Calibration, at_packet_time: bool = False
               ) -> ScanMotion | None:
        """The scan motion of ``frame``; None without its OXTS packet.

        Attitude, velocity and angular rate are interpolated linearly between the two
        packets nearest the scan's trigger time (extrapolated before the first one;
        packets come at ~10 Hz, ~15 ms from the trigger); ``at_packet_time``
        compensates to the packet's own timestamp instead of the trigger, e.g. to
        compare with that packet's gravity.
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
        fields = self.oxts.columns("roll", "pitch", "vf", "vl", "vu", "wx", "wy", "wz")
        packet_ns = int(self.oxts.timestamps_ns[i])
        trigger_ns = (int(self.triggers_ns[frame]) if frame < self.triggers_ns.size
                      and self.triggers_ns[frame] != MISSING else packet_ns)
        state = fields[i]
        if len(self.oxts) >= 2:  # linear inter-/extrapolation from the two nearest packets
            t = (self.oxts.timestamps_ns - packet_ns) / 1e9
            at = (trigger_ns - packet_ns) / 1e9
            j = int(np.clip(np.searchsorted(t, at) - 1, 0, t.size - 2))
            w = (at - t[j]) / (t[j + 1] - t[j])
            state = (1 - w) * fields[j] + w * fields[j + 1]
        offset = (packet_ns - trigger_ns) / 1e9 if at_packet_time else 0.0
        return ScanMotion.from_oxts(float(state[0]), float(state[1]), state[2:5], state[5:8],
                                    calib.T_velo_imu, float(period), reference_offset=offset)


def drive_motion(drive: DriveRef, compensate: bool, on_error: OnError = "fail") -> DriveMotion:
    """OXTS and Velodyne timing for compensation of ``drive``'s scans.

    A drive without any OXTS packet gets no compensation and a warning. A bad packet
    raises under ``fail``; under ``skip`` its frame is listed in
    :attr:`DriveMotion.lost_frames` so that the caller can skip it too.
    """
    if not compensate:
        return DriveMotion(oxts=None, periods=np.zeros(0))
    if drive.frames("oxts").size == 0:
        return DriveMotion(oxts=None, periods=np.zeros(0),
                           warning=f"no motion compensation for {drive.name}: the drive has "
                                   "no OXTS packets")
    return DriveMotion.of(drive, read_oxts(drive.path, on_error=on_error))
