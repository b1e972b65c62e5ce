"""build-shards throughput on synthetic drives against a plain read-then-write bound.

Builds a synthetic workdir (``--frames`` frames of a ``--size`` drive, gravity, truth
masks), then times, on the same samples:
  plain         read every input file a record uses (4 images, mask, scan) and write
                their bytes into one output file (no decoding, no projection)
  build-shards  ``run_build_shards`` (native PNG copy, mode both, Parquet), --workers
and prints samples/s and MB/s (output bytes) for each and the ratio (goal >= 0.5).
Usage:
  python benchmarks/bench_build_shards.py [--frames 12] [--size 1242x375] [--workers 2]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.stages.shards import ShardOptions, plan_build, run_build_shards  # noqa: E402
from tests.shard_fixtures import synth_workdir  # noqa: E402

GOAL = 0.5


def plain_copy(plan, out: Path) -> tuple[int, int]:
    """Read each record's input files and write them to ``out``; (samples, bytes)."""
    samples = written = 0
    with open(out, "wb") as f:
        for shard in plan.shards:
            for job in shard.samples:
                paths = [s.path for s in job.images if s] + [job.mask.path, job.scan.path]
                for p in paths:
                    written += f.write(Path(p).read_bytes())
                samples += 1
    return samples, written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--size", default="1242x375")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        raw, work = synth_workdir(Path(tmp), frames=args.frames, size=size)
        options = ShardOptions(samples_per_shard=8, workers=args.workers, val_fraction=0.0)
        plan = plan_build(raw, work, options)
        best_plain = best_build = float("inf")
        for _ in range(3):
            start = time.perf_counter()
            samples, plain_bytes = plain_copy(plan, Path(tmp) / "plain.bin")
            best_plain = min(best_plain, time.perf_counter() - start)
            shutil.rmtree(work / "shards", ignore_errors=True)
            start = time.perf_counter()
            summary = run_build_shards(raw, work, options, progress=False, command="bench")
            best_build = min(best_build, time.perf_counter() - start)
    mb = 1e6
    print(f"{samples} samples ({args.frames} frames {args.size}, mode both, native PNG copy), "
          f"workers={args.workers}, best of 3")
    print(f"  plain read+write : {samples / best_plain:8.1f} samples/s "
          f"{plain_bytes / mb / best_plain:8.1f} MB/s")
    print(f"  build-shards     : {summary.samples / best_build:8.1f} samples/s "
          f"{summary.bytes / mb / best_build:8.1f} MB/s")
    ratio = (summary.samples / best_build) / (samples / best_plain)
    print(f"  ratio {ratio:.2f} (goal >= {GOAL})")


if __name__ == "__main__":
    main()
