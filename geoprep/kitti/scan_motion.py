"""Per-frame Velodyne motion of a drive, for motion compensation: the OXTS packet of
each frame and the spin period from ``velodyne_points/timestamps_{start,end}.txt``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError, OnError, Skipped
from geoprep.geometry.scan_depth import NOMINAL_SPIN_PERIOD, ScanMotion
from geoprep.kitti.calib import Calibration
from geoprep.kitti.discovery import DriveRef
from geoprep.kitti.oxts import OxtsTable, read_oxts
from geoprep.kitti.timestamps import MISSING, Alignment, align_lines, read_timestamps


VELODYNE_TIMESTAMPS = ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt")


def velodyne_times(drive: DriveRef) -> dict[str, Alignment]:
    """Each present Velodyne timestamps file (name -> its lines laid on the scans by
    :func:`align_lines`: lines missing at gaps in the times leave those scans without a
    time, the later scans keep theirs), checked against the others by :func:`check_spins`.

    Raises:
        GeoprepError: a present file is malformed (never silently uncompensated), its
            missing lines cannot be placed, or the files disagree.
    """
    folder = drive.path / "velodyne_points"
    scans = drive.frames("velodyne_points")
    count = int(scans[-1]) + 1 if scans.size else 0
    times = {name: align_lines(read_timestamps(folder / name), count)
             for name in VELODYNE_TIMESTAMPS if (folder / name).exists()}
    check_spins(folder, {name: a.ns for name, a in times.items()})
    return times


def check_spins(folder: Path, ns: dict[str, np.ndarray]) -> None:
    """Refuse trigger, start and end times that disagree: each scan's trigger must lie
    inside its spin, less than one spin period (the median trigger step) from its start
    and its end. A line lost at the start of one file moves all its times by one spin,
    which no file shows alone.

    Args:
        folder: the ``velodyne_points`` folder. ns: file name -> (F,) int64 ns per scan
            (``MISSING`` unknown); the check runs where all three files are present.

    Raises:
        GeoprepError: naming the three files and the line of the first scan outside.
    """
    if not all(name in ns for name in VELODYNE_TIMESTAMPS):
        return
    n = min(v.size for v in ns.values())
    trig, start, end = (ns[name][:n] for name in VELODYNE_TIMESTAMPS)
    lines = np.flatnonzero(trig != MISSING)
    if lines.size < 2:
        return
    period = float(np.median(np.diff(trig[lines]) / np.diff(lines)))
    known = (trig != MISSING) & (start != MISSING) & (end != MISSING)
    inside = (start < trig) & (trig < end) & (trig - start < period) & (end - trig < period)
    bad = np.flatnonzero(known & ~inside)
    if bad.size:
        frame = int(bad[0])
        names = [str(folder / name) for name in VELODYNE_TIMESTAMPS[1:]]
        raise GeoprepError(f"the trigger time of scan {frame} is not inside its spin "
                           f"({names[0]} .. {names[1]}, line {frame + 1}; spin period "
                           f"{period / 1e6:.1f} ms): the files disagree (a line lost at the "
                           "start of one of them?)", folder / VELODYNE_TIMESTAMPS[0], frame + 1)


def spin_periods(drive: DriveRef, times: dict[str, Alignment] | None = None) -> np.ndarray:
    """(F,) seconds per spin from ``timestamps_end - timestamps_start`` (NaN where unknown).

    Args:
        times: :func:`velodyne_times` of ``drive`` if already read.
    """
    times = velodyne_times(drive) if times is None else times
    empty = np.zeros(0, dtype=np.int64)
    start, end = (times[name].ns if name in times else empty
                  for name in VELODYNE_TIMESTAMPS[1:])
    n = min(start.size, end.size)
    valid = (start[:n] != MISSING) & (end[:n] != MISSING)
    return np.where(valid, (end[:n] - start[:n]) / 1e9, np.nan)


def _uncovered_warning(drive: DriveRef, times: dict[str, Alignment]) -> str | None:
    """A warning naming each present Velodyne timestamps file that leaves scans without a
    time (a blank or missing line, or the file ends before them): those scans fall back
    to the packet time or the median spin period, which is said, not silent."""
    scans = drive.frames("velodyne_points")
    gaps = []
    for name, aligned in times.items():
        if not scans.size:
            continue
        inside = scans < aligned.ns.size
        count = int((~inside).sum() + (aligned.ns[scans[inside]] == MISSING).sum())
        if count:
            gaps.append(f"{name} ({count} scan(s))")
    if not gaps:
        return None
    return (f"{drive.name}: velodyne_points/ {', '.join(gaps)} without a time (blank line, "
            "line missing at a gap in the times, or past the file's end): compensated with "
            "the OXTS packet time and the median spin period")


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
        times = velodyne_times(drive)
        triggers = (times["timestamps.txt"].ns if "timestamps.txt" in times
                    else np.zeros(0, dtype=np.int64))
        return cls(oxts=oxts, periods=spin_periods(drive, times), triggers_ns=triggers,
                   lost_frames=oxts.lost, warning=_uncovered_warning(drive, times))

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
