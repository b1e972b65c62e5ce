"""Training throughput: samples/s with batches streamed from shards (ShardDataset through a
DataLoader with ``--workers`` workers) against the same batches held in memory, and the
cost of SIGL per step relative to the baseline losses, and SIGL's share of a whole
training step in each form (``--sigl-region window`` and ``category``; goal <= 15% at
320x96).

Builds a synthetic workdir (one drive of ``--frames`` frames, gravity, truth masks) in a
child process, as ``geoprep train`` finds it, shards it resized to ``--resize`` (mode
both, raw uint8), then runs ``--steps`` training
steps (stereo + SIGL flat/vehicle/construction, batch ``--batch-size``) from each source
after ``--warmup`` untimed steps, and ``--steps`` steps from memory with SIGL off.
The two arms alternate over ``--rounds`` rounds (shards first in even rounds, memory
first in odd ones); the ratio is the median of the per-round ratios. Goal: the shard
loader reaches >= 90% of the in-memory rate. The native row trains on
shards of the same drive stored at its native size (``--native-size``, KITTI's 1242x375 by
default), resized to the input in the DataLoader workers; goal: >= 80% of the pre-resized
shards' rate at 320x96 with ``--workers 2``. Epochs must be long enough
that the DataLoader's start-up per epoch (worker processes are not persistent, so that
they see each epoch's order) is not what is measured: with --frames 12 (6 batches an
epoch) it costs ~20%; the default 40 frames give ~19 batches an epoch. Usage:
  python benchmarks/bench_train.py [--frames 40] [--resize 320x96] [--steps 36] [--workers 1]
      [--native-size 1242x375] [--rounds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import multiprocessing
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.stages.shards import ShardOptions, run_build_shards  # noqa: E402
from geoprep.train.batch import to_device  # noqa: E402
from geoprep.train.objective import objective, scale_weight, sigl_at_scale  # noqa: E402
from geoprep.train.sigl import weighted_sigl  # noqa: E402
from geoprep.train.shard_batches import ShardBatches  # noqa: E402
from geoprep.train.trainer import TrainConfig, build_model  # noqa: E402
from geoprep.stages.oracle import synth_workdir  # noqa: E402

GOAL = 0.9
NATIVE_GOAL = 0.8


def timed_steps(config: TrainConfig, batches, steps: int, warmup: int) -> float:
    """Training samples/s over ``steps`` steps after ``warmup``, batch fetching included."""
    model = build_model(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    spec, weights = config.sigl_spec(), config.loss_weights()
    source = iter(batches)
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        batch = to_device(next(source), torch.device("cpu"))
        terms = objective(model(batch["image"]), batch, weights, spec)
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
    return steps * config.batch_size / (time.perf_counter() - start)


def loss_ms(config: TrainConfig, batches: list, repeat: int) -> float:
    """Best-of-``repeat`` ms of the objective's forward + backward (the model excluded: its
    disparities are computed once and fed in as leaves)."""
    model = build_model(config)
    spec, weights = config.sigl_spec(), config.loss_weights()
    batch = batches[0]
    with torch.no_grad():
        disps = model(batch["image"])
    best = float("inf")
    for _ in range(repeat):
        leaves = [d.clone().requires_grad_() for d in disps]
        tic = time.perf_counter()
        objective(leaves, batch, weights, spec)["total"].backward()
        best = min(best, time.perf_counter() - tic)
    return 1000 * best


SIGL_GOAL = 0.15
"""SIGL's share of a training step at 320x96 (issue 15)."""


