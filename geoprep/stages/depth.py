"""Stage ``geoprep depth``: Velodyne scans -> sparse depth ground truth in KITTI's layout.

Writes ``<workdir>/depth/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png`` (uint16,
depth * 256, 0 = none; ``velodyne_raw_legacy_eigen`` for ``--legacy-eigen``), a report
``<workdir>/depth/report.json``, optional previews, and with ``--export-eval`` one
pickle-free ``.npz`` of evaluation ground truth for a split file. Frames run in a
stage runner's tasks (chunks of frames of one drive: inline, process pool or Dask);
finished chunks and frames are skipped on re-run unless ``--force``, and the report
covers every frame of the plan, those of earlier, interrupted runs included.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from geoprep import __version__
from geoprep.datasets import Dataset, Drive
from geoprep.errors import GeoprepError, OnError, Policy, Skipped
from geoprep.geometry.legacy_eigen import legacy_eigen_depth, legacy_projection
from geoprep.geometry.scan_depth import ScanMotion, scan_depths
from geoprep.stages.summary_lines import tail_lines
from geoprep.io.atomic import atomic_write_bytes, atomic_write_text
from geoprep.io.depth_png import encode_depth_png, read_depth_png
from geoprep.io.eval_npz import check_eval_format, write_eval_npz
from geoprep.runner import Backend, Task, TaskRecords, TaskResult, remove_temp_files, run_tasks
from geoprep.io.preview import read_color_image, write_png
from geoprep.geometry.camera import CameraCalib
from geoprep.kitti.calib import Calibration, load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.images import check_calibrated_size
from geoprep.kitti.raw import KittiRaw
from geoprep.kitti.scan_motion import DriveMotion, drive_motion
from geoprep.kitti.splits import Sample
from geoprep.kitti.velodyne import load_velodyne
from geoprep.log import logger
from geoprep.workdir import (
    DEPTH_DIR,
    check_options_record,
    depth_fingerprint,
    depth_folder,
    depth_options_path,
    depth_png_path,
    preview_dir,
    report_path,
)

CHUNK_FRAMES = 16
"""Frames of one drive per runner task (frame numbers in blocks of this many)."""


@dataclass(frozen=True)
class DepthOptions:
    """Options of the depth stage (see ``geoprep depth --help``)."""

    cameras: tuple[int, ...] = (2,)
    deskew: bool = True
    legacy_eigen: bool = False
    min_depth: float = 0.1
    preview: int = 0
    workers: int = 0
    scheduler: str | None = None
    chunk: int = CHUNK_FRAMES
    force: bool = False
    on_error: OnError = "fail"

    @property
    def compensate(self) -> bool:
        """Motion compensation requested (``--legacy-eigen`` implies none)."""
        return self.deskew and not self.legacy_eigen

    def fingerprint(self) -> dict:
        """What determines the bytes of a depth PNG (checked when resuming)."""
        return depth_fingerprint(self.legacy_eigen, self.deskew, self.min_depth)


@dataclass(frozen=True)
class FrameJob:
    """Everything one worker needs for one frame (no open files, picklable)."""

    drive: str
    frame: int
    scan: str
    cameras: tuple[CameraCalib, ...]
    outputs: tuple[str, ...]
    motion: ScanMotion | None
    min_depth: float
    legacy: tuple[np.ndarray, ...] | None = None
    """Per camera, monodepth2's (3, 4) Velodyne -> image matrix (``--legacy-eigen``)."""


def frame_depths(job: FrameJob) -> list[np.ndarray]:
    """Depth maps of every camera of ``job`` (raises GeoprepError on a bad scan)."""
    points = load_velodyne(job.scan)
    if job.legacy is not None:
        return [legacy_eigen_depth(points, P, c.S_rect) for c, P in zip(job.cameras, job.legacy)]
    return scan_depths(points, job.cameras, job.motion, job.min_depth)


