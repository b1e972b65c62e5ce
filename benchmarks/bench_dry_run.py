"""``build-shards --dry-run`` at full scale: wall time and peak memory of planning the
eigen_zhou train/val lists plus the Eigen test split (44,931 samples, 60 drives) on a
stand-in raw tree with those drives' names and frame counts (every file a hard link to one
tiny file; see ``tests/standin_tree.py``), written under ``--scratch`` and removed after.

Memory is reported as the Python heap's peak (tracemalloc) of the dry run against that of
only reading the split files (the plan's samples themselves), and the process's peak RSS.
Goal: seconds, and a heap peak within a small multiple of the split files' own.
Usage:
  python benchmarks/bench_dry_run.py [--scratch DIR] [--mode both] [--repeat 3]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.shards.plan import read_split_args  # noqa: E402
from geoprep.splits import SPLITS_DIR  # noqa: E402
from geoprep.stages.shards import ShardOptions  # noqa: E402
from geoprep.stages.shards_dry_run import format_dry_run, run_dry_run  # noqa: E402
from tests.standin_tree import standin_tree  # noqa: E402

SPLITS = ("eigen_zhou", "eigen/test_files.txt")
FILES = ("eigen_zhou/train_files.txt", "eigen_zhou/val_files.txt", "eigen/test_files.txt")


def heap_peak(fn) -> tuple[float, object]:
    """(peak MiB of the Python heap while ``fn()`` runs, its result)."""
    tracemalloc.start()
    result = fn()
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    return peak, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scratch", type=Path, default=Path(__file__).resolve().parents[1] / "scratch")
    parser.add_argument("--mode", default="both", choices=("stereo", "mono", "both"))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    args.scratch.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="dry-run-", dir=args.scratch))
    try:
        tic = time.perf_counter()
        counts = standin_tree(tmp / "raw", [SPLITS_DIR / f for f in FILES])
        made = time.perf_counter() - tic
        options = ShardOptions(splits=SPLITS, mode=args.mode)
        times, cpu = [], []
        for _ in range(args.repeat):
            tic, tic_cpu = time.perf_counter(), time.process_time()
            report = run_dry_run(tmp / "raw", tmp / "work", options)
            times.append(time.perf_counter() - tic)
            cpu.append(time.process_time() - tic_cpu)
        plan_peak, _ = heap_peak(lambda: read_split_args(SPLITS))
        run_peak, report = heap_peak(lambda: run_dry_run(tmp / "raw", tmp / "work", options))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    finally:
        shutil.rmtree(tmp)
    print(format_dry_run(report, limit=3))
    print(f"stand-in tree: {len(counts)} drives, {sum(counts.values())} frames x 3 sensors, "
          f"made in {made:.1f} s (removed)")
    print(f"dry run, mode {args.mode}: {report.samples} samples; wall "
          + ", ".join(f"{t:.2f}" for t in times) + f" s (best {min(times):.2f} s), CPU "
          + ", ".join(f"{t:.2f}" for t in cpu) + " s")
    print(f"heap peak: dry run {run_peak:.1f} MiB, reading the split files alone {plan_peak:.1f} MiB "
          f"({run_peak / plan_peak:.1f}x); process peak RSS {rss:.0f} MiB")


if __name__ == "__main__":
    main()