def step_ms(config: TrainConfig, batch: dict, repeat: int) -> float:
    """Best-of-``repeat`` ms of one whole training step on ``batch`` (forward, losses,
    backward, Adam)."""
    model = build_model(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    spec, weights = config.sigl_spec(), config.loss_weights()
    best = float("inf")
    for _ in range(repeat + 1):  # the first is a warm-up
        tic = time.perf_counter()
        terms = objective(model(batch["image"]), batch, weights, spec)
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
        best = min(best, time.perf_counter() - tic)
    return 1000 * best


def sigl_ms(config: TrainConfig, batch: dict, repeat: int) -> float:
    """Best-of-``repeat`` ms of SIGL alone at every scale, forward + backward to the
    disparities (fed in as leaves), as the objective computes it."""
    model = build_model(config)
    spec, weights = config.sigl_spec(), config.loss_weights()
    with torch.no_grad():
        disps = model(batch["image"])
    best = float("inf")
    for _ in range(repeat + 1):
        leaves = [d[:, :1].clone().requires_grad_() for d in disps]
        tic = time.perf_counter()
        total = sum(scale_weight(spec, s, len(leaves)) * weighted_sigl(
            sigl_at_scale(d, batch, spec, s, weights.sigl_max_depth), spec) for s, d in enumerate(leaves))
        total.backward()
        best = min(best, time.perf_counter() - tic)
    return 1000 * best


def sigl_region_rows(config: TrainConfig, batch: dict, repeat: int) -> list[str]:
    """SIGL's share of a training step in each form (``--sigl-region``): SIGL timed alone
    against a whole step without it, best of ``repeat`` each, in one run."""
    plain = step_ms(dataclasses.replace(config, sigl=False), batch, repeat)
    rows = [f"training step without SIGL: {plain:.1f} ms (best of {repeat})"]
    for region in ("window", "category"):
        cost = sigl_ms(dataclasses.replace(config, sigl_region=region, category_weights=None), batch, repeat)
        share = cost / (plain + cost)
        rows.append(f"  --sigl-region {region:8s}: SIGL {cost:.1f} ms = {share:.1%} of a step "
                    f"(goal <= {SIGL_GOAL:.0%}: {'PASS' if share <= SIGL_GOAL else 'FAIL'})")
    return rows


def streamed(shards: ShardBatches):
    """The batches of epoch 0, 1, ... without end."""
    return itertools.chain.from_iterable(shards.batches(e) for e in itertools.count())


def first_batch_s(shards: ShardBatches, epoch: int) -> float:
    """Seconds from asking for ``epoch``'s batches to the first one (the DataLoader's
    workers start anew each epoch)."""
    start = time.perf_counter()
    batches = shards.batches(epoch)
    next(batches)
    elapsed = time.perf_counter() - start
    batches.close()
    return elapsed


def build_workdirs(root: Path, frames: int, native_size: tuple[int, int],
                   resize: tuple[int, int]) -> None:
    """Child process: ``root/work`` (a synthetic drive, gravity, truth masks, shards
    resized to ``resize``) and ``root/work-native`` (the same, shards at native size).
    Built away from the timing process, whose heap then is that of a ``geoprep train``
    process: synth's and build-shards' large transient buffers raise glibc's dynamic
    mmap threshold, and then each epoch's DataLoader fork costs the trainer
    copy-on-write faults (2026-12-24: the shard arm at 80-88% of the in-memory rate in
    four runs so, 94% with the workdir built here, 102% with ``MALLOC_MMAP_THRESHOLD_``
    fixed; docs/benchmarks.md)."""
    raw, work = synth_workdir(root, frames=frames, size=native_size)
    run_build_shards(raw, work, ShardOptions(resize=resize, val_fraction=0.0, workers=1),
                     progress=False)
    native = work.parent / "work-native"
    shutil.copytree(work, native, ignore=shutil.ignore_patterns("shards"))
    run_build_shards(raw, native, ShardOptions(val_fraction=0.0, workers=1), progress=False)


def native_rate(work: Path, config: TrainConfig, args: argparse.Namespace) -> float:
    """Training samples/s from native-size shards of ``work``'s drive (its copy built
    without --resize by :func:`build_workdirs`), resized to the input as the workers
    decode them."""
    shards = ShardBatches(work.parent / "work-native" / "shards", "train", args.batch_size,
                          num_workers=args.workers, views=config.mode,
                          size=(config.width, config.height))
    return timed_steps(config, streamed(shards), args.steps, args.warmup)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--resize", default="320x96")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=36)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3,
                        help="rounds of the shards and memory arms, alternating (medians)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=10, help="best of N for the SIGL rows")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--native-size", default="1242x375", help="synthetic drive's (native) WxH")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.resize.split("x"))
    native_size = tuple(int(v) for v in args.native_size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        builder = multiprocessing.get_context("spawn").Process(
            target=build_workdirs, args=(Path(tmp), args.frames, native_size, (width, height)))
        builder.start()
        builder.join()
        if builder.exitcode:
            raise SystemExit(f"building the workdir failed (exit {builder.exitcode})")
        work = Path(tmp) / "work"
        shards = ShardBatches(work / "shards", "train", args.batch_size, num_workers=args.workers,
                              views="stereo")
        total = args.warmup + args.steps
        epochs = range(total // len(shards) + 1)
        memory = list(itertools.islice(itertools.chain.from_iterable(shards.batches(e) for e in epochs), total))
        config = TrainConfig(height=height, width=width, batch_size=args.batch_size, min_region_pixels=64)
        rates: dict[str, list[float]] = {"shards": [], "memory": []}
        for round_ in range(args.rounds):  # alternating, so that neither arm is always first
            for arm in (("shards", "memory") if round_ % 2 == 0 else ("memory", "shards")):
                rates[arm].append(timed_steps(config, streamed(shards) if arm == "shards" else memory,
                                              args.steps, args.warmup))
        rate_shards, rate_memory = (statistics.median(rates[arm]) for arm in ("shards", "memory"))
        startup = statistics.median(first_batch_s(shards, epoch) for epoch in range(3))
        paired = statistics.median(s / m for s, m in zip(rates["shards"], rates["memory"]))
        rate_native = native_rate(work, config, args)
        loss_sigl = loss_ms(config, memory, 5)
        loss_plain = loss_ms(dataclasses.replace(config, sigl=False), memory, 5)
        region_rows = sigl_region_rows(config, memory[0], args.repeat)
    print(f"input {width}x{height}, batch {args.batch_size}, {args.steps} timed steps, "
          f"{args.workers} loader worker(s), torch threads {torch.get_num_threads()}")
    print(f"from memory:  {rate_memory:7.2f} samples/s (median of {args.rounds} rounds: "
          f"{', '.join(f'{r:.2f}' for r in rates['memory'])})")
    print(f"from shards:  {rate_shards:7.2f} samples/s (rounds: {', '.join(f'{r:.2f}' for r in rates['shards'])}); "
          f"per round {paired:.0%} of memory (median; goal >= {GOAL:.0%}: "
          f"{'PASS' if paired >= GOAL else 'FAIL'})")
    epoch_s = len(shards) * args.batch_size / rate_memory
    print(f"  a new epoch's first batch from shards (loader workers start): {startup:.2f} s, "
          f"{startup / epoch_s:.0%} of an epoch of {len(shards)} steps at the in-memory rate")
    print(f"from native {native_size[0]}x{native_size[1]} shards, resized in the loader: "
          f"{rate_native:7.2f} samples/s  ({rate_native / rate_shards:.0%} of the pre-resized shards; "
          f"goal >= {NATIVE_GOAL:.0%}: {'PASS' if rate_native >= NATIVE_GOAL * rate_shards else 'FAIL'})")
    print(f"losses per step (forward + backward, model excluded, best of 5): baseline {loss_plain:.1f} ms, "
          f"with SIGL {loss_sigl:.1f} ms (SIGL +{loss_sigl - loss_plain:.1f} ms, "
          f"{(loss_sigl - loss_plain) / loss_plain:+.0%})")
    print("\n".join(region_rows))


if __name__ == "__main__":
    main()