def legacy_matrices(options: DepthOptions, calib: Calibration, cameras: tuple[int, ...]
                    ) -> tuple[np.ndarray, ...] | None:
    """monodepth2's projection of each of ``cameras`` under ``--legacy-eigen``, else None."""
    if not options.legacy_eigen:
        return None
    return tuple(legacy_projection(calib.camera(c).P_rect, calib.R_rect_00, calib.T_cam0unrect_velo)
                 for c in cameras)


@dataclass(frozen=True)
class DepthChunk:
    """A runner task's payload: frames of one drive; ``force``: rewrite finished ones."""

    frames: tuple[FrameJob, ...]
    force: bool = False


def depth_task(chunk: DepthChunk, policy: Policy) -> dict:
    """Project each frame's scan for its cameras and write the PNGs atomically (a frame
    whose PNGs exist is read instead, unless ``force``); bad scans go to ``policy``.

    Returns:
        ``{"written": n, "existing": m, "valid": [[frame, camera, valid pixels], ...]}``.
    """
    valid, written, existing = [], 0, 0
    for job in chunk.frames:
        cameras = [c.index for c in job.cameras]
        if not chunk.force and all(os.path.exists(o) for o in job.outputs):
            counts = [int(np.count_nonzero(read_depth_png(o))) for o in job.outputs]
            existing += 1
        else:
            try:
                depths = frame_depths(job)
            except GeoprepError as error:
                policy.reject(error)
                continue
            for depth, output in zip(depths, job.outputs):
                atomic_write_bytes(output, encode_depth_png(depth))
            counts = [int(np.count_nonzero(d)) for d in depths]
            written += 1
        valid += [[job.frame, c, n] for c, n in zip(cameras, counts)]
    return {"written": written, "existing": existing, "valid": valid}


def parse_frames(spec: str) -> set[int]:
    """``"0-99,120"`` -> {0, ..., 99, 120}; raises ValueError with the bad part."""
    frames: set[int] = set()
    for part in spec.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"bad frame range {part.strip()!r}: use e.g. 0-99,120")
        frames.update(range(int(lo), int(hi if sep else lo) + 1))
    return frames


@dataclass
class Plan:
    """The frames to project, and what was set aside."""

    jobs: list[FrameJob] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    missing_samples: int = 0
    drives: dict[str, dict] = field(default_factory=dict)


def _wanted(drive: Drive, frames: set[int] | None, samples: list[Sample] | None,
            cameras: tuple[int, ...]) -> dict[int, tuple[int, ...]]:
    """frame -> cameras to project for ``drive``."""
    scans = set(drive.frames("velodyne_points").tolist())
    if samples is not None:
        wanted: dict[int, set[int]] = {}
        for s in samples:
            if s.drive == drive.name and s.camera in cameras:
                wanted.setdefault(s.frame, set()).add(s.camera)
        return {f: tuple(sorted(c)) for f, c in sorted(wanted.items()) if f in scans}
    chosen = scans if frames is None else scans & frames
    return {f: cameras for f in sorted(chosen)}


