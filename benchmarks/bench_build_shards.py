"""build-shards throughput on synthetic drives against a plain read-then-write bound.

Builds a synthetic workdir (``--drives`` drives of ``--frames`` frames at ``--size``,
gravity, truth masks; ``--copies N`` hard-links every drive N times under new numbers)
and, with ``--copies 1``, a second workdir where ``geoprep depth`` ran first, built
from a copy of the raw tree without its scans (the maps then stand in for them). For each
variant it times, alternately and ``--repeat`` times on the same samples (input in the
page cache after the first round, nothing left to write back before each):
  plain         read every input file a record reads (4 images, the mask, and the scan
                or, in the depth variant, the depth PNG), each time a record reads it,
                and write their bytes into one output file; one process, no decoding,
                no checks, no fsync (the goal's bound); again to disk, as the build
                writes a shard (4 MB at a time with direct I/O while copying, fsync at
                the end), and to disk with the build's checksum (BLAKE3) of the output too
  build-shards  ``run_build_shards`` end to end (planning, --workers pool, native PNG
                copy, mode both, Parquet, BLAKE3, direct I/O, fsync, manifest)
and prints samples/s, input MB/s (the records' input bytes per second; the build reads
an image once per window, plain once per use), the build's output MB/s, CPU ms per
sample (this process and its pool workers) and the ratio of samples/s build/plain for
each plain row (goal >= 0.8 against plain read+write, and <= 5 ms of CPU a sample), best against best and per round
(less exposed to the machine's load changing between the two). Then, per variant, the
build's per-stage ms/sample (every shard written inline in this process, each stage
timed where the worker calls it; see ``build_stages.py``) and the planning time. The
machine's load average is printed before and after: other jobs on the cores skew both
rows, so read best-of.

Scale: a real build cannot keep its output in the page cache (KITTI raw is 175 GB), so
neither may the bound. By default each drive is hard-linked 21 times (3192 samples,
11 GB of plain output, 5 GB of shards; ~6 min): the plain copy then runs at the disk's
sustained speed (~700-950 MB/s on the project's VM; the issue quotes ~700). With
``--copies 1`` (152 samples, 540 MB; ~1.5 min) the plain copy never leaves the page
cache (2.6-2.8 GB/s), which no durable build of that output can match; that run also
times the depth-map variant.
Usage:
  python benchmarks/bench_build_shards.py [--drives 2] [--frames 40] [--size 1242x375]
      [--copies 21] [--workers 2] [--repeat 3] [--samples-per-shard 8] [--keep DIR]
``--keep DIR`` generates the synthetic workdirs in a subfolder of DIR named for the
data's options once, and reuses them.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.shards.allocator import arrow_on_system_allocator  # noqa: E402

arrow_on_system_allocator()  # as the command line does, before pyarrow loads

from build_stages import stage_timings  # noqa: E402  (the script's folder is on sys.path)
from geoprep.io.digest import DEFAULT_HASH, Hash  # noqa: E402
from geoprep.io.writeback import WritebackFile  # noqa: E402
from geoprep.kitti.discovery import find_drives  # noqa: E402
from geoprep.stages.depth import DepthOptions, run_depth  # noqa: E402
from geoprep.stages.gravity import run_gravity  # noqa: E402
from geoprep.stages.shards import (  # noqa: E402
    BuildPlan,
    ShardOptions,
    plan_build,
    run_build_shards,
)
from geoprep.stages.oracle import synth_workdir  # noqa: E402

GOAL = 0.8
"""build-shards samples/s over the plain read+write's, past the page cache (issue 17)."""
CPU_GOAL_MS = 5.0
"""CPU ms a sample of the whole build (this process and its pool workers)."""
MB = 1e6


def input_paths(plan: BuildPlan) -> list[list[str]]:
    """Per sample, the files its record reads: images, mask, depth PNG or scan."""
    return [[s.path for s in job.images if s] + [job.mask.path, job.depth_png or job.scan.path]
            for shard in plan.shards for job in shard.samples]


