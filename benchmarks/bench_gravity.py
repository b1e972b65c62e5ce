"""Parse + gravity for a whole drive, against pykitti and against just reading the bytes.

Prints microseconds per OXTS packet for:
  floor     the plain way to read the bytes: ``Path.read_bytes()`` of every
            ``sorted(oxts/data.glob("*.txt"))`` and of the timestamps file, nothing else
  raw read  the same with geoprep's raw ``os.read`` reader (the I/O geoprep itself does)
  geoprep   calibration + OXTS parse + timestamps + gravity by all three methods
  pykitti   pykitti.raw(...) construction, which parses calibration, timestamps and OXTS
and the ratios pykitti/geoprep and geoprep/floor. Usage:
  python benchmarks/bench_gravity.py [RAW_ROOT] [--repeat N]
RAW_ROOT defaults to ../shared/kitti_sample; without it a synthetic drive is made.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def best_of(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` over ``repeat`` runs, after one warm-up."""
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("raw", nargs="?", type=Path, default=REPO.parent / "shared/kitti_sample")
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()

    import pykitti

    from geoprep.kitti.calib import load_calibration
    from geoprep.kitti.discovery import find_drives
    from geoprep.kitti.oxts import list_frame_files, read_bytes_all, read_oxts
    from geoprep.stages.gravity import compute_gravity

    raw = args.raw
    if not raw.exists():
        from geoprep.stages.synth import run_synth

        raw = Path(tempfile.mkdtemp()) / "raw"
        run_synth(raw, frames=100, size=(320, 96), progress=False)
    drive = find_drives(raw)[0]
    n = len(list_frame_files(drive.path / "oxts" / "data", ".txt")[1])
    stamps = drive.path / "oxts" / "timestamps.txt"

    def floor() -> None:
        for path in sorted((drive.path / "oxts" / "data").glob("*.txt")) + [stamps]:
            path.read_bytes()

    def raw_read() -> None:
        read_bytes_all(list_frame_files(drive.path / "oxts" / "data", ".txt")[1] + [str(stamps)])

    def geoprep() -> None:
        compute_gravity(read_oxts(drive.path), load_calibration(drive.date_dir))

    def pykitti_load() -> None:
        pykitti.raw(str(drive.path.parents[1]), drive.date, drive.number)

    t_floor, t_raw, t_ours, t_pykitti = (best_of(f, args.repeat)
                                         for f in (floor, raw_read, geoprep, pykitti_load))
    us = lambda t: 1e6 * t / n  # noqa: E731
    print(f"drive {drive.name}: {n} OXTS packets, median of {args.repeat} runs")
    print(f"  floor (plain read): {us(t_floor):7.2f} us/packet  {n / t_floor:10.0f} packets/s")
    print(f"  raw os.read:        {us(t_raw):7.2f} us/packet  {n / t_raw:10.0f} packets/s")
    print(f"  geoprep gravity:    {us(t_ours):7.2f} us/packet  {n / t_ours:10.0f} packets/s")
    print(f"  pykitti.raw load:   {us(t_pykitti):7.2f} us/packet  {n / t_pykitti:10.0f} packets/s")
    print(f"  speed-up vs pykitti: {t_pykitti / t_ours:5.2f}x   (goal >= 4x)")
    print(f"  geoprep / floor:     {t_ours / t_floor:5.2f}x   (goal <= 1.5x)")
    print(f"  geoprep / raw read:  {t_ours / t_raw:5.2f}x")


if __name__ == "__main__":
    main()
