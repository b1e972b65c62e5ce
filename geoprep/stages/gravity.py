"""Stage ``geoprep gravity``: per-packet gravity in the rectified camera frame.

For every drive under the raw root: parse the OXTS packets, compute gravity by both
methods (attitude; accelerations), check it against the LiDAR road plane where a scan
exists, write ``<workdir>/gravity.parquet`` (schema ``schemas/gravity.schema.json``)
and ``<workdir>/gravity.report.json``, and optionally horizon previews. The LiDAR check
runs as stage-runner tasks (chunks of scans of one drive: inline, process pool or Dask).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from geoprep import __version__
from geoprep.errors import GeoprepError, OnError, Policy, Skipped
from geoprep.geometry.gravity import (
    gravity_imu_from_accel,
    gravity_imu_from_accel_minimal,
    gravity_imu_from_attitude,
    gravity_to_camera,
)
from geoprep.geometry.horizon import horizon_line, line_in_image
from geoprep.geometry.road import road_plane_cam
from geoprep.geometry.rotations import angle_between_deg
from geoprep.geometry.scan_depth import ScanMotion
from geoprep.stages.summary_lines import skipped_lines
from geoprep.io.atomic import atomic_path, atomic_write_text
from geoprep.io.preview import draw_caption, draw_segment, read_color_image, write_png
from geoprep.datasets import Dataset, Drive
from geoprep.kitti.calib import Calibration
from geoprep.kitti.oxts import OxtsTable
from geoprep.kitti.raw import KittiRaw
from geoprep.kitti.scan_motion import DriveMotion
from geoprep.kitti.velodyne import load_velodyne
from geoprep.runner import Backend, Task, chunked, remove_temp_files, run_tasks
from geoprep.schemas import validate_table
from geoprep.workdir import gravity_path, gravity_report_path, preview_dir, record_raw_root

Method = Literal["attitude", "accel", "accel-minimal"]
METHODS: tuple[str, ...] = ("attitude", "accel", "accel-minimal")


@dataclass(frozen=True)
class GravityOptions:
    """Options of the gravity stage (see ``geoprep gravity --help``)."""

    method: Method = "attitude"
    lidar_stride: int = 1
    preview: int = 0
    on_error: OnError = "fail"
    workers: int = 0
    scheduler: str | None = None


@dataclass(frozen=True)
class DriveGravity:
    """Gravity of one drive's packets, all (F,) or (F, 3) arrays in frame order."""

    frames: np.ndarray
    timestamps_ns: np.ndarray
    attitude: np.ndarray
    accel: np.ndarray
    accel_minimal: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray
    navstat: np.ndarray
    posmode: np.ndarray

    def chosen(self, method: Method) -> np.ndarray:
        """(F, 3) gravity of ``method``."""
        return {"attitude": self.attitude, "accel": self.accel,
                "accel-minimal": self.accel_minimal}[method]


def compute_gravity(oxts: OxtsTable, calib: Calibration) -> DriveGravity:
    """Gravity by every method for every packet (pure: no I/O).

    gamma_cam = R_cam_imu R_imu_world (0, 0, -1); R_cam_imu = R_rect_00 R_cam0_velo R_velo_imu.
    """
    acc_body, acc_level = oxts.columns("ax", "ay", "az"), oxts.columns("af", "al", "au")
    to_cam = lambda g: gravity_to_camera(calib.R_cam_imu, g)  # noqa: E731
    return DriveGravity(
        frames=oxts.frames, timestamps_ns=oxts.timestamps_ns,
        attitude=to_cam(gravity_imu_from_attitude(oxts.column("roll"), oxts.column("pitch"))),
        accel=to_cam(gravity_imu_from_accel(acc_body, acc_level)),
        accel_minimal=to_cam(gravity_imu_from_accel_minimal(acc_body, acc_level)),
        roll=oxts.column("roll"), pitch=oxts.column("pitch"), yaw=oxts.column("yaw"),
        navstat=oxts.column("navstat").astype(np.int8),
        posmode=oxts.column("posmode").astype(np.int8))