def plan_depth(dataset: Dataset, workdir: Path, options: DepthOptions,
               frames: set[int] | None = None, samples: list[Sample] | None = None) -> Plan:
    """Decide the work: every (drive, frame) with a scan, filtered."""
    plan = Plan()
    drives = dataset.drives()
    present = {(d.name, f) for d in drives for f in d.frames("velodyne_points").tolist()}
    if samples is not None:
        plan.missing_samples = sum((s.drive, s.frame) not in present for s in samples)
    for drive in drives:
        wanted = _wanted(drive, frames, samples, options.cameras)
        if not wanted:
            continue
        calib = dataset.calibration(drive)
        for camera in options.cameras:
            check_calibrated_size(drive, calib, camera)
        motion = dataset.motion(drive, options.compensate, options.on_error)
        if motion.warning:
            plan.warnings.append(motion.warning)
        info = {"frames": len(wanted), "deskew": motion.oxts is not None}
        for frame in sorted(motion.lost_frames.keys() & wanted.keys()):
            why = motion.lost_frames[frame]
            plan.skipped.append(Skipped(why.path, why.line, f"{why.reason}: the OXTS packet is "
                                        "unusable, so the scan cannot be motion-compensated; "
                                        "frame not written"))
            del wanted[frame]
        uncompensated = 0
        for frame, cams in wanted.items():
            outputs = tuple(str(depth_png_path(workdir, drive.name, c, frame,
                                               options.legacy_eigen)) for c in cams)
            job_motion = motion.motion(frame, calib)
            uncompensated += motion.oxts is not None and job_motion is None
            plan.jobs.append(FrameJob(
                drive=drive.name, frame=frame,
                scan=str(drive.sensor_file("velodyne_points", frame)),
                cameras=tuple(calib.camera(c) for c in cams), outputs=outputs,
                motion=job_motion, min_depth=options.min_depth,
                legacy=legacy_matrices(options, calib, cams)))
        if uncompensated:
            plan.warnings.append(f"{drive.name}: {uncompensated} frame(s) have no OXTS packet "
                                 "and are written without motion compensation")
        plan.drives[drive.name] = info
    return plan


