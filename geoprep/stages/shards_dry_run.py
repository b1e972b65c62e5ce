"""``geoprep build-shards --dry-run`` (or ``--plan-only``): the build's plan, at full
scale, without writing anything.

Resolves every split line against the raw tree (the same :func:`missing_source` rule as
the build), runs the leakage guard (a leak fails the dry run as it fails the build), and
reports per split the samples, shards, drives and estimated bytes (the build's own
estimate and shard packing); samples that cannot be built are listed per drive as frame
ranges. Reads folder listings, the calibration files and (native builds) one ``stat`` per
source image; never an image, scan or OXTS packet. Memory: the split files' samples and
one size per sample.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.datasets import Dataset
from geoprep.kitti.calib import Calibration
from geoprep.kitti.raw import KittiRaw
from geoprep.kitti.splits import SIDES, Sample
from geoprep.shards.plan import interleave, pack_shards, read_split_args
from geoprep.stages.shards import (
    DEFAULT_SHARD_MB,
    BuildPlan,
    DriveFiles,
    ShardOptions,
    depth_reusable,
    drive_files,
    fraction_mode,
    missing_source,
    needed_images,
    record_bytes,
    reusable_depth_maps,
    select_samples,
    wanted_drives,
)
from geoprep.workdir import gravity_path, mask_path

MASK_BYTES_PER_PIXEL = 1 / 32
"""Estimate of a native category-mask PNG's bytes per pixel where no mask exists yet
(segmentation masks are large uniform regions; PNG keeps ~1/30 of a byte a pixel)."""


@dataclass(frozen=True)
class SplitPlan:
    """One split of the plan: buildable samples, shard files, drives, estimated bytes."""

    samples: int
    shards: int
    drives: int
    bytes: int


@dataclass(frozen=True)
class MissingGroup:
    """Samples of a split that cannot be built, for one reason, at the same frames of
    each of ``drives`` (drives of the same gap share one group)."""

    split: str
    reason: str
    frames: str
    """The frame numbers as ranges, e.g. ``0-4, 9, 12-20``."""
    drives: tuple[str, ...]
    samples: int


@dataclass(frozen=True)
class DryRunReport:
    """Outcome of :func:`run_dry_run`. ``missing``: samples of drives that are there but
    lack a file; ``needs``: the stage outputs a real build would still lack, as the
    commands that make them; ``seconds``: wall time."""

    raw_root: Path
    splits: dict[str, SplitPlan]
    drives: int
    absent: dict[str, dict[str, int]]
    """Per split, the drives it names that are not under the raw root (-> samples)."""
    missing: list[MissingGroup]
    leaked: dict[str, int]
    val_fraction: float | None
    needs: list[str]
    seconds: float

    @property
    def samples(self) -> int:
        return sum(s.samples for s in self.splits.values())


def frame_ranges(frames: Iterable[int], limit: int = 8) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"`` (sorted, duplicates once; after
    ``limit`` ranges, ``...`` and the number left out)."""
    values = sorted(set(frames))
    if not values:
        return ""
    breaks = np.flatnonzero(np.diff(values) != 1)
    starts = [values[0]] + [values[i + 1] for i in breaks]
    ends = [values[i] for i in breaks] + [values[-1]]
    parts = [str(a) if a == b else f"{a}-{b}" for a, b in zip(starts, ends)]
    more = f", ... ({len(parts) - limit} more ranges)" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more


def drive_list(drives: Iterable[str]) -> str:
    """Drive folder names, compactly per date: ``2011_09_26 drives 0002, 0009; ...``."""
    by_date: dict[str, list[str]] = {}
    for name in sorted(set(drives)):
        date, _, rest = name.partition("_drive_")
        by_date.setdefault(date, []).append(rest.removesuffix("_sync"))
    return "; ".join(f"{date} drive{'s' if len(n) > 1 else ''} {', '.join(n)}"
                     for date, n in by_date.items())