CHUNK_SCANS = 32
"""Scans of one drive per LiDAR-check task."""


@dataclass(frozen=True)
class DriveResult:
    """Everything the stage produced for one drive."""

    drive: Drive
    gravity: DriveGravity
    lidar_plane_deg: np.ndarray
    inventory: dict[str, int]
    skipped: tuple[Skipped, ...]


@dataclass(frozen=True)
class GravitySummary:
    """The stage's outcome: the files written and per-drive figures."""

    output: Path
    report: Path
    rows: int
    seconds: float
    method: Method
    drives: list[dict]
    skipped: list[dict]


@dataclass(frozen=True)
class LidarChunk:
    """A LiDAR-check task's payload: scans of one drive, each with the gravity (3,) of its
    frame's packet and the motion compensating it to that packet's time."""

    scans: tuple[str, ...]
    gravity: tuple[tuple[float, float, float], ...]
    motions: tuple[ScanMotion | None, ...]
    T_cam_velo: np.ndarray


def lidar_task(chunk: LidarChunk, policy: Policy) -> dict:
    """Road-plane normal vs gravity angle (deg; NaN: no plane found) of each scan; a bad
    scan goes to ``policy`` (NaN under skip).

    Returns:
        ``{"angles": [deg, ...]}`` in the chunk's order.
    """
    angles = []
    for scan, gravity, motion in zip(chunk.scans, chunk.gravity, chunk.motions):
        try:
            points = load_velodyne(scan)
        except GeoprepError as error:
            policy.reject(error)
            angles.append(float("nan"))
            continue
        plane = road_plane_cam(points, chunk.T_cam_velo, motion=motion)
        angles.append(float("nan") if plane is None else
                      float(angle_between_deg(plane.normal[None], np.array(gravity)[None])[0]))
    return {"angles": angles}


def lidar_tasks(drive: Drive, calib: Calibration, gravity: np.ndarray, oxts: OxtsTable,
                motions: DriveMotion, stride: int) -> list[tuple[Task, np.ndarray]]:
    """Runner tasks of the LiDAR check of one drive, each with the (k,) packet indices it
    covers (every ``stride``-th packet that has a scan; none for ``stride`` <= 0); each
    scan is motion-compensated with its frame's packet before the fit."""
    if stride <= 0:
        return []
    frames = oxts.frames
    with_scan = np.flatnonzero(np.isin(frames, drive.frames("velodyne_points")))[::stride]
    out = []
    for number, part in enumerate(chunked(with_scan.tolist(), CHUNK_SCANS)):
        chunk = LidarChunk(
            scans=tuple(str(drive.sensor_file("velodyne_points", int(frames[i]))) for i in part),
            gravity=tuple(tuple(map(float, gravity[i])) for i in part),
            motions=tuple(motions.motion(int(frames[i]), calib, at_packet_time=True)
                          for i in part),
            T_cam_velo=calib.camera(2).T_cam_velo)
        out.append((Task(key=f"{drive.name}-{number:06d}", units=len(part), payload=chunk),
                    np.array(part, dtype=np.int64)))
    return out


def _previews(drive: Drive, calib: Calibration, gravity: DriveGravity, method: Method,
              lidar: np.ndarray, count: int, out_dir: Path, progress: bool) -> tuple[str, ...]:
    """Draw the gravity horizon on ``count`` evenly spread image_02 frames."""
    have = np.flatnonzero(np.isin(gravity.frames, drive.frames("image_02")))
    if count <= 0 or have.size == 0:
        return ()
    picks = have[np.unique(np.linspace(0, have.size - 1, min(count, have.size)).round().astype(int))]
    camera = calib.camera(2)
    written = []
    for i in tqdm(picks, disable=not progress, desc=f"preview {drive.name}", unit="frame"):
        frame = int(gravity.frames[i])
        image = read_color_image(drive.sensor_file("image_02", frame))
        g = gravity.chosen(method)[i]
        ends = line_in_image(horizon_line(camera.K, g), image.shape[1], image.shape[0])
        if ends is not None:
            draw_segment(image, ends, (0, 255, 0))
        caption = [f"{drive.name} frame {frame}",
                   f"gravity_cam ({method}) = ({g[0]:+.4f}, {g[1]:+.4f}, {g[2]:+.4f})",
                   "green: horizon l = K^-T gamma"]
        if np.isfinite(lidar[i]):
            caption.append(f"LiDAR road normal vs gravity: {lidar[i]:.3f} deg")
        draw_caption(image, caption)
        path = out_dir / drive.name / f"{frame:010d}.png"
        write_png(path, image)
        written.append(str(path))
    return tuple(written)


