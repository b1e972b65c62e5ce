"""Throughput of ``geoprep depth`` and ``geoprep segment`` on a Dask cluster of 1 and of
2 worker processes (one thread each), same drives, same run: frames/s and the ratio.

A Dask ``LocalCluster`` on this machine stands in for N machines: each worker is a
separate process with its own onnxruntime session (``--threads 1``), fed by the same
stage runner as ``--scheduler tcp://host:8786``. Usage:
  python benchmarks/bench_scale.py [--drives 2] [--frames 24] [--size 1242x375]
  [--model M.onnx] [--workers 1,2]
Prints one row per (stage, workers) and the speed-up of each worker count over 1.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=2)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", default="1242x375")
    parser.add_argument("--model", type=Path, default=REPO / "geoprep/models/demo_segmenter.onnx")
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--chunk", type=int, default=4, help="frames per task")
    args = parser.parse_args()

    from distributed import LocalCluster

    from geoprep.stages.depth import DepthOptions, run_depth
    from geoprep.stages.segment import SegmentOptions, run_segment
    from geoprep.stages.synth import run_synth

    width, height = (int(v) for v in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    try:
        raw = work / "raw"
        for drive in range(1, args.drives + 1):
            run_synth(raw, frames=args.frames, size=(width, height), seed=drive, drive=drive,
                      progress=False)
        frames = args.drives * args.frames
        print(f"{args.drives} synthetic drive(s) x {args.frames} frames {width}x{height}, "
              f"tasks of {args.chunk} frames, {os.cpu_count()} CPU(s), load "
              f"{os.getloadavg()[0]:.2f}")
        rates: dict[tuple[str, int], float] = {}
        for count in (int(w) for w in args.workers.split(",")):
            with LocalCluster(n_workers=count, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster:
                address = cluster.scheduler_address
                stages = {
                    "depth": lambda wd: run_depth(raw, wd, DepthOptions(
                        scheduler=address, chunk=args.chunk, force=True), progress=False),
                    "segment": lambda wd: run_segment(raw, wd, SegmentOptions(
                        model=args.model, threads=1, scheduler=address, chunk=args.chunk,
                        force=True), progress=False)}
                for stage, run in stages.items():
                    run(work / f"warm-{count}")  # workers import geoprep, open the model
                    start = time.perf_counter()
                    run(work / f"work-{count}")
                    rates[stage, count] = frames / (time.perf_counter() - start)
        base = {stage: rates[stage, n] for (stage, n) in rates if n == 1}
        for (stage, count), rate in sorted(rates.items()):
            ratio = f"  x{rate / base[stage]:.2f} of 1 worker" if stage in base else ""
            print(f"  {stage:8s} {count} worker(s): {rate:7.2f} frames/s{ratio}")
        print(f"load after: {os.getloadavg()[0]:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