def _reason_kind(reason: str) -> str:
    """A missing-source reason without its frame number, so a drive's samples group."""
    return re.sub(r"frame -?\d+", "frame", reason)


def _folder_sizes(folder: Path, suffix: str) -> dict[int, int]:
    """Frame -> bytes of the ``<digits><suffix>`` files in ``folder`` (none if absent)."""
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return {}
    cut = -len(suffix)
    return {int(e.name[:cut]): e.stat().st_size for e in entries
            if e.name.endswith(suffix) and e.name[:cut].isdigit()}


class _Sizes:
    """Per-sample byte estimates: calibration per date, file sizes per folder listing."""

    def __init__(self, dataset: Dataset, workdir: Path, options: ShardOptions):
        self.dataset, self.workdir, self.options = dataset, workdir, options
        self.calibs: dict[str, Calibration] = {}
        self.folders: dict[tuple[str, str, int], dict[int, int]] = {}

    def _sizes(self, kind: str, ctx: DriveFiles, camera: int) -> dict[int, int]:
        key = (kind, ctx.drive.name, camera)
        if key not in self.folders:
            folder = (ctx.drive.sensor_file(f"image_0{camera}", 0) if kind == "image" else
                      mask_path(self.workdir, ctx.drive.name, camera, 0)).parent
            self.folders[key] = _folder_sizes(folder, ".png")
        return self.folders[key]

    def record(self, ctx: DriveFiles, sample: Sample) -> int:
        date = ctx.drive.date  # one rig a recording day
        if date not in self.calibs:
            self.calibs[date] = self.dataset.calibration(ctx.drive)
        depth_size = self.calibs[date].camera(sample.camera).S_rect
        if self.options.resize is not None:
            return record_bytes(self.options, depth_size,
                                [0] * len(needed_images(self.options.mode, sample)), 0)
        images = [self._sizes("image", ctx, SIDES[side])[frame]
                  for side, frame in needed_images(self.options.mode, sample)]
        mask = self._sizes("mask", ctx, sample.camera).get(sample.frame)
        if mask is None:
            mask = int(depth_size[0] * depth_size[1] * MASK_BYTES_PER_PIXEL)
        return record_bytes(self.options, depth_size, images, mask)


def _needs(workdir: Path, planned: Iterable[tuple[str, int]]) -> list[str]:
    """The stage commands a real build would still need first."""
    needs = [] if gravity_path(workdir).exists() else ["`geoprep gravity RAW` (no gravity table)"]
    pairs = sorted(set(planned))
    absent = [(d, c) for d, c in pairs if not mask_path(workdir, d, c, 0).parent.is_dir()]
    if absent:
        cameras = sorted({c for _, c in absent})
        camera = "both" if len(cameras) == 2 else str(cameras[0])
        needs.append(f"`geoprep segment --model MODEL --camera {camera}` (no masks for "
                     f"{len(absent)} of {len(pairs)} drive cameras, e.g. {absent[0][0]} "
                     f"image_0{absent[0][1]})")
    return needs


