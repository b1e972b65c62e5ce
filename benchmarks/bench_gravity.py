"""Parse + gravity for a whole drive, against pykitti and against just reading the bytes.

Prints microseconds per OXTS packet for:
  floor     the plain way to read the bytes: ``Path.read_bytes()`` of every
            ``sorted(oxts/data.glob("*.txt"))`` and of the timestamps file, nothing else
  raw read  listing and reading the same with geoprep's raw ``os.read`` reader (the I/O
            geoprep itself does)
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


def timings(fn, repeat: int) -> tuple[float, float]:
    """(best, median) wall time of ``fn()`` over ``repeat`` runs, after one warm-up.

    The best run is the least disturbed by the other processes of a 2-core machine
    (timeit's convention); the median is printed beside it.
    """
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("raw", nargs="?", type=Path, default=REPO.parent / "shared/kitti_sample")
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()

    import pykitti

    from geoprep.kitti.calib import load_calibration
    from geoprep.kitti.discovery import find_drives
    from geoprep.kitti.files import list_frame_files, read_files
    from geoprep.kitti.oxts import read_oxts
    from geoprep.stages.gravity import compute_gravity

    raw = args.raw
    if not raw.exists():
        from geoprep.stages.synth import run_synth

        raw = Path(tempfile.mkdtemp()) / "raw"
        run_synth(raw, frames=100, size=(320, 96), progress=False)
    drive = find_drives(raw)[0]
    folder = drive.path / "oxts" / "data"
    n = len(list_frame_files(folder, ".txt")[1])
    stamps = drive.path / "oxts" / "timestamps.txt"

    def floor() -> None:
        for path in sorted((drive.path / "oxts" / "data").glob("*.txt")) + [stamps]:
            path.read_bytes()

    def raw_read() -> None:
        read_files(folder, list_frame_files(folder, ".txt")[1] + ["../timestamps.txt"])

    def geoprep() -> None:
        compute_gravity(read_oxts(drive.path), load_calibration(drive.date_dir))

    def pykitti_load() -> None:
        pykitti.raw(str(drive.path.parents[1]), drive.date, drive.number)

    results = {name: timings(fn, args.repeat) for name, fn in
               (("floor (plain read)", floor), ("raw os.read", raw_read),
                ("geoprep gravity", geoprep), ("pykitti.raw load", pykitti_load))}
    print(f"drive {drive.name}: {n} OXTS packets, {args.repeat} runs each (best / median)")
    for name, (best, median) in results.items():
        print(f"  {name:19s} {1e6 * best / n:6.2f} / {1e6 * median / n:6.2f} us/packet"
              f"  {n / best:9.0f} packets/s")
    best = {name: t for name, (t, _) in results.items()}
    ours = best["geoprep gravity"]
    print(f"  speed-up vs pykitti:  {best['pykitti.raw load'] / ours:5.2f}x   (goal >= 4x)")
    print(f"  geoprep / floor:      {ours / best['floor (plain read)']:5.2f}x   (goal <= 1.5x)")
    print(f"  geoprep / raw read:   {ours / best['raw os.read']:5.2f}x")


if __name__ == "__main__":
    main()
