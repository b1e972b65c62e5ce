"""Throughput of ``geoprep depth`` and ``geoprep segment`` on a Dask cluster of 1 and of
2 worker processes (one thread each), same drives, same run: frames/s and the ratio.

A Dask ``LocalCluster`` on this machine stands in for N machines: each worker is a
separate process with its own onnxruntime session (``--threads 1``), fed by the same
stage runner as ``--scheduler tcp://host:8786``. Both clusters are started first; the
worker counts then alternate over ``--rounds`` rounds (1 first in even rounds, 2 first
in odd ones), so that a change in the machine's load hits both. Usage:
  python benchmarks/bench_scale.py [--drives 2] [--frames 24] [--size 1242x375]
  [--model M.onnx] [--workers 1,2] [--rounds 3]
Prints one row per round and (stage, workers), then best and median frames/s and the
speed-up of each worker count over 1 (best over best, median over median).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import statistics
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
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    from distributed import LocalCluster

    from geoprep.stages.depth import DepthOptions, run_depth
    from geoprep.stages.segment import SegmentOptions, run_segment
    from geoprep.stages.synth import run_synth

    width, height = (int(v) for v in args.size.split("x"))
    counts = [int(w) for w in args.workers.split(",")]
    work = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    try:
        raw = work / "raw"
        for drive in range(1, args.drives + 1):
            run_synth(raw, frames=args.frames, size=(width, height), seed=drive, drive=drive,
                      progress=False)
        frames = args.drives * args.frames
        print(f"{args.drives} synthetic drive(s) x {args.frames} frames {width}x{height}, "
              f"tasks of {args.chunk} frames, {os.cpu_count()} CPU(s), {args.rounds} rounds, "
              f"load {os.getloadavg()[0]:.2f}")
        with contextlib.ExitStack() as stack:
            addresses = {count: stack.enter_context(LocalCluster(
                n_workers=count, threads_per_worker=1, processes=True,
                dashboard_address=None)).scheduler_address for count in counts}

            def run(stage: str, count: int, workdir: Path) -> float:
                shutil.rmtree(workdir, ignore_errors=True)
                start = time.perf_counter()
                if stage == "depth":
                    run_depth(raw, workdir, DepthOptions(
                        scheduler=addresses[count], chunk=args.chunk, force=True),
                        progress=False)
                else:
                    run_segment(raw, workdir, SegmentOptions(
                        model=args.model, threads=1, scheduler=addresses[count],
                        chunk=args.chunk, force=True), progress=False)
                return frames / (time.perf_counter() - start)

            stages = ("depth", "segment")
            for count in counts:  # workers import geoprep and open the model
                for stage in stages:
                    run(stage, count, work / "warm")
            rates: dict[tuple[str, int], list[float]] = {(s, n): [] for s in stages
                                                         for n in counts}
            for round_ in range(args.rounds):
                for count in counts if round_ % 2 == 0 else counts[::-1]:
                    for stage in stages:
                        rates[stage, count].append(run(stage, count, work / "work"))
                print(f"  round {round_}: " + ", ".join(
                    f"{s} x{n} {rates[s, n][-1]:.2f}" for s in stages for n in counts)
                    + f" frames/s  (load {os.getloadavg()[0]:.2f})")
        for (stage, count), values in rates.items():
            best, median = max(values), statistics.median(values)
            line = (f"  {stage:8s} {count} worker(s): best {best:7.2f}, median {median:7.2f} "
                    "frames/s")
            if count != counts[0]:
                base = rates[stage, counts[0]]
                line += (f"   x{best / max(base):.2f} (best) "
                         f"x{median / statistics.median(base):.2f} (median) of {counts[0]} "
                         "worker(s)")
            print(line)
        print(f"load after: {os.getloadavg()[0]:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
