"""Per-sensor frame timestamps (integer ns since the Unix epoch, read as UTC) and KITTI's
``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` text.

OXTS ticks at ~10 Hz with up to +-2 ms jitter. The Velodyne trigger time t_trig
(``velodyne_points/timestamps.txt``, the instant the scanner faces forward and triggers
the cameras) is ~14.5 ms before it; the spin runs from ``timestamps_start`` =
t_trig - T_spin / 2 to ``timestamps_end`` = t_trig + T_spin / 2 with T_spin ~ 103.26 ms
(see :mod:`geoprep.synth.lidar` for the spin convention). The cameras expose at t_trig;
their timestamps carry a latency as in the real data: image_02 ~10.5 ms after t_trig,
image_03 ~0.6 ms before image_02.
"""

from __future__ import annotations

import datetime as dt

import numpy as np

from geoprep.synth.seeding import rng_for

SENSORS = ("oxts", "image_02", "image_03", "velodyne_points", "velodyne_points_start",
           "velodyne_points_end")
"""Keys of :func:`sensor_times_ns`, one per timestamps file."""
TIMESTAMP_FILES = {"oxts": "oxts/timestamps.txt", "image_02": "image_02/timestamps.txt",
                   "image_03": "image_03/timestamps.txt",
                   "velodyne_points": "velodyne_points/timestamps.txt",
                   "velodyne_points_start": "velodyne_points/timestamps_start.txt",
                   "velodyne_points_end": "velodyne_points/timestamps_end.txt"}
"""Path of each sensor's timestamps file relative to the drive folder."""

_MS = 1_000_000
_US = 1_000
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)


def drive_start_ns(date: str) -> int:
    """First OXTS time of a drive on ``date`` (``YYYY_MM_DD``): 12:00:00 that day."""
    day = dt.datetime.strptime(date, "%Y_%m_%d").replace(hour=12, tzinfo=dt.timezone.utc)
    return (day - _EPOCH) // dt.timedelta(microseconds=1) * _US


def sensor_times_ns(seed: int, frames: int, date: str) -> dict[str, np.ndarray]:
    """(frames,) int64 timestamps of every sensor in :data:`SENSORS`; oxts[0] is the
    drive start."""
    rng = rng_for(seed, "timestamps")
    jitter = rng.integers(-2 * _MS, 2 * _MS, frames)
    jitter[0] = 0
    oxts = drive_start_ns(date) + np.arange(frames, dtype=np.int64) * 100 * _MS + jitter
    trigger = oxts - 14_500 * _US + rng.integers(-300 * _US, 300 * _US, frames)
    image_02 = trigger + 10_500 * _US + rng.integers(-100 * _US, 100 * _US, frames)
    image_03 = image_02 - 600 * _US + rng.integers(-100 * _US, 100 * _US, frames)
    half_spin = 51_630 * _US + rng.integers(-100 * _US, 100 * _US, frames)
    times = (oxts, image_02, image_03, trigger, trigger - half_spin, trigger + half_spin)
    return {name: np.asarray(t, dtype=np.int64) for name, t in zip(SENSORS, times)}


def format_timestamp(ns: int) -> str:
    """KITTI text ``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` of ``ns`` since the epoch (UTC)."""
    seconds, fraction = divmod(int(ns), 1_000_000_000)
    stamp = _EPOCH + dt.timedelta(seconds=seconds)
    return f"{stamp:%Y-%m-%d %H:%M:%S}.{fraction:09d}"


def timestamps_text(ns: np.ndarray) -> str:
    """A timestamps file: one :func:`format_timestamp` line per frame, newline-terminated."""
    return "".join(format_timestamp(t) + "\n" for t in ns)


def seconds_since(ns: np.ndarray, origin_ns: int) -> np.ndarray:
    """(F,) float64 seconds from ``origin_ns`` to each of ``ns`` (exact integer difference
    first, then one rounding)."""
    return (np.asarray(ns, dtype=np.int64) - np.int64(origin_ns)) / 1e9