def plain_copy(samples: list[list[str]], out: Path, to_disk: bool = False,
               algorithm: Hash | None = None) -> int:
    """Read each sample's input files and write their bytes to ``out``; bytes written.

    ``to_disk``: write as the build writes its shards (a :class:`WritebackFile`: direct
    I/O where the file system takes it, the disk writing while the copy goes on; an
    fsync at the end); ``algorithm``: also
    checksum what is written, as the build does."""
    written = 0
    with WritebackFile(out, algorithm) if to_disk else open(out, "wb") as f:
        for paths in samples:
            for path in paths:
                with open(path, "rb") as src:
                    written += f.write(src.read())
    if to_disk:  # as geoprep.io.atomic.atomic_path does
        with open(out, "rb+") as f:
            os.fsync(f.fileno())
    return written


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its waited-for children."""
    own, children = (resource.getrusage(who) for who in
                     (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@dataclass
class Timing:
    """Best wall time of a timed action over the repeats, its CPU time, and every
    round's wall time."""

    seconds: float = float("inf")
    cpu: float = 0.0
    rounds: list[float] = field(default_factory=list)

    def record(self, seconds: float, cpu: float) -> None:
        self.rounds.append(seconds)
        if seconds < self.seconds:
            self.seconds, self.cpu = seconds, cpu


def timed(action, timing: Timing):
    """Run ``action()``, record its wall and CPU time in ``timing``, return its value.

    ``os.sync()`` first, untimed: each action starts with nothing waiting to be written
    back."""
    os.sync()
    cpu, start = cpu_seconds(), time.perf_counter()
    value = action()
    timing.record(time.perf_counter() - start, cpu_seconds() - cpu)
    return value


def workdirs(root: Path, drives: int, frames: int, size: tuple[int, int], copies: int
             ) -> tuple[Path, Path]:
    """(raw, workdir) under ``root``, made once: ``drives`` synthetic drives, each also
    hard-linked ``copies - 1`` times under new drive numbers (raw files and masks; the
    gravity table is recomputed), so a build can outgrow the page cache while the input
    stays as small as the synthetic drives."""
    raw, work = root / "raw", root / "work"
    complete = (work / "gravity.parquet").exists() and len(find_drives(raw)) == drives * copies
    if not complete:
        shutil.rmtree(root, ignore_errors=True)
        synth_workdir(root, frames=frames, drives=tuple(range(1, drives + 1)), size=size)
        originals = find_drives(raw)  # the synthetic drives (not raw/truth/)
        if copies > 1:  # the table is rewritten last, so its presence means complete
            (work / "gravity.parquet").unlink()
        for copy in range(1, copies):
            for number, drive in enumerate(originals, start=1 + copy * len(originals)):
                name = f"{drive.date}_drive_{number:04d}_sync"
                shutil.copytree(drive.path, drive.date_dir / name, copy_function=os.link)
                shutil.copytree(work / "masks" / drive.name, work / "masks" / name,
                                copy_function=os.link)
        if copies > 1:
            run_gravity(raw, work, progress=False)
    return raw, work


def depth_workdirs(root: Path, raw: Path, work: Path) -> tuple[Path, Path]:
    """(raw without scans, workdir with ``geoprep depth`` run) under ``root``, made once
    from ``raw`` and ``work``."""
    no_scans, with_depth = root / "raw_no_scans", root / "work_depth"
    if not no_scans.exists():  # made last, under a temporary name: it means complete
        partial = root / "raw_no_scans.partial"
        for folder in (with_depth, partial):
            shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(work, with_depth)
        run_depth(raw, with_depth, DepthOptions(cameras=(2, 3)), progress=False)
        shutil.copytree(raw, partial, ignore=shutil.ignore_patterns("*.bin"),
                        copy_function=os.link)
        partial.rename(no_scans)
    return no_scans, with_depth


