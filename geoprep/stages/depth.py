"""Stage ``geoprep depth``: Velodyne scans -> sparse depth ground truth in KITTI's layout.

Writes ``<workdir>/depth/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png`` (uint16,
depth * 256, 0 = none; ``velodyne_raw_legacy_eigen`` for ``--legacy-eigen``), a report
``<workdir>/depth/report.json``, optional previews, and with ``--export-eval`` one
pickle-free ``.npz`` of evaluation ground truth for a split file. Frames run in a
process pool; finished frames are skipped on re-run unless ``--force``.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import FIRST_EXCEPTION, Executor, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from geoprep import __version__
from geoprep.errors import GeoprepError, OnError, Skipped
from geoprep.geometry.legacy_eigen import legacy_eigen_depth, legacy_projection
from geoprep.geometry.scan_depth import ScanMotion, scan_depths
from geoprep.stages.summary_lines import tail_lines
from geoprep.io.atomic import atomic_write_bytes, atomic_write_text
from geoprep.io.depth_png import encode_depth_png, read_depth_png
from geoprep.io.eval_npz import check_eval_format, write_eval_npz
from geoprep.io.preview import read_color_image, write_png
from geoprep.geometry.camera import CameraCalib
from geoprep.kitti.calib import Calibration, load_calibration
from geoprep.kitti.discovery import DriveRef, find_drives
from geoprep.kitti.scan_motion import DriveMotion, drive_motion
from geoprep.kitti.splits import Sample
from geoprep.kitti.velodyne import load_velodyne
from geoprep.workdir import (
    DEPTH_DIR,
    check_options_record,
    depth_fingerprint,
    depth_options_path,
    depth_png_path,
    preview_dir,
    report_path,
)

@dataclass(frozen=True)
class DepthOptions:
    """Options of the depth stage (see ``geoprep depth --help``)."""

    cameras: tuple[int, ...] = (2,)
    deskew: bool = True
    legacy_eigen: bool = False
    min_depth: float = 0.1
    preview: int = 0
    workers: int = 0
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


@dataclass(frozen=True)
class FrameResult:
    """Valid pixels per camera of a written frame, or the error that stopped it."""

    drive: str
    frame: int
    valid: tuple[int, ...] = ()
    error: Skipped | None = None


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


def run_frame(job: FrameJob) -> FrameResult:
    """Project one scan for each camera and write the PNGs atomically (worker entry)."""
    try:
        depths = frame_depths(job)
    except GeoprepError as error:
        return FrameResult(job.drive, job.frame, error=Skipped.from_error(error))
    for depth, output in zip(depths, job.outputs):
        atomic_write_bytes(output, encode_depth_png(depth))
    return FrameResult(job.drive, job.frame, valid=tuple(int(np.count_nonzero(d))
                                                        for d in depths))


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
    """The frames to project, grouped for the pool, and what was set aside."""

    jobs: list[FrameJob] = field(default_factory=list)
    existing: int = 0
    warnings: list[str] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    missing_samples: int = 0
    drives: dict[str, dict] = field(default_factory=dict)


def _wanted(drive: DriveRef, frames: set[int] | None, samples: list[Sample] | None,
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


def plan_depth(raw_root: Path, workdir: Path, options: DepthOptions,
               frames: set[int] | None = None, samples: list[Sample] | None = None) -> Plan:
    """Decide the work: every (drive, frame) with a scan, filtered, minus finished ones."""
    plan = Plan()
    drives = find_drives(raw_root)
    calibs: dict[Path, Calibration] = {}
    present = {(d.name, f) for d in drives for f in d.frames("velodyne_points").tolist()}
    if samples is not None:
        plan.missing_samples = sum((s.drive, s.frame) not in present for s in samples)
    for drive in drives:
        wanted = _wanted(drive, frames, samples, options.cameras)
        if not wanted:
            continue
        if drive.date_dir not in calibs:
            calibs[drive.date_dir] = load_calibration(drive.date_dir)
        calib = calibs[drive.date_dir]
        motion = drive_motion(drive, options.compensate, options.on_error)
        if motion.warning:
            plan.warnings.append(motion.warning)
        info = {"frames": len(wanted), "deskew": motion.oxts is not None, "existing": 0}
        for frame in sorted(motion.lost_frames & wanted.keys()):
            plan.skipped.append(Skipped(path=str(drive.sensor_file("oxts", frame)), line=None,
                                        reason="OXTS packet unusable, so the scan cannot be "
                                               "motion-compensated; frame not written"))
            del wanted[frame]
        uncompensated = 0
        for frame, cams in wanted.items():
            outputs = tuple(str(depth_png_path(workdir, drive.name, c, frame,
                                               options.legacy_eigen)) for c in cams)
            if not options.force and all(os.path.exists(o) for o in outputs):
                plan.existing += 1
                info["existing"] += 1
                continue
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


def _execute(jobs: list[FrameJob], workers: int, on_error: OnError, progress: bool
             ) -> tuple[list[FrameResult], list[Skipped]]:
    """Run the jobs (inline for one worker, else a process pool), applying the policy."""
    results: list[FrameResult] = []
    skipped: list[Skipped] = []
    bar = tqdm(total=len(jobs), disable=not progress, desc="depth", unit="frame")

    def collect(result: FrameResult) -> None:
        bar.update()
        if result.error is None:
            results.append(result)
            return
        if on_error == "fail":
            e = result.error
            raise GeoprepError(e.reason, e.path, e.line)
        skipped.append(result.error)

    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                collect(run_frame(job))
        else:
            with ProcessPoolExecutor(workers) as pool:
                _collect_pool(pool, jobs, collect)
    finally:
        bar.close()
    return results, skipped


def _collect_pool(pool: Executor, jobs: list[FrameJob], collect) -> None:
    futures = [pool.submit(run_frame, job) for job in jobs]
    try:
        for future in futures:
            collect(future.result())
    except BaseException:
        for future in futures:
            future.cancel()
        wait(futures, return_when=FIRST_EXCEPTION)
        raise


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
              progress: bool = True) -> DepthSummary:
    """Project every selected scan and write KITTI depth PNGs, a report and previews.

    Raises:
        GeoprepError: bad input (names the file) under ``fail``; PNGs written before the
            error stay (each is atomic) and a re-run resumes after them.
    """
    started = time.perf_counter()
    check_options_record(depth_options_path(workdir, options.legacy_eigen),
                         options.fingerprint(), options.force, "depth maps")
    plan = plan_depth(raw_root, workdir, options, frames, samples)
    workers = options.workers or os.cpu_count() or 1
    results, failed = _execute(plan.jobs, workers, options.on_error, progress)
    skipped = plan.skipped + failed
    valid = _valid_stats(results, options.cameras)
    previews = _previews(raw_root, workdir, options, plan, progress)
    report = report_path(workdir, DEPTH_DIR)
    summary = DepthSummary(
        root=workdir / DEPTH_DIR, written=len(results), existing=plan.existing,
        seconds=time.perf_counter() - started, valid_pixels=valid,
        skipped=[asdict(s) for s in skipped], warnings=plan.warnings,
        missing_samples=plan.missing_samples, previews=previews, report=report)
    atomic_write_text(report, json.dumps({
        "geoprep_version": __version__, "raw_root": str(raw_root),
        "options": options.fingerprint(), "cameras": list(options.cameras),
        "drives": plan.drives, "written": summary.written, "existing": summary.existing,
        "valid_pixels": valid, "skipped": summary.skipped, "warnings": plan.warnings,
        "missing_split_samples": plan.missing_samples}, indent=2) + "\n")
    return summary


def _valid_stats(results: list[FrameResult], cameras: tuple[int, ...]) -> dict[str, dict]:
    """Valid-pixel count statistics per camera over the frames written now."""
    stats = {}
    for i, camera in enumerate(cameras):
        counts = np.array([r.valid[i] for r in results if len(r.valid) > i])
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


def _previews(raw_root: Path, workdir: Path, options: DepthOptions, plan: Plan,
              progress: bool) -> list[str]:
    """Overlay ``options.preview`` evenly spread frames per drive and camera."""
    if options.preview <= 0:
        return []
    written = []
    for drive in find_drives(raw_root):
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
    skipped: list[Skipped] = []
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
                raise GeoprepError("OXTS packet unusable, so the scan cannot be "
                                   "motion-compensated", drive.sensor_file("oxts", sample.frame))
            calib = calibs[drive.date_dir]
            job = FrameJob(drive=drive.name, frame=sample.frame,
                           scan=str(drive.sensor_file("velodyne_points", sample.frame)),
                           cameras=(calib.camera(sample.camera),), outputs=(),
                           motion=motions[drive.name].motion(sample.frame, calib),
                           min_depth=options.min_depth,
                           legacy=legacy_matrices(options, calib, (sample.camera,)))
            (depth,) = frame_depths(job)
        except GeoprepError as error:
            if options.on_error == "fail":
                raise
            skipped.append(Skipped.from_error(error))
            continue
        maps.append(depth)
        kept.append(sample.line())
    if not kept:
        raise GeoprepError("no sample of the split could be exported; nothing written", out)
    write_eval_npz(out, kept, maps, fmt)
    return len(kept), skipped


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
    lines += [f"  warning: {w}" for w in summary.warnings]
    lines += tail_lines(summary.previews, summary.skipped, "frame", summary.report)
    return "\n".join(lines)