def _fixed3(vectors: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(vectors.ravel(), pa.float64()), 3)


def build_table(results: list[DriveResult], method: Method) -> pa.Table:
    """One row per packet of every drive, validated against ``schemas/gravity.schema.json``."""
    parts = []
    for r in results:
        g, n = r.gravity, r.gravity.frames.size
        parts.append(pa.table({
            "date": pa.array([r.drive.date] * n, pa.string()),
            "drive": pa.array([r.drive.name] * n, pa.string()),
            "frame": pa.array(g.frames, pa.int32()),
            "timestamp_ns": pa.array(g.timestamps_ns, pa.int64()),
            "gravity_cam": _fixed3(g.chosen(method)),
            "gravity_cam_attitude": _fixed3(g.attitude),
            "gravity_cam_accel": _fixed3(g.accel),
            "method": pa.array([method] * n, pa.string()),
            "roll": g.roll, "pitch": g.pitch, "yaw": g.yaw,
            "accel_agreement_deg": angle_between_deg(g.attitude, g.accel),
            "accel_minimal_agreement_deg": angle_between_deg(g.attitude, g.accel_minimal),
            "lidar_plane_deg": pa.array(r.lidar_plane_deg, pa.float64(),
                                        mask=~np.isfinite(r.lidar_plane_deg)),
            "navstat": pa.array(g.navstat, pa.int8()),
            "posmode": pa.array(g.posmode, pa.int8()),
        }))
    return validate_table(pa.concat_tables(parts), "gravity")


def _stats(values: np.ndarray) -> dict[str, float | int | None]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"count": 0, "median": None, "max": None}
    return {"count": int(finite.size), "median": float(np.median(finite)),
            "max": float(finite.max())}


def drive_report(result: DriveResult, previews: tuple[str, ...]) -> dict:
    """Per-drive figures for the report and the summary."""
    g = result.gravity
    return {
        "date": result.drive.date, "drive": result.drive.name, "packets": int(g.frames.size),
        "sensor_frames": result.inventory,
        "accel_agreement_deg": _stats(angle_between_deg(g.attitude, g.accel)),
        "accel_minimal_agreement_deg": _stats(angle_between_deg(g.attitude, g.accel_minimal)),
        "lidar_plane_deg": _stats(result.lidar_plane_deg),
        "skipped": len(result.skipped), "previews": list(previews),
    }