def compare(name: str, raw: Path, work: Path, options: ShardOptions, repeat: int,
            scratch: Path) -> None:
    """Print plain vs build-shards throughput and the build's per-stage ms/sample."""
    start = time.perf_counter()
    plan = plan_build(raw, work, options)
    planning = time.perf_counter() - start
    samples = input_paths(plan)
    plain, on_disk, hashed, build = Timing(), Timing(), Timing(), Timing()
    out = scratch / "plain.bin"
    for _ in range(repeat):
        # every copy and build writes new files, as the first round does: truncating the
        # last copy's 540 MB first (ext4 mounted with discard) held the next copy to
        # ~250 samples/s instead of ~730
        out.unlink(missing_ok=True)
        read = timed(lambda: plain_copy(samples, out), plain)
        out.unlink()
        timed(lambda: plain_copy(samples, out, to_disk=True), on_disk)
        out.unlink()
        timed(lambda: plain_copy(samples, out, to_disk=True, algorithm=DEFAULT_HASH), hashed)
        shutil.rmtree(work / "shards", ignore_errors=True)
        summary = timed(lambda: run_build_shards(raw, work, options, progress=False,
                                                 command="bench"), build)
    n = len(samples)
    assert summary.samples == n, (summary.samples, n)
    print(f"{name}: {n} samples, {read / MB / n:.2f} MB read per sample, {plan.depth_source}")
    rows = (("plain read+write", plain, read), ("plain, to disk", on_disk, read),
            (f"  + {DEFAULT_HASH}", hashed, read), ("build-shards", build, summary.bytes))
    for label, t, out in rows:
        print(f"  {label:17s}: {n / t.seconds:7.1f} samples/s  in {read / MB / t.seconds:7.1f} "
              f"MB/s  out {out / MB / t.seconds:7.1f} MB/s  cpu {1e3 * t.cpu / n:5.1f} ms/sample"
              f"  (rounds: {' '.join(f'{n / r:.0f}' for r in t.rounds)})")
    cpu_ms = 1e3 * build.cpu / n
    print(f"  build-shards CPU {cpu_ms:.1f} ms/sample (goal <= {CPU_GOAL_MS}: "
          f"{'met' if cpu_ms <= CPU_GOAL_MS else 'not met'})")
    for label, bound in (("plain read+write", plain), ("plain, to disk", on_disk),
                         (f"plain, to disk + {DEFAULT_HASH}", hashed)):
        ratio = bound.seconds / build.seconds
        per_round = sorted(p / b for p, b in zip(bound.rounds, build.rounds))
        verdict = f" (goal >= {GOAL}: {'met' if ratio >= GOAL else 'not met'})" \
            if bound is plain else ""
        print(f"  build / {label}: {ratio:.2f}{verdict}; per round (timed back to back) min "
              f"{per_round[0]:.2f}, median {per_round[len(per_round) // 2]:.2f}, max "
              f"{per_round[-1]:.2f}")
    stages = stage_timings(plan.shards)
    wall, cpu = stages.pop("total")
    print(f"  per stage, inline, ms/sample wall / CPU (planning {1e3 * planning / n:.2f} wall; "
          f"all inline writes {wall:.2f} / {cpu:.2f}):")
    for label, (wall, cpu) in stages.items():
        if wall >= 0.005:
            print(f"    {label:30s} {wall:6.2f} / {cpu:5.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=2)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", default="1242x375")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--samples-per-shard", type=int, default=8)
    parser.add_argument("--copies", type=int, default=21,
                        help="hard-linked copies of each drive: 21 makes 3192 samples, 11 GB "
                             "of plain output (past the page cache); 1, a quick run that "
                             "fits in it, plus the depth-map variant")
    parser.add_argument("--keep", type=Path, help="folder to keep the synthetic data in")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    options = ShardOptions(samples_per_shard=args.samples_per_shard, workers=args.workers,
                           val_fraction=0.0)
    print(f"load average {os.getloadavg()} on {os.cpu_count()} cores; {args.drives} drives x "
          f"{args.frames} frames {args.size} x {args.copies} copies, mode both, native PNG copy, Parquet, "
          f"{args.samples_per_shard} samples/shard, workers={args.workers} (plain: 1 process), "
          f"best of {args.repeat}")
    with tempfile.TemporaryDirectory() as tmp:
        root = (args.keep or Path(tmp)) / (f"{args.drives}x{args.frames}-{args.size}"
                                           f"-copies{args.copies}")
        raw, work = workdirs(root, args.drives, args.frames, size, args.copies)
        compare("inline depth", raw, work, options, args.repeat, Path(tmp))
        shutil.rmtree(work / "shards", ignore_errors=True)
        if args.copies == 1:
            no_scans, with_depth = depth_workdirs(root, raw, work)
            compare("depth maps of geoprep depth, scans absent", no_scans, with_depth,
                    options, args.repeat, Path(tmp))
            shutil.rmtree(with_depth / "shards", ignore_errors=True)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
