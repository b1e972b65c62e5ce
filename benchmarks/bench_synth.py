"""Seconds per synthetic frame (two camera images + one LiDAR scan), render vs write, for
the rolling and the instant LiDAR.

Usage:
  python benchmarks/bench_synth.py [--frames N] [--size WxH] [--seed S]
Renders N frames (default 5) of the default 1242x375 drive with each LiDAR mode, the
modes interleaved frame by frame, and writes them to a temporary folder, timing each
part; prints the best and the median seconds per frame of each mode.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

from geoprep.synth import LIDAR_MODES, SynthConfig, SynthDrive, paths_for, plan_drive, \
    render_frame
from geoprep.synth.writer import DrivePaths, write_drive_files, write_frame


def time_frame(drive: SynthDrive, paths: DrivePaths, frame: int) -> tuple[float, float]:
    """Seconds to render and to write ``frame`` of ``drive``."""
    start = time.perf_counter()
    data = render_frame(drive, frame)
    rendered = time.perf_counter()
    write_frame(paths, frame, data)
    return rendered - start, time.perf_counter() - rendered


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--size", default="1242x375", help="WxH")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = SynthConfig(frames=args.frames, size=(width, height), seed=args.seed)
    drives = {lidar: plan_drive(dataclasses.replace(config, lidar=lidar))
              for lidar in LIDAR_MODES}
    timings: dict[str, list[tuple[float, float]]] = {lidar: [] for lidar in LIDAR_MODES}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {lidar: paths_for(Path(tmp) / lidar, config) for lidar in LIDAR_MODES}
        for lidar, drive in drives.items():
            write_drive_files(paths[lidar], drive)
        for frame in range(config.frames):
            for lidar, drive in drives.items():
                timings[lidar].append(time_frame(drive, paths[lidar], frame))
    print(f"synth {width}x{height}, {config.frames} frames, "
          f"{len(drives['rolling'].scene.label())} objects; s/frame best (median)")
    for lidar, pairs in timings.items():
        render, write = zip(*pairs)
        total = [r + w for r, w in pairs]
        print(f"  {lidar:8} render {min(render):.3f} ({statistics.median(render):.3f})   "
              f"write {min(write):.3f} ({statistics.median(write):.3f})   "
              f"total {min(total):.3f} ({statistics.median(total):.3f})")


if __name__ == "__main__":
    main()
