"""Seconds per synthetic frame (two camera images + one LiDAR scan), render vs write.

Usage:
  python benchmarks/bench_synth.py [--frames N] [--size WxH] [--seed S]
Renders N frames (default 5) of the default 1242x375 drive and writes them to a
temporary folder, timing each part; prints the median seconds per frame.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from geoprep.synth import SynthConfig, paths_for, plan_drive, render_frame
from geoprep.synth.writer import write_drive_files, write_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--size", default="1242x375", help="WxH")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = SynthConfig(frames=args.frames, size=(width, height), seed=args.seed)

    start = time.perf_counter()
    drive = plan_drive(config)
    plan = time.perf_counter() - start
    render, write = [], []
    with tempfile.TemporaryDirectory() as tmp:
        paths = paths_for(Path(tmp), config)
        write_drive_files(paths, drive)
        for frame in range(config.frames):
            start = time.perf_counter()
            data = render_frame(drive, frame)
            render.append(time.perf_counter() - start)
            start = time.perf_counter()
            write_frame(paths, frame, data)
            write.append(time.perf_counter() - start)
    r, w = statistics.median(render), statistics.median(write)
    print(f"synth {width}x{height}, {config.frames} frames, {len(drive.scene.label())} objects "
          f"(plan {plan:.3f} s)")
    print(f"  render {r:.3f} s/frame   write {w:.3f} s/frame   total {r + w:.3f} s/frame")


if __name__ == "__main__":
    main()
