"""Assemble one shard record from its sources (worker side).

A :class:`SampleJob` carries everything a worker needs, computed by the planner in the
main process (intrinsics, gravity, poses, scan motion) plus the paths of the files to
read (images, mask, scan or an existing depth PNG). :func:`build_record` reads and
encodes them into a dict of the record schema's fields.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.geometry.scan_depth import ScanMotion, scan_depth_points
from geoprep.io.depth_png import depth_to_uint16
from geoprep.kitti.calib import CameraCalib
from geoprep.kitti.velodyne import load_velodyne
from geoprep.shards.codec import stored_image, stored_mask
from geoprep.shards.schema import Codec


@dataclass(frozen=True)
class Source:
    """A file read into a record: absolute ``path``, and ``rel`` as stored in the record
    (relative to the raw root, or to the workdir for masks)."""

    path: str
    rel: str


@dataclass(frozen=True)
class Encoding:
    """How images are stored: ``resize`` (W, H) or None for native bytes, and the codec."""

    resize: tuple[int, int] | None = None
    codec: Codec = "png"


@dataclass(frozen=True)
class SampleJob:
    """One sample's sources and precomputed values (picklable, no open files).

    Attributes:
        images: sources of image, image_stereo, image_prev, image_next (None = null).
        depth_png: an existing ``geoprep depth`` PNG to read instead of projecting.
        camera, motion, min_depth: for projecting the scan (motion None = no deskew).
        K: (9,) row-major intrinsics for the stored size. T_prev_cur, T_next_cur: (16,)
            row-major or None. gravity_cam: (3,).
    """

    split: str
    date: str
    drive: str
    frame: int
    side: str
    images: tuple[Source | None, Source | None, Source | None, Source | None]
    mask: Source
    scan: Source
    depth_png: str | None
    camera: CameraCalib
    motion: ScanMotion | None
    min_depth: float
    image_size: tuple[int, int]
    K: tuple[float, ...]
    baseline_m: float
    gravity_cam: tuple[float, float, float]
    T_prev_cur: tuple[float, ...] | None
    T_next_cur: tuple[float, ...] | None

    @property
    def depth_size(self) -> tuple[int, int]:
        return self.camera.S_rect

    def where(self) -> str:
        return f"{self.drive} frame {self.frame} side {self.side}"


def sparse_depth_values(job: SampleJob) -> tuple[np.ndarray, np.ndarray]:
    """Row-major pixel indices (uint32, ascending) and depth * 256 (uint16) of the
    sample's LiDAR ground truth at native size: from the depth PNG if given, else
    projected from the scan by the projection core (as ``geoprep depth`` does).

    Raises:
        GeoprepError: unreadable depth PNG of the wrong size, or a bad scan.
    """
    width, height = job.depth_size
    if job.depth_png is not None:
        units = cv2.imread(job.depth_png, cv2.IMREAD_UNCHANGED)
        if units is None or units.dtype != np.uint16 or units.shape != (height, width):
            raise GeoprepError(f"depth PNG unreadable or not uint16 {width}x{height}",
                               job.depth_png)
        flat = units.ravel()
        index = np.flatnonzero(flat != 0)  # on bool: ~4x faster than on uint16 here
        return index.astype(np.uint32), flat[index]
    pixel, depth = scan_depth_points(load_velodyne(job.scan.path), job.camera, job.motion,
                                     job.min_depth)
    units = depth_to_uint16(depth)
    hit = np.flatnonzero(units)  # a depth below 1/512 m rounds to 0 = no measurement
    return pixel[hit].astype(np.uint32), units[hit]


def _image(source: Source | None, job: SampleJob, encoding: Encoding,
           stored: dict[str, bytes]) -> dict | None:
    if source is None:
        return None
    if source.path not in stored:
        stored[source.path] = stored_image(source.path, job.depth_size, encoding.resize,
                                           encoding.codec)
    return {"bytes": stored[source.path], "path": source.rel}


def build_record(job: SampleJob, encoding: Encoding, stored: dict[str, bytes] | None = None
                 ) -> dict[str, Any]:
    """The record of ``job`` as a dict keyed by schema field.

    ``stored``: image bytes already stored by source path, shared by the records of one
    batch and filled here (in mode ``both`` a frame is the target, stereo, previous or
    next image of up to four samples; read and checked once, the records share the
    bytes object).

    Raises:
        GeoprepError: any source missing or corrupt (names the file).
    """
    stored = {} if stored is None else stored
    index, value = sparse_depth_values(job)
    image, stereo, prev, next_ = (_image(s, job, encoding, stored) for s in job.images)
    return {
        "date": job.date, "drive": job.drive, "frame": job.frame, "side": job.side,
        "split": job.split, "image": image, "image_stereo": stereo, "image_prev": prev,
        "image_next": next_, "image_size": job.image_size, "depth_size": job.depth_size,
        "K": job.K, "baseline_m": job.baseline_m, "gravity_cam": job.gravity_cam,
        "T_prev_cur": job.T_prev_cur, "T_next_cur": job.T_next_cur,
        "mask": {"bytes": stored_mask(job.mask.path, job.depth_size, encoding.resize),
                 "path": job.mask.rel},
        "depth_index": index, "depth_value": value, "scan_path": job.scan.rel,
    }


def relative(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as a POSIX string (absolute if outside it)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()
