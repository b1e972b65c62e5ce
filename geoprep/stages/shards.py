"""Stage ``geoprep build-shards``: join every stage's output per sample into training
shards (Parquet and/or HDF5), with a manifest written last.

Planning runs in the main process (split selection, leakage guard, drive interleaving,
shard packing, and the per-sample values that need whole-drive context: intrinsics,
gravity rows, OXTS poses, scan motion). Each shard is then one stage-runner task
(:mod:`geoprep.shards.shard_job`: inline, process pool or Dask); a finished shard is
skipped on re-run, so an interrupted build resumes to the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from geoprep import __version__
from geoprep.errors import GeoprepError, OnError, Policy, Skipped
from geoprep.fix_commands import command, segment_command
from geoprep.geometry.intrinsics import resized_intrinsics
from geoprep.geometry.oxts_pose import poses_world_imu, relative_camera_poses
from geoprep.geometry.scan_depth import ScanMotion
from geoprep.datasets import Dataset, Drive
from geoprep.io.digest import DEFAULT_HASH, HASHES, Hash, file_digest
from geoprep.io.staging import open_staging, publish, staging_path
from geoprep.kitti.calib import Calibration
from geoprep.kitti.raw import KittiRaw
from geoprep.kitti.scan_motion import DriveMotion
from geoprep.kitti.splits import SIDES, Sample
from geoprep.log import logger
from geoprep.shards.allocator import reuse_freed_memory
from geoprep.shards.formats import FORMATS, Format
from geoprep.shards.manifest import MANIFEST, MANIFEST_VERSION, write_manifest
from geoprep.shards.plan import (
    SplitFile,
    check_leakage,
    fraction_splits,
    interleave,
    is_test_split,
    pack_shards,
    read_split_args,
)
from geoprep.shards.records import Encoding, SampleJob, Source, relative
from geoprep.shards.schema import SCHEMA_NAME, SCHEMA_VERSION, Codec, Mode
from geoprep.runner import Backend, Task, TaskResult, remove_temp_files, run_tasks
from geoprep.shards.shard_job import (ShardJob, group_shards, group_task, shard_as_task,
                                      shard_records, shard_results)
from geoprep.stages.summary_lines import skipped_lines
from geoprep.workdir import (
    depth_fingerprint,
    depth_options_path,
    depth_png_path,
    gravity_path,
    mask_path,
    masks_options_path,
    oracle_masks_path,
    read_options_record,
    shards_dir,
)

STALE_RE = re.compile(r".+-\d{5}\.(parquet|h5|json)|\..+\.tmp")
"""Shard files and ``.done`` records, and temporary files an interrupted build left."""
DEFAULT_SHARD_MB = 256.0
OTHER_SIDE = {"l": "r", "r": "l"}


@dataclass(frozen=True)
class ShardOptions:
    """Options of ``geoprep build-shards`` (see its ``--help``)."""

    splits: tuple[str, ...] = ()
    formats: tuple[Format, ...] = ("parquet",)
    samples_per_shard: int | None = None
    shard_mb: float | None = None
    mode: Mode = "both"
    resize: tuple[int, int] | None = None
    codec: Codec | None = None
    val_fraction: float = 0.1
    workers: int = 0
    scheduler: str | None = None
    on_error: OnError = "fail"
    allow_test_leakage: bool = False
    batch_rows: int = 16
    min_depth: float = 0.1
    hash: Hash = DEFAULT_HASH

    @property
    def image_codec(self) -> Codec:
        """``png`` for native images (the bytes are copied); ``raw`` by default resized."""
        return self.codec or ("raw" if self.resize else "png")

    def validate(self) -> None:
        """Raise GeoprepError on an inconsistent option set."""
        if not self.formats or any(f not in FORMATS for f in self.formats):
            raise GeoprepError(f"--format must be parquet, hdf5 or both, got {self.formats}")
        if self.resize is None and self.image_codec != "png":
            raise GeoprepError("--image-codec applies to resized images only (--resize WxH): "
                               "native images are stored as their original PNG bytes")
        if self.resize is not None and min(self.resize) < 1:
            raise GeoprepError(f"--resize must be positive, got {self.resize}")
        if self.samples_per_shard is not None and self.shard_mb is not None:
            raise GeoprepError("give --samples-per-shard or --shard-mb, not both")
        if self.batch_rows < 1:
            raise GeoprepError("batch rows must be >= 1")
        if self.hash not in HASHES:
            raise GeoprepError(f"--hash must be one of {', '.join(HASHES)}, got {self.hash!r}")

    def fingerprint(self) -> dict:
        """What determines the bytes of the shards (workers, scheduler, policy and the
        manifest's checksum algorithm do not)."""
        return {"splits": list(self.splits), "formats": list(self.formats),
                "samples_per_shard": self.samples_per_shard,
                "shard_mb": self.shard_mb if self.samples_per_shard else
                (self.shard_mb or DEFAULT_SHARD_MB), "mode": self.mode,
                "resize": list(self.resize) if self.resize else None,
                "image_codec": self.image_codec, "val_fraction": self.val_fraction,
                "allow_test_leakage": self.allow_test_leakage, "batch_rows": self.batch_rows,
                "min_depth": self.min_depth, "schema_version": SCHEMA_VERSION,
                "geoprep_version": __version__}


@dataclass
class DriveFiles:
    """Which frames of a drive have which files (from folder listings only): enough to
    decide which samples can be built (:func:`missing_source`)."""

    drive: Drive
    frames: dict[str, set[int]]
    """Per side (``l``, ``r``), the frames with an image."""
    scans: set[int]
    depth_maps: dict[str, set[int]]
    """Per side, the frames with a reusable ``geoprep depth`` map (read where the scan is
    absent; projecting the scan is faster: 1.5 against 2.7 ms a 1242x375 sample)."""

    def has_depth(self, side: str, frame: int) -> bool:
        """Whether the frame's ground truth can be had for ``side``: scan or depth map."""
        return frame in self.scans or frame in self.depth_maps[side]


@dataclass
class DriveContext(DriveFiles):
    """Per-drive values the planner shares between samples: the files, calibration,
    OXTS motion and poses."""

    calib: Calibration
    motion: DriveMotion
    T_world_imu: dict[int, np.ndarray]


@dataclass
class BuildPlan:
    """The shards to write and what planning set aside."""

    shards: list[ShardJob] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    leaked: dict[str, int] = field(default_factory=dict)
    split_files: list[SplitFile] = field(default_factory=list)
    drives: dict[str, list[str]] = field(default_factory=dict)
    depth_source: str = "projected inline by the projection core (geoprep depth's)"
    gravity_method: str = ""


def read_gravity(workdir: Path, raw_root: Path) -> tuple[dict[tuple[str, int], tuple[float, ...]], str]:
    """(drive, frame) -> gravity_cam from ``<workdir>/gravity.parquet``, and its method.

    Raises:
        GeoprepError: the file is missing (names ``geoprep gravity RAW_ROOT``) or unreadable.
    """
    path = gravity_path(workdir)
    if not path.exists():
        raise GeoprepError(f"no gravity table: run `{command('gravity', workdir, raw_root)}` "
                           "first", path)
    table = pq.read_table(path, columns=["drive", "frame", "gravity_cam", "method"])
    vectors = table.column("gravity_cam").combine_chunks().flatten().to_numpy().reshape(-1, 3)
    keys = zip(table.column("drive").to_pylist(), table.column("frame").to_pylist())
    methods = sorted(set(table.column("method").to_pylist()))
    return {k: tuple(map(float, v)) for k, v in zip(keys, vectors)}, ",".join(methods)


def reusable_depth_maps(workdir: Path, drive: str, reuse: bool) -> dict[str, set[int]]:
    """Per side, the frames of ``drive`` that have a ``geoprep depth`` map (none unless
    ``reuse``: made with the options this build projects with)."""
    out: dict[str, set[int]] = {}
    for side, camera in SIDES.items():
        folder = depth_png_path(workdir, drive, camera, 0).parent
        out[side] = {int(p.stem) for p in folder.glob("*.png") if p.stem.isdigit()} \
            if reuse and folder.is_dir() else set()
    return out


def drive_files(drive: Drive, depth_maps: dict[str, set[int]]) -> DriveFiles:
    """The frames of ``drive`` with images (per side) and scans, from folder listings."""
    return DriveFiles(
        drive=drive,
        frames={side: set(drive.frames(f"image_0{cam}").tolist()) for side, cam in SIDES.items()},
        scans=set(drive.frames("velodyne_points").tolist()), depth_maps=depth_maps)


def _drive_context(drive: Drive, dataset: Dataset, on_error: OnError,
                   depth_maps: dict[str, set[int]]) -> DriveContext:
    motion = dataset.motion(drive, True, on_error)
    poses: dict[int, np.ndarray] = {}
    if motion.oxts is not None and len(motion.oxts):
        values = motion.oxts.columns("lat", "lon", "alt", "roll", "pitch", "yaw")
        T = poses_world_imu(*values.T)
        poses = dict(zip(motion.oxts.frames.tolist(), T))
    files = drive_files(drive, depth_maps)
    return DriveContext(drive=drive, frames=files.frames, scans=files.scans,
                        depth_maps=files.depth_maps, calib=dataset.calibration(drive),
                        motion=motion, T_world_imu=poses)


def needed_images(mode: Mode, sample: Sample) -> list[tuple[str, int]]:
    """(side, frame) images a sample of ``mode`` needs, target first."""
    need = [(sample.side, sample.frame)]
    if mode in ("stereo", "both"):
        need.append((OTHER_SIDE[sample.side], sample.frame))
    if mode in ("mono", "both"):
        need += [(sample.side, sample.frame - 1), (sample.side, sample.frame + 1)]
    return need


def missing_source(ctx: DriveFiles | None, sample: Sample, mode: Mode) -> str | None:
    """Why ``sample`` cannot be built from the raw tree (None if it can)."""
    if ctx is None:
        return "drive not found under the raw root"
    for side, frame in needed_images(mode, sample):
        if frame not in ctx.frames[side]:
            return (f"no image_0{SIDES[side]} frame {frame} (mode {mode} needs frame ± 1 and "
                    "the other side)" if frame != sample.frame or side != sample.side
                    else f"no image_0{SIDES[side]} frame {frame}")
    if not ctx.has_depth(sample.side, sample.frame):
        return f"no Velodyne scan for frame {sample.frame}"
    return None


def _candidates(contexts: dict[str, DriveFiles], mode: Mode) -> list[Sample]:
    """Every (drive, frame, side) buildable in ``mode`` (for the val-fraction split)."""
    out = []
    for ctx in contexts.values():
        for side in SIDES:
            for frame in sorted(ctx.frames[side]):
                sample = Sample(ctx.drive.date, ctx.drive.name, frame, side)
                if missing_source(ctx, sample, mode) is None:
                    out.append(sample)
    return out


def depth_reusable(workdir: Path, options: ShardOptions) -> bool:
    """Whether ``geoprep depth`` maps in the workdir hold exactly the values we project."""
    return (read_options_record(depth_options_path(workdir))
            == depth_fingerprint(legacy_eigen=False, deskew=True, min_depth=options.min_depth))


def _pose(ctx: DriveContext, other: int, frame: int, camera: int) -> tuple[float, ...] | None:
    if other not in ctx.T_world_imu or frame not in ctx.T_world_imu:
        return None
    T = relative_camera_poses(ctx.T_world_imu[other], ctx.T_world_imu[frame],
                              ctx.calib.camera(camera).T_cam_imu)
    return tuple(T.ravel().tolist())


class _Planner:
    """Turns samples into :class:`SampleJob`s, raising or recording what is missing."""

    def __init__(self, raw_root: Path, workdir: Path, options: ShardOptions,
                 contexts: dict[str, DriveContext], plan: BuildPlan):
        self.raw_root, self.workdir, self.options = raw_root, workdir, options
        self.contexts, self.plan = contexts, plan
        self.policy = Policy(options.on_error)
        self.policy.skipped = plan.skipped
        self.gravity, self.gravity_method = read_gravity(workdir, raw_root)
        self.checked_masks: set[tuple[str, int]] = set()
        self.motions: dict[tuple[str, int], ScanMotion | None] = {}  # both sides share one
        self.sources: dict[tuple[str, str, int], Source] = {}

    def reject(self, split: str, sample: Sample, path: Path | str, line: int | None,
               reason: str) -> None:
        """Raise under ``fail``; record under ``skip``."""
        self.policy.reject(GeoprepError(reason, path, line), split, sample.line())

    def _source(self, ctx: DriveContext, side: str, frame: int) -> Source:
        key = (ctx.drive.name, side, frame)  # an image is read by up to four samples
        if key not in self.sources:
            path = ctx.drive.sensor_file(f"image_0{SIDES[side]}", frame)
            self.sources[key] = Source(str(path), relative(path, self.raw_root))
        return self.sources[key]

    def job(self, split: str, sample: Sample, origin: SplitFile | None) -> SampleJob | None:
        """The job of one sample, or None if it was rejected (under ``skip``).

        ``origin``: the split file that named the sample (errors then cite its line).
        """
        ctx = self.contexts.get(sample.drive)
        reason = missing_source(ctx, sample, self.options.mode)
        if reason is not None:
            if origin is None:
                self.reject(split, sample, self.raw_root / sample.date / sample.drive, None,
                            reason)
            else:
                self.reject(split, sample, origin.path, origin.line_of(sample),
                            f"the split file names a sample that does not exist: {reason}")
            return None
        assert ctx is not None
        camera = SIDES[sample.side]
        mask = mask_path(self.workdir, sample.drive, camera, sample.frame)
        if (sample.drive, camera) not in self.checked_masks:
            if not mask.parent.is_dir():
                raise GeoprepError(f"no masks for {sample.drive} image_0{camera}: run "
                                   f"`{segment_command(self.workdir, camera)}`", mask.parent)
            self.checked_masks.add((sample.drive, camera))
        if not mask.exists():
            self.reject(split, sample, mask, None, "mask missing: run "
                        f"`{segment_command(self.workdir, camera)}` (it resumes and writes only "
                        "the missing masks)")
            return None
        gravity = self.gravity.get((sample.drive, sample.frame))
        if gravity is None:
            self.reject(split, sample, gravity_path(self.workdir), None,
                        f"no gravity row for {sample.drive} frame {sample.frame}: run "
                        f"`{command('gravity', self.workdir, self.raw_root)}` again (or the "
                        "frame's OXTS packet is bad)")
            return None
        if sample.frame in ctx.motion.lost_frames:
            why = ctx.motion.lost_frames[sample.frame]
            self.reject(split, sample, why.path, why.line, f"{why.reason}: the OXTS packet is "
                        "unusable, so the scan cannot be motion-compensated")
            return None
        return self._assemble(split, sample, ctx, camera, mask, gravity)

    def _motion(self, ctx: DriveContext, frame: int) -> ScanMotion | None:
        key = (ctx.drive.name, frame)
        if key not in self.motions:
            self.motions[key] = ctx.motion.motion(frame, ctx.calib)
        return self.motions[key]

    def _assemble(self, split: str, sample: Sample, ctx: DriveContext, camera: int,
                  mask: Path, gravity: tuple[float, ...]) -> SampleJob:
        options, calib = self.options, ctx.calib.camera(camera)
        mode, f = options.mode, sample.frame
        stereo = mode in ("stereo", "both")
        mono = mode in ("mono", "both")
        stored = options.resize or calib.S_rect
        scan = ctx.drive.sensor_file("velodyne_points", f)
        return SampleJob(
            split=split, date=sample.date, drive=sample.drive, frame=f, side=sample.side,
            images=(self._source(ctx, sample.side, f),
                    self._source(ctx, OTHER_SIDE[sample.side], f) if stereo else None,
                    self._source(ctx, sample.side, f - 1) if mono else None,
                    self._source(ctx, sample.side, f + 1) if mono else None),
            mask=Source(str(mask), relative(mask, self.workdir)),
            scan=Source(str(scan), relative(scan, self.raw_root)),
            depth_png=None if f in ctx.scans else
            str(depth_png_path(self.workdir, sample.drive, camera, f)),
            camera=calib, motion=self._motion(ctx, f), min_depth=options.min_depth,
            image_size=tuple(stored),
            K=tuple(resized_intrinsics(calib.K, calib.S_rect, stored).ravel().tolist()),
            baseline_m=ctx.calib.baseline_m, gravity_cam=gravity,
            T_prev_cur=_pose(ctx, f - 1, f, camera) if mono else None,
            T_next_cur=_pose(ctx, f + 1, f, camera) if mono else None)


POINTS_IN_VIEW = 19_000
"""LiDAR points a KITTI camera sees of one 64-beam scan (~19k of its ~120k, on 466k
pixels), for the size estimate; at most one point every two pixels of a small image."""


def record_bytes(options: ShardOptions, depth_size: tuple[int, int], image_bytes: list[int],
                 mask_bytes: int) -> int:
    """A deterministic size estimate of a record of source images of ``image_bytes`` each
    (native builds store those files, and the mask PNG of ``mask_bytes``, as they are;
    resized builds use only their number)."""
    if options.resize is None:
        size = sum(image_bytes) + mask_bytes
    else:
        w, h = options.resize
        per_image = {"raw": 3 * w * h, "png": 2 * w * h, "jpeg": w * h // 3}
        size = len(image_bytes) * per_image[options.image_codec] + w * h // 8
    width, height = depth_size  # 8 bytes a LiDAR point (PLAIN); the same without scans
    return size + 8 * min(width * height // 2, POINTS_IN_VIEW)


def estimated_bytes(job: SampleJob, options: ShardOptions) -> int:
    """A deterministic size estimate of a record, for ``--shard-mb`` packing."""
    native = options.resize is None
    images = [os.path.getsize(s.path) if native else 0 for s in job.images if s is not None]
    return record_bytes(options, job.depth_size, images,
                        os.path.getsize(job.mask.path) if native else 0)


def fraction_mode(split_files: list[SplitFile]) -> bool:
    """Train/val come from the val fraction when no split file names a non-test split."""
    return not any(not is_test_split(sf.name) for sf in split_files)


def select_samples(split_files: list[SplitFile], contexts: dict[str, DriveFiles],
                   options: ShardOptions, plan: BuildPlan) -> dict[str, list[Sample]]:
    """split -> its samples: the split files', plus train/val by the val fraction."""
    selected = {sf.name: list(sf.samples) for sf in split_files}
    if fraction_mode(split_files):
        test_drives = frozenset(s.drive for sf in split_files for s in sf.samples)
        selected.update(fraction_splits(_candidates(contexts, options.mode),
                                        options.val_fraction, test_drives))
    plan.leaked = check_leakage(selected, options.allow_test_leakage)
    return selected


def wanted_drives(dataset: Dataset, split_files: list[SplitFile]) -> list[Drive]:
    """The drives of ``dataset`` a build reads: those the split files name, or all of
    them when train/val come from the val fraction."""
    named = {s.drive for sf in split_files for s in sf.samples}
    return [d for d in dataset.drives() if fraction_mode(split_files) or d.name in named]


def plan_build(raw_root: Path, workdir: Path, options: ShardOptions,
               folder: Path | None = None, dataset: Dataset | None = None) -> BuildPlan:
    """Decide every shard and its samples (raises or records what is missing); shards go
    to ``folder`` (default ``<workdir>/shards``); ``dataset``: where the drives come from
    (default: the KITTI raw tree at ``raw_root``, which sources are named relative to)."""
    options.validate()
    plan = BuildPlan(split_files=read_split_args(options.splits))
    dataset = dataset or KittiRaw(raw_root)
    wanted = wanted_drives(dataset, plan.split_files)
    reuse = depth_reusable(workdir, options)
    if reuse:
        plan.depth_source += (f", or read from {workdir / 'depth'} (geoprep depth, same "
                              "options) where the scan is absent")
    contexts = {d.name: _drive_context(d, dataset, options.on_error,
                                       reusable_depth_maps(workdir, d.name, reuse)) for d in wanted}
    plan.warnings += [c.motion.warning for c in contexts.values() if c.motion.warning]
    planner = _Planner(raw_root, workdir, options, contexts, plan)
    selected = select_samples(plan.split_files, contexts, options, plan)
    folder = folder or shards_dir(workdir)
    encoding = Encoding(resize=options.resize, codec=options.image_codec)
    shard_bytes = int((options.shard_mb or DEFAULT_SHARD_MB) * 2 ** 20)
    digest = hashlib.sha256(json.dumps([options.fingerprint(), str(raw_root)]).encode())
    for split in sorted(selected):
        origin = {sf.name: sf for sf in plan.split_files}.get(split)
        jobs = [job for sample in interleave(selected[split])
                if (job := planner.job(split, sample, origin)) is not None]
        if not jobs:
            plan.warnings.append(f"split {split!r} has no buildable sample; no shard written")
            continue
        plan.drives[split] = sorted({j.drive for j in jobs})
        sizes = np.array([estimated_bytes(j, options) for j in jobs], dtype=np.int64)
        ranges = pack_shards(sizes, options.samples_per_shard,
                             None if options.samples_per_shard else shard_bytes)
        for i, r in enumerate(ranges):
            shard = tuple(jobs[r.start:r.stop])
            name = f"{split}-{i:05d}"
            key = digest.copy()
            key.update(json.dumps([name, [(j.drive, j.frame, j.side) for j in shard]]).encode())
            plan.shards.append(ShardJob(
                folder=str(folder), split=split, name=name, samples=shard,
                formats=options.formats, encoding=encoding, mode=options.mode,
                batch_rows=options.batch_rows,
                fingerprint=key.hexdigest(), hash=options.hash))
    plan.gravity_method = planner.gravity_method
    if not plan.shards:
        why = (f"{len(plan.skipped)} sample(s) skipped, e.g. {plan.skipped[0].reason}"
               if plan.skipped else "no drive has images and scans for the chosen splits")
        raise GeoprepError(f"nothing to build: no sample is buildable ({why}); an empty "
                           "dataset is not written", raw_root)
    return plan


def execute(jobs: list[ShardJob], options: ShardOptions, progress: bool) -> list[TaskResult]:
    """Write every shard not finished before (inline, process pool or Dask); stop at the
    first ``fail`` error. The results, reused ones included, in plan order.

    Inline and in the pool's workers, freed memory is kept for reuse
    (:func:`~geoprep.shards.allocator.reuse_freed_memory`); Dask workers are left as the
    cluster configured them.
    """
    if not jobs:
        return []
    records = shard_records(Path(jobs[0].folder))
    done = {j.name: r for j in jobs if (r := records.load(shard_as_task(j))) is not None}
    backend = Backend(options.workers, options.scheduler)
    groups = group_shards([j for j in jobs if j.name not in done], backend.processes)
    tasks = [Task(key=g.key, units=sum(len(j.samples) for j in g.jobs), payload=g)
             for g in groups]
    results = run_tasks(group_task, tasks, options.on_error, backend, progress=progress,
                        desc="build-shards", unit="sample", initializer=reuse_freed_memory)
    for group, result in zip(groups, results):
        done.update((r.key, r) for r in shard_results(group, result.value))
    return [done[j.name] for j in jobs]


@dataclass(frozen=True)
class BuildSummary:
    """Outcome of a build."""

    folder: Path
    manifest: Path
    splits: dict[str, dict]
    written: int
    reused: int
    samples: int
    bytes: int
    seconds: float
    skipped: list[dict]
    warnings: list[str]


def _segmentation(workdir: Path) -> tuple[str | None, str | None]:
    """Model sha256 and category map recorded by ``geoprep segment``, else by oracle
    masks from synthetic truth (None if neither)."""
    record = (read_options_record(masks_options_path(workdir))
              or read_options_record(oracle_masks_path(workdir)) or {})
    return record.get("model_sha256"), record.get("category_map")


def manifest_document(plan: BuildPlan, results: list[TaskResult], options: ShardOptions,
                      raw_root: Path, workdir: Path, command: str) -> dict:
    """The manifest (``schemas/manifest.json``): shards, totals, skips, provenance."""
    splits: dict[str, dict] = {}
    for r in (r.value for r in results):
        entry = splits.setdefault(r["split"], {"samples": 0, "bytes": 0, "shards": [],
                                               "drives": plan.drives.get(r["split"], [])})
        entry["samples"] += r["samples"]
        entry["bytes"] += sum(f["bytes"] for f in r["files"])
        entry["shards"] += list(r["files"])
    skipped = sorted((s.to_json() for s in plan.skipped + [s for r in results for s in r.skipped]),
                     key=lambda s: (s.get("split") or "", s.get("sample") or "", s["path"]))
    model, categories = _segmentation(workdir)
    return {
        "manifest_version": MANIFEST_VERSION, "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION, "formats": list(options.formats),
        "image_codec": options.image_codec, "mode": options.mode,
        "image_size": list(options.resize) if options.resize else None,
        "splits": splits,
        "totals": {"samples": sum(s["samples"] for s in splits.values()),
                   "bytes": sum(s["bytes"] for s in splits.values()),
                   "shards": sum(len(s["shards"]) for s in splits.values()),
                   "skipped": len(skipped)},
        "skipped": skipped,
        "leakage": {"allowed": options.allow_test_leakage, "leaked": plan.leaked},
        "provenance": {
            "geoprep_version": __version__, "command": command, "raw_root": str(raw_root),
            "workdir": str(workdir),
            "split_files": [{"split": sf.name, "path": str(sf.path.resolve()),
                             "sha256": file_digest(sf.path, "sha256")}
                            for sf in plan.split_files],
            "val_fraction": options.val_fraction if fraction_mode(plan.split_files) else None,
            "segmentation_model_sha256": model, "category_map": categories,
            "gravity_method": plan.gravity_method, "depth": plan.depth_source,
            "options": options.fingerprint()},
    }


def remove_stale(folder: Path, shards: list[ShardJob]) -> list[Path]:
    """Delete shard files and ``.done`` records of an earlier build that this plan does
    not produce (other shard counts, splits or formats), and temporary files of a killed
    build, so the folder holds one build."""
    keep = {j.file(fmt) for j in shards for fmt in j.formats} | {j.done_path for j in shards}
    stale = [p for p in sorted(folder.glob("*/*")) if p.is_file() and p not in keep
             and STALE_RE.fullmatch(p.name)]
    for path in stale:
        path.unlink()
    return stale


def run_build_shards(raw_root: Path, workdir: Path, options: ShardOptions = ShardOptions(),
                     progress: bool = True, command: str | None = None,
                     dataset: Dataset | None = None) -> BuildSummary:
    """Plan, write every shard (resuming finished ones), then the manifest (``dataset``:
    as :func:`plan_build`).

    The build runs in a staging folder (:mod:`geoprep.io.staging`) seeded with the
    published shards; only a complete build, manifest included, replaces
    ``<workdir>/shards`` (one atomic swap). A failed one leaves the published dataset
    as it was, and its re-run resumes in the staging folder.

    Raises:
        GeoprepError: missing stage outputs (names the command to run), leakage, bad
            options, or (``fail``) a bad sample; shards finished before stay.
    """
    started = time.perf_counter()
    folder = shards_dir(workdir)
    stage = staging_path(folder)
    plan = plan_build(raw_root, workdir, options, stage, dataset)
    for warning in plan.warnings:
        logger.warning(warning)
    open_staging(folder, keep=lambda path: path.name != MANIFEST)
    remove_temp_files(stage)  # of a killed run
    remove_stale(stage, plan.shards)
    results = execute(plan.shards, options, progress)
    command = shlex.join(sys.argv) if command is None else command
    doc = manifest_document(plan, results, options, raw_root, workdir, command)
    write_manifest(stage, doc)
    publish(folder, stage)
    manifest = folder / MANIFEST
    return BuildSummary(
        folder=folder, manifest=manifest, splits={k: {"samples": v["samples"],
                                                      "shards": len(v["shards"]),
                                                      "bytes": v["bytes"]}
                                                  for k, v in doc["splits"].items()},
        written=sum(not r.reused for r in results), reused=sum(r.reused for r in results),
        samples=doc["totals"]["samples"], bytes=doc["totals"]["bytes"],
        seconds=time.perf_counter() - started, skipped=doc["skipped"], warnings=plan.warnings)


def format_summary(summary: BuildSummary) -> str:
    """A one-screen human summary of a build."""
    rate = summary.samples / summary.seconds if summary.seconds else 0.0
    lines = [f"build-shards: {summary.samples} sample(s), {summary.bytes / 2 ** 20:.1f} MiB in "
             f"{summary.written} new + {summary.reused} reused shard file set(s), "
             f"{summary.seconds:.1f} s ({rate:.1f} samples/s) -> {summary.folder}"]
    lines += [f"  {split}: {s['samples']} samples in {s['shards']} file(s), "
              f"{s['bytes'] / 2 ** 20:.1f} MiB" for split, s in summary.splits.items()]
    lines += skipped_lines(summary.skipped, "sample")
    lines.append(f"  manifest {summary.manifest}")
    return "\n".join(lines)
