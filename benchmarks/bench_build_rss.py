"""Peak RSS of ``geoprep build-shards`` for 6, 60 and 600 synthetic frames (goal: flat
within 10%: memory is set by the shard size and workers, not the dataset size).

Each build runs in a fresh subprocess (``python -m geoprep build-shards``, native PNG
copy, mode both, 16 samples per shard); its peak RSS is ``ru_maxrss`` of the waited-for
children (the main process and, with --workers > 1, the largest pool worker).
Usage:
  python benchmarks/bench_build_rss.py [--frames 6 60 600] [--size 320x96] [--workers 1]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.stages.oracle import synth_workdir  # noqa: E402

GOAL = 0.10


def peak_rss_mb(raw: Path, work: Path, workers: int) -> float:
    """Peak RSS (MB) of one build in a subprocess (a wrapper so each measure is fresh)."""
    code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "geoprep",
                          "build-shards", str(raw), "-w", str(work), "-q", "--workers",
                          str(workers), "--samples-per-shard", "16", "--val-fraction", "0.1"],
                         check=True, capture_output=True, text=True).stdout
    return int(out.strip().splitlines()[-1]) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[6, 60, 600])
    parser.add_argument("--size", default="320x96")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    peaks = {}
    for frames in args.frames:
        with tempfile.TemporaryDirectory() as tmp:
            raw, work = synth_workdir(Path(tmp), frames=frames, size=size)
            peaks[frames] = peak_rss_mb(raw, work, args.workers)
        print(f"  {frames:5d} frames ({args.size}): peak RSS {peaks[frames]:7.1f} MB", flush=True)
    spread = (max(peaks.values()) - min(peaks.values())) / min(peaks.values())
    print(f"  spread {spread:.1%} (goal <= {GOAL:.0%}), workers={args.workers}")


if __name__ == "__main__":
    main()
