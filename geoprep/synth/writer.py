"""File output of a synthetic drive: the KITTI raw layout plus the truth folder.

Every file is written atomically and byte-deterministically (no times, no pickles).
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_bytes, atomic_write_text
from geoprep.io.png_encode import encode_png
from geoprep.schemas import load_schema
from geoprep.synth.calib import cam_to_cam_text, imu_to_velo_text, velo_to_cam_text
from geoprep.synth.drive import CAMERAS, FrameData, SynthDrive
from geoprep.synth.timestamps import TIMESTAMP_FILES, timestamps_text

_FRAME_FILE = re.compile(r"\d{10}\.(png|bin|txt|npy)")
_FLOAT_FIELDS = 25  # the first 25 OXTS fields are floats, the last 5 integers


@dataclass(frozen=True)
class DrivePaths:
    """Folders of one synthetic drive under the output root."""

    root: Path
    date_dir: Path
    drive_dir: Path
    truth_dir: Path

    def frame_dirs(self) -> tuple[Path, ...]:
        """Every folder that holds one file per frame."""
        raw = ("oxts/data", "image_02/data", "image_03/data", "velodyne_points/data")
        truth = ("depth_02", "depth_03", "labels_02", "labels_03", "velodyne_labels",
                 "velodyne_deskewed", "velodyne_time_ns")
        return tuple(self.drive_dir / p for p in raw) + tuple(self.truth_dir / p for p in truth)


def drive_paths(out: Path, date: str, drive_name: str) -> DrivePaths:
    """``out/<date>/``, ``out/<date>/<drive_name>/`` and ``out/truth/<drive_name>/``."""
    out = Path(out)
    return DrivePaths(out, out / date, out / date / drive_name, out / "truth" / drive_name)


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` file of ``array``."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def oxts_line(packet: np.ndarray) -> str:
    """One OXTS packet file: floats as ``repr`` (exact round trip), flags as ints."""
    floats = (repr(float(v)) for v in packet[:_FLOAT_FIELDS])
    ints = (str(int(v)) for v in packet[_FLOAT_FIELDS:])
    return " ".join([*floats, *ints]) + "\n"


def dataformat_text() -> str:
    """``oxts/dataformat.txt``: KITTI's field descriptions from ``schemas/kitti_oxts.json``
    (with the az label corrected), aligned as in KITTI's file."""
    fields = load_schema("kitti_oxts")["fields"]
    return "".join(f"{f['name'] + ':':<{7 if len(f['name']) <= 5 else 15}}{f['description']}\n"
                   for f in fields)


def scene_document(drive: SynthDrive) -> dict:
    """``scene.json``: the arguments (LiDAR mode included), time origin, the timestamps
    the frames are rendered at, motion parameters and objects."""
    config = drive.config
    return {"seed": config.seed, "frames": config.frames, "size": list(config.size),
            "date": config.date, "drive": config.drive, "drive_name": config.drive_name,
            "time_origin_ns": int(drive.times_ns["oxts"][0]),
            "lidar": config.lidar, "render_timestamps": "velodyne_points",
            "motion": dataclasses.asdict(drive.profile),
            "objects": drive.scene.to_json()}


def remove_stale_frames(paths: DrivePaths, frames: int) -> None:
    """Delete per-frame files numbered ``frames`` or above left by an earlier, longer run."""
    for folder in paths.frame_dirs():
        if folder.is_dir():
            for f in folder.iterdir():
                if _FRAME_FILE.fullmatch(f.name) and int(f.name[:10]) >= frames:
                    f.unlink()


def write_drive_files(paths: DrivePaths, drive: SynthDrive) -> None:
    """Calibration, timestamps, dataformat, OXTS packets and the per-drive truth.

    Raises:
        GeoprepError: the date folder holds another calibration (drives of one date share
            it; one of another image size needs another date).
    """
    for name, text in (("calib_cam_to_cam.txt", cam_to_cam_text(drive.calib)),
                       ("calib_velo_to_cam.txt", velo_to_cam_text(drive.calib)),
                       ("calib_imu_to_velo.txt", imu_to_velo_text(drive.calib))):
        path = paths.date_dir / name
        if path.is_file() and path.read_text(encoding="utf-8") != text:
            raise GeoprepError("this date folder's calibration is another one (drives of a "
                               "date share it: a drive of another image size needs another "
                               "--date or output folder)", path)
        atomic_write_text(path, text)
    for sensor, rel in TIMESTAMP_FILES.items():
        atomic_write_text(paths.drive_dir / rel, timestamps_text(drive.times_ns[sensor]))
    atomic_write_text(paths.drive_dir / "oxts" / "dataformat.txt", dataformat_text())
    for i, packet in enumerate(drive.oxts):
        atomic_write_text(paths.drive_dir / "oxts" / "data" / f"{i:010d}.txt", oxts_line(packet))
    truth = paths.truth_dir
    atomic_write_bytes(truth / "gravity_cam.npy", npy_bytes(drive.gravity_cam))
    atomic_write_bytes(truth / "gravity_cam_oxts.npy", npy_bytes(drive.gravity_cam_oxts))
    atomic_write_bytes(truth / "T_world_imu.npy", npy_bytes(drive.T_world_imu))
    atomic_write_bytes(truth / "T_world_imu_render.npy", npy_bytes(drive.T_world_imu_render))
    times = {sensor: [int(t) for t in ns] for sensor, ns in drive.times_ns.items()}
    atomic_write_text(truth / "timestamps_ns.json", json.dumps(times, indent=1) + "\n")
    atomic_write_text(truth / "scene.json", json.dumps(scene_document(drive), indent=1) + "\n")


def write_frame(paths: DrivePaths, frame: int, data: FrameData) -> None:
    """Images, scan and truth of one frame: depth and labels per camera; per scan point
    (``.bin`` order) labels, deskewed xyz (Velodyne at t_trig) and capture time."""
    stem = f"{frame:010d}"
    for camera, image in zip(CAMERAS, data.images):
        atomic_write_bytes(paths.drive_dir / f"image_0{camera}" / "data" / f"{stem}.png",
                           encode_png(image.rgb))
        atomic_write_bytes(paths.truth_dir / f"depth_0{camera}" / f"{stem}.npy",
                           npy_bytes(image.depth))
        atomic_write_bytes(paths.truth_dir / f"labels_0{camera}" / f"{stem}.png",
                           encode_png(image.labels))
    atomic_write_bytes(paths.drive_dir / "velodyne_points" / "data" / f"{stem}.bin",
                       data.scan.points.tobytes())
    for folder, array in (("velodyne_labels", data.scan.labels),
                          ("velodyne_deskewed", data.deskewed),
                          ("velodyne_time_ns", data.time_ns)):
        atomic_write_bytes(paths.truth_dir / folder / f"{stem}.npy", npy_bytes(array))