def run_dry_run(raw_root: Path, workdir: Path, options: ShardOptions) -> DryRunReport:
    """Plan the build of ``options`` over ``raw_root`` and report it; writes nothing.

    Raises:
        GeoprepError: bad options or split files, a raw root without drives, an unreadable
            calibration, or test-split leakage without ``allow_test_leakage``.
    """
    started = time.perf_counter()
    options.validate()
    split_files = read_split_args(options.splits)
    reuse = depth_reusable(workdir, options)
    dataset = KittiRaw(raw_root)
    contexts = {d.name: drive_files(d, reusable_depth_maps(workdir, d.name, reuse))
                for d in wanted_drives(dataset, split_files)}
    guard = BuildPlan(split_files=split_files)
    selected = select_samples(split_files, contexts, options, guard)
    sizes = _Sizes(dataset, workdir, options)
    shard_bytes = int((options.shard_mb or DEFAULT_SHARD_MB) * 2 ** 20)
    splits: dict[str, SplitPlan] = {}
    missing: dict[tuple[str, str, str], list[int]] = {}
    absent: dict[str, dict[str, int]] = {}
    drives: set[str] = set()
    planned: set[tuple[str, int]] = set()
    for split in sorted(selected):
        estimates, names = [], set()
        for sample in interleave(selected[split]):
            ctx = contexts.get(sample.drive)
            if ctx is None:
                counts = absent.setdefault(split, {})
                counts[sample.drive] = counts.get(sample.drive, 0) + 1
                continue
            reason = missing_source(ctx, sample, options.mode)
            if reason is not None:
                missing.setdefault((split, sample.drive, _reason_kind(reason)), []).append(sample.frame)
                continue
            estimates.append(sizes.record(ctx, sample))
            names.add(sample.drive)
            planned.add((sample.drive, sample.camera))
        ranges = pack_shards(np.array(estimates, dtype=np.int64), options.samples_per_shard,
                             None if options.samples_per_shard else shard_bytes) if estimates else []
        splits[split] = SplitPlan(samples=len(estimates), shards=len(ranges), drives=len(names),
                                  bytes=int(sum(estimates)))
        drives |= names
    regrouped: dict[tuple[str, str, str], list[tuple[str, int]]] = {}
    for (split, drive, reason), frames in sorted(missing.items()):
        regrouped.setdefault((split, reason, frame_ranges(frames)), []).append((drive, len(frames)))
    groups = [MissingGroup(split, reason, frames, tuple(d for d, _ in drives),
                           sum(n for _, n in drives))
              for (split, reason, frames), drives in regrouped.items()]
    return DryRunReport(raw_root=raw_root, splits=splits, drives=len(drives), absent=absent,
                        missing=groups,
                        leaked=guard.leaked,
                        val_fraction=options.val_fraction if fraction_mode(split_files) else None,
                        needs=_needs(workdir, planned), seconds=time.perf_counter() - started)


def format_dry_run(report: DryRunReport, limit: int = 20) -> str:
    """The report as a short text: totals, a line per split, the leakage guard's
    verdict, missing samples per drive (at most ``limit`` lines), and what to run first."""
    total_bytes = sum(s.bytes for s in report.splits.values())
    lines = [f"build-shards --dry-run: {report.samples} sample(s) in {len(report.splits)} "
             f"split(s) from {report.drives} drive(s), "
             f"{sum(s.shards for s in report.splits.values())} shard file set(s), ~"
             f"{total_bytes / 2 ** 30:.2f} GiB estimated; planned in {report.seconds:.1f} s, "
             f"nothing written"]
    lines += [f"  {name}: {s.samples} samples, {s.shards} shards, {s.drives} drives, ~"
              f"{s.bytes / 2 ** 30:.2f} GiB" for name, s in report.splits.items()]
    if report.val_fraction is not None:
        lines.append(f"  train/val: every frame of the raw root's drives, val fraction "
                     f"{report.val_fraction:g}")
    lines.append("  leakage guard: " + (", ".join(f"{n} {k} samples from test drives (allowed)"
                                                  for k, n in report.leaked.items())
                                        if report.leaked else "no train/val sample from a test drive"))
    for split, counts in report.absent.items():
        lines.append(f"  {split}: {len(counts)} drive(s) not under the raw root "
                     f"({sum(counts.values())} samples): {drive_list(counts)}")
    if report.missing:
        count = sum(g.samples for g in report.missing)
        drives = len({d for g in report.missing for d in g.drives})
        lines.append(f"  missing: {count} sample(s) of {drives} present drive(s) lack a file "
                     "(the build stops at the first; --on-error skip leaves them out):")
        lines += [f"    {g.split}: {g.samples} sample(s), frames {g.frames} of "
                  f"{drive_list(g.drives)}: {g.reason}" for g in report.missing[:limit]]
        if len(report.missing) > limit:
            lines.append(f"    ... and {len(report.missing) - limit} more group(s)")
    lines += [f"  before building, run {need}" for need in report.needs]
    return "\n".join(lines)