def run_gravity(raw_root: Path, workdir: Path, options: GravityOptions = GravityOptions(),
                progress: bool = True, dataset: Dataset | None = None) -> GravitySummary:
    """Run the stage over every drive under ``raw_root`` (or of ``dataset``); write
    outputs atomically.

    Nothing is written unless every drive succeeds (or is skipped under ``skip``).

    Raises:
        GeoprepError: bad input (names the file), or nothing left to write.
    """
    if options.method not in METHODS:
        raise GeoprepError(f"unknown method {options.method!r}; choose one of {', '.join(METHODS)}")
    started = time.perf_counter()
    remove_temp_files(preview_dir(workdir, "gravity"))  # of a killed run
    for name in (gravity_path(workdir).name, gravity_report_path(workdir).name):
        for stale in workdir.glob(f".{name}.*.tmp"):
            stale.unlink()
    dataset = dataset or KittiRaw(raw_root)
    drives = dataset.drives()
    calibs: dict[str, Calibration] = {}
    read: list[tuple[Drive, OxtsTable, DriveGravity]] = []
    policy = Policy(options.on_error)
    for drive in tqdm(drives, disable=not progress or len(drives) < 2, desc="drives", unit="drive"):
        try:
            calibs[drive.name] = dataset.calibration(drive)
            oxts = dataset.gravity_source(drive, options.on_error)
            read.append((drive, oxts, compute_gravity(oxts, calibs[drive.name])))
        except GeoprepError as error:
            policy.reject(error, skip_reason=f"drive {drive.name} skipped: {error.reason}")
    checks = [lidar_tasks(drive, calibs[drive.name], gravity.chosen(options.method), oxts,
                          dataset.motion(drive, True, options.on_error, oxts),
                          options.lidar_stride) if options.lidar_stride > 0 else []
              for drive, oxts, gravity in read]
    outcomes = iter(run_tasks(lidar_task, [task for tasks in checks for task, _ in tasks],
                              options.on_error, Backend(options.workers, options.scheduler),
                              progress=progress, desc="lidar check", unit="scan"))
    results: list[DriveResult] = []
    for (drive, oxts, gravity), tasks in zip(read, checks):
        angles = np.full(gravity.frames.size, np.nan)
        lidar_skips: list[Skipped] = []
        for _, indices in tasks:
            outcome = next(outcomes)
            lidar_skips += outcome.skipped
            angles[indices] = outcome.value["angles"]
        results.append(DriveResult(drive=drive, gravity=gravity, lidar_plane_deg=angles,
                                   inventory=drive.inventory(),
                                   skipped=oxts.skipped + tuple(lidar_skips)))
    skipped = policy.skipped
    if not results:
        if skipped:  # name why: the first drive's error
            raise GeoprepError(f"{skipped[0].reason}; no drive could be processed, nothing "
                               "written", skipped[0].path, skipped[0].line)
        raise GeoprepError("no drive could be processed; nothing written", raw_root)
    table = build_table(results, options.method)
    all_skipped = skipped + [s for r in results for s in r.skipped]
    output, report = gravity_path(workdir), gravity_report_path(workdir)
    with atomic_path(output) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    previews = {r.drive.name: _previews(r.drive, calibs[r.drive.name], r.gravity,
                                        options.method, r.lidar_plane_deg, options.preview,
                                        preview_dir(workdir, "gravity"), progress) for r in results}
    drives_report = [drive_report(r, previews[r.drive.name]) for r in results]
    skipped_report = [s.to_json() for s in all_skipped]
    atomic_write_text(report, json.dumps({
        "geoprep_version": __version__, "raw_root": str(raw_root), "method": options.method,
        "rows": table.num_rows, "drives": drives_report, "skipped": skipped_report,
    }, indent=2) + "\n")
    record_raw_root(workdir, raw_root)
    return GravitySummary(output=output, report=report, rows=table.num_rows,
                          seconds=time.perf_counter() - started, method=options.method,
                          drives=drives_report, skipped=skipped_report)


def _fmt(stats: dict, unit: str = "deg") -> str:
    if not stats["count"]:
        return "n/a"
    return f"median {stats['median']:.3f} / max {stats['max']:.3f} {unit} (n={stats['count']})"


def format_summary(summary: GravitySummary) -> str:
    """A one-screen human summary of a gravity run."""
    lines = [f"gravity: {summary.rows} packets from {len(summary.drives)} drive(s) in "
             f"{summary.seconds:.2f} s, method {summary.method}",
             f"  wrote {summary.output}", f"  report {summary.report}"]
    for d in summary.drives:
        sensors = ", ".join(f"{k} {v}" for k, v in d["sensor_frames"].items())
        lines += [f"  {d['drive']}: {d['packets']} packets; frames per sensor: {sensors}",
                  f"    attitude vs accel:         {_fmt(d['accel_agreement_deg'])}",
                  f"    attitude vs accel-minimal: {_fmt(d['accel_minimal_agreement_deg'])}",
                  f"    LiDAR road normal vs gravity: {_fmt(d['lidar_plane_deg'])}"]
        if d["previews"]:
            lines.append(f"    previews: {len(d['previews'])} in {Path(d['previews'][0]).parent}")
    lines += skipped_lines(summary.skipped, "item")
    return "\n".join(lines)