def depth_tasks(plan: Plan, options: DepthOptions) -> list[Task]:
    """The plan's frames as runner tasks: blocks of ``options.chunk`` frame numbers of one
    drive; fingerprinted by the options and the block's frames and cameras."""
    blocks: dict[tuple[str, int], list[FrameJob]] = {}
    for job in plan.jobs:
        blocks.setdefault((job.drive, job.frame // max(1, options.chunk)), []).append(job)
    tasks = []
    for (drive, block), jobs in blocks.items():
        content = [options.fingerprint(), [(j.frame, [c.index for c in j.cameras], j.outputs)
                                           for j in jobs]]
        tasks.append(Task(key=f"{drive}-{block:06d}", units=len(jobs),
                          payload=DepthChunk(tuple(jobs), options.force),
                          fingerprint=hashlib.sha256(json.dumps(content).encode()).hexdigest()))
    return tasks


def _outputs_exist(task: Task, record: dict) -> bool:
    return all(os.path.exists(o) for job in task.payload.frames for o in job.outputs)


@dataclass(frozen=True)
class DepthSummary:
    """Outcome of a depth run."""

    root: Path
    written: int
    existing: int
    seconds: float
    valid_pixels: dict[str, dict]
    skipped: list[dict]
    warnings: list[str]
    missing_samples: int
    previews: list[str]
    report: Path


def run_depth(raw_root: Path, workdir: Path, options: DepthOptions = DepthOptions(),
              frames: set[int] | None = None, samples: list[Sample] | None = None,
              progress: bool = True, dataset: Dataset | None = None) -> DepthSummary:
    """Project every selected scan and write KITTI depth PNGs, a report and previews.

    ``dataset``: where the drives come from (default: the KITTI raw tree at ``raw_root``).

    Raises:
        GeoprepError: bad input (names the file) under ``fail``; PNGs written before the
            error stay (each is atomic) and a re-run resumes after them.
    """
    started = time.perf_counter()
    remove_temp_files(workdir / DEPTH_DIR)  # of a killed run
    check_options_record(depth_options_path(workdir, options.legacy_eigen),
                         options.fingerprint(), options.force, "depth maps")
    dataset = dataset or KittiRaw(raw_root)
    plan = plan_depth(dataset, workdir, options, frames, samples)
    for warning in plan.warnings:
        logger.warning(warning)
    records = TaskRecords(workdir / DEPTH_DIR / ".tasks" / depth_folder(options.legacy_eigen),
                          valid=_outputs_exist, reuse_skips=False)
    results = run_tasks(depth_task, depth_tasks(plan, options), options.on_error,
                        Backend(options.workers, options.scheduler), records=records,
                        resume=not options.force, progress=progress, desc="depth",
                        unit="frame")
    skipped = plan.skipped + [s for r in results for s in r.skipped]
    written = sum(r.value.get("written", 0) for r in results if not r.reused)
    existing = sum(r.value.get("existing", 0) + r.value.get("written", 0) * r.reused
                   for r in results)
    valid = _valid_stats(results, options.cameras)
    previews = _previews(dataset, workdir, options, plan, progress)
    report = report_path(workdir, DEPTH_DIR)
    summary = DepthSummary(
        root=workdir / DEPTH_DIR, written=written, existing=existing,
        seconds=time.perf_counter() - started, valid_pixels=valid,
        skipped=[s.to_json() for s in skipped], warnings=plan.warnings,
        missing_samples=plan.missing_samples, previews=previews, report=report)
    atomic_write_text(report, json.dumps({
        "geoprep_version": __version__, "raw_root": str(raw_root),
        "options": options.fingerprint(), "cameras": list(options.cameras),
        "drives": plan.drives, "written": summary.written, "existing": summary.existing,
        "valid_pixels": valid, "skipped": summary.skipped, "warnings": plan.warnings,
        "missing_split_samples": plan.missing_samples}, indent=2) + "\n")
    return summary


def _valid_stats(results: list[TaskResult], cameras: tuple[int, ...]) -> dict[str, dict]:
    """Valid-pixel count statistics per camera over every frame of the plan (those of
    earlier runs included: the report merges across resumed runs)."""
    rows = np.array([row for r in results for row in r.value.get("valid", [])],
                    dtype=np.int64).reshape(-1, 3)
    stats = {}
    for camera in cameras:
        counts = rows[rows[:, 1] == camera, 2]
        if counts.size:
            stats[f"image_0{camera}"] = {"frames": int(counts.size),
                                         "median": float(np.median(counts)),
                                         "min": int(counts.min()), "max": int(counts.max())}
    return stats


def overlay_depth(image: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Colour-mapped sparse depth drawn over a dimmed (H, W, 3) BGR image.

    Colour follows inverse depth (near = red, far = blue, turbo map); each measured
    pixel is dilated to 3x3 so that the sparse points are visible.
    """
    valid = depth > 0
    inverse = np.where(valid, np.clip(3.0 / np.maximum(depth, 1e-3), 0, 1), 0)
    colours = cv2.applyColorMap((inverse * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    kernel = np.ones((3, 3), np.uint8)
    grown = cv2.dilate(valid.astype(np.uint8), kernel).astype(bool)
    spread = cv2.dilate(np.where(valid[..., None], colours, 0).astype(np.uint8), kernel)
    out = (image * 0.5).astype(np.uint8)
    out[grown] = spread[grown]
    return out


def _previews(dataset: Dataset, workdir: Path, options: DepthOptions, plan: Plan,
              progress: bool) -> list[str]:
    """Overlay ``options.preview`` evenly spread frames per drive and camera."""
    if options.preview <= 0:
        return []
    written = []
    for drive in dataset.drives():
        if drive.name not in plan.drives:
            continue
        for camera in options.cameras:
            frames = [f for f in drive.frames(f"image_0{camera}").tolist() if depth_png_path(
                workdir, drive.name, camera, f, options.legacy_eigen).exists()]
            picks = sorted({frames[int(i)] for i in np.linspace(
                0, len(frames) - 1, min(options.preview, len(frames))).round()}) if frames else []
            for frame in tqdm(picks, disable=not progress, desc=f"preview {drive.name}",
                              unit="frame"):
                depth = read_depth_png(depth_png_path(workdir, drive.name, camera, frame,
                                                      options.legacy_eigen))
                image = read_color_image(drive.sensor_file(f"image_0{camera}", frame))
                path = (preview_dir(workdir, "depth") / drive.name / f"image_0{camera}"
                        / f"{frame:010d}.png")
                write_png(path, overlay_depth(image, depth))
                written.append(str(path))
    return written


def export_eval(split: list[Sample], out: Path, raw_root: Path, options: DepthOptions,
                fmt: str = "geoprep", progress: bool = True) -> tuple[int, list[Skipped]]:
    """Evaluation ground truth of a split as one compressed ``.npz``.

    ``fmt`` ``geoprep`` (pickle-free): keys ``samples`` (the split lines, unicode) and
    ``depth_00000`` ... one float32 (H, W) map per sample at its native size (never
    resized). ``monodepth2``: what its ``export_gt_depth.py`` writes, key ``data``, an
    (N,) object array of those maps in split order (pickled; every sample must export,
    so ``skip`` is refused). Depth is computed from the raw scans with the projection
    core (``--legacy-eigen``: :mod:`geoprep.geometry.legacy_eigen`).

    Returns:
        The number of samples written and those skipped (under ``skip``).

    Raises:
        GeoprepError: a sample's drive, scan or calibration is missing or bad (``fail``).
    """
    check_eval_format(fmt)
    if fmt == "monodepth2" and options.on_error != "fail":
        raise GeoprepError("--eval-format monodepth2 has no sample names, so a skipped split "
                           "line would misalign every later map; use --on-error fail", out)
    drives = {(d.date, d.name): d for d in find_drives(raw_root)}
    calibs: dict[Path, Calibration] = {}
    motions: dict[str, DriveMotion] = {}
    maps: list[np.ndarray] = []
    kept: list[str] = []
    policy = Policy(options.on_error)
    for sample in tqdm(split, disable=not progress, desc="export-eval", unit="sample"):
        try:
            drive = drives.get((sample.date, sample.drive))
            if drive is None:
                raise GeoprepError(f"split sample {sample.line()!r}: drive not found under the "
                                   "raw root", raw_root / sample.date / sample.drive)
            if drive.date_dir not in calibs:
                calibs[drive.date_dir] = load_calibration(drive.date_dir)
            if drive.name not in motions:
                motions[drive.name] = drive_motion(drive, options.compensate, options.on_error)
            if sample.frame in motions[drive.name].lost_frames:
                why = motions[drive.name].lost_frames[sample.frame]
                raise GeoprepError(f"{why.reason}: the OXTS packet is unusable, so the scan "
                                   "cannot be motion-compensated", why.path, why.line)
            calib = calibs[drive.date_dir]
            job = FrameJob(drive=drive.name, frame=sample.frame,
                           scan=str(drive.sensor_file("velodyne_points", sample.frame)),
                           cameras=(calib.camera(sample.camera),), outputs=(),
                           motion=motions[drive.name].motion(sample.frame, calib),
                           min_depth=options.min_depth,
                           legacy=legacy_matrices(options, calib, (sample.camera,)))
            (depth,) = frame_depths(job)
        except GeoprepError as error:
            policy.reject(error)
            continue
        maps.append(depth)
        kept.append(sample.line())
    if not kept:
        raise GeoprepError("no sample of the split could be exported; nothing written", out)
    write_eval_npz(out, kept, maps, fmt)
    return len(kept), policy.skipped


def format_summary(summary: DepthSummary) -> str:
    """A one-screen human summary of a depth run."""
    lines = [f"depth: wrote {summary.written} frame(s), {summary.existing} already done, in "
             f"{summary.seconds:.1f} s -> {summary.root}"]
    for camera, st in summary.valid_pixels.items():
        lines.append(f"  {camera}: valid pixels per map median {st['median']:.0f} "
                     f"(min {st['min']}, max {st['max']}) over {st['frames']} frames")
    if summary.missing_samples:
        lines.append(f"  {summary.missing_samples} split sample(s) have no scan under the raw "
                     "root")
    lines += tail_lines(summary.previews, summary.skipped, "frame", summary.report)
    return "\n".join(lines)
