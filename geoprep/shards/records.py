"""Assemble one shard record from its sources (worker side).

A :class:`SampleJob` carries everything a worker needs, computed by the planner in the
main process (intrinsics, gravity, poses, scan motion) plus the paths of the files to
read (images, mask, scan or an existing depth PNG). :func:`window_depths` projects the
ground truth of a window of samples, :func:`build_record` reads and encodes the rest into
a dict of the record schema's fields, its images through a :class:`StoredImages` of
the shards being written.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.geometry.scan_depth import ScanMotion, scan_depths_points
from geoprep.io.depth_png import depth_to_uint16, read_depth_units
from geoprep.geometry.camera import CameraCalib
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


Depth = tuple[np.ndarray, np.ndarray]
"""(P,) uint32 ascending row-major pixel indices and (P,) uint16 depth * 256."""


def _png_depth(path: str, size: tuple[int, int]) -> Depth:
    width, height = size
    units = read_depth_units(path)
    if units.shape != (height, width):
        raise GeoprepError(f"depth PNG is {units.shape[1]}x{units.shape[0]}, the camera's "
                           f"image {width}x{height}", path)
    flat = units.ravel()
    index = np.flatnonzero(flat != 0)  # on bool: ~4x faster than on uint16 here
    return index.astype(np.uint32), flat[index]


def _scan_depths(jobs: Sequence[SampleJob]) -> list[Depth]:
    """The depth of each of ``jobs``, which share one scan (and so its motion)."""
    lead = jobs[0]
    points = load_velodyne(lead.scan.path)
    out = []
    for pixel, depth in scan_depths_points(points, [j.camera for j in jobs], lead.motion,
                                           lead.min_depth):
        units = depth_to_uint16(depth)
        hit = np.flatnonzero(units)  # a depth below 1/512 m rounds to 0 = no measurement
        out.append((pixel[hit].astype(np.uint32), units[hit]))
    return out


class ScanDepths:
    """The LiDAR ground truth of ``jobs`` (one or more shards' samples, in build order),
    asked for window by window: each scan is read and compensated once for every job
    among ``jobs`` that uses it (a frame's two sides, which the drive interleaving puts
    apart, often in other shards); the depths of later jobs are held until their
    window asks for them. A camera's depth does not depend on the others computed with
    it (:func:`~geoprep.geometry.scan_depth.scan_depths_points`), so the bytes are those
    of one scan per window.
    """

    def __init__(self, jobs: Sequence[SampleJob]):
        self.jobs = jobs
        self._users: dict[str, list[int]] = {}  # scan -> its jobs not yet computed
        for i, job in enumerate(jobs):
            if job.depth_png is None:
                self._users.setdefault(job.scan.path, []).append(i)
        self._held: dict[int, Depth | GeoprepError] = {}

    def window(self, start: int, stop: int) -> list[Depth | GeoprepError]:
        """The depth of each of ``jobs[start:stop]`` (windows asked for in order), or
        the error that stops it: read from its depth PNG if given, else projected by the
        projection core (as ``geoprep depth`` does).

        Errors: an unreadable depth PNG of the wrong size, or a bad scan (for every job
        of that scan).
        """
        out: dict[int, Depth | GeoprepError] = {}
        for i in range(start, stop):
            job = self.jobs[i]
            if i in out:
                continue
            if i in self._held:
                out[i] = self._held.pop(i)
            elif job.depth_png is not None:
                try:
                    out[i] = _png_depth(job.depth_png, job.depth_size)
                except GeoprepError as error:
                    out[i] = error
            else:
                members = self._users.pop(job.scan.path)
                try:
                    depths: list[Depth | GeoprepError] = list(
                        _scan_depths([self.jobs[m] for m in members]))
                except GeoprepError as error:
                    depths = [error] * len(members)
                for m, depth in zip(members, depths):
                    if m < stop:
                        out[m] = depth
                    else:
                        self._held[m] = depth
        return [out[i] for i in range(start, stop)]


def window_depths(jobs: Sequence[SampleJob]) -> list[Depth | GeoprepError]:
    """The LiDAR ground truth of each job at native size, or the error that stops it
    (:meth:`ScanDepths.window` over all of ``jobs``): each scan among ``jobs`` read and
    compensated once for all the cameras that use it (a frame's two sides).
    """
    return ScanDepths(jobs).window(0, len(jobs))


IMAGE_STORE_BYTES = 64 << 20
"""Image bytes a :class:`StoredImages` holds at most: the live images of a default-size
build of ~40 synthetic drives (an image is held ~4x the build's drives samples)."""


class StoredImages:
    """The stored bytes of the images of ``jobs`` (one or more shards' samples, in build
    order), each read and checked once while held: a frame is the target, stereo,
    previous or next image of up to four samples, which the drive interleaving puts
    ~4x the build's drives samples apart, mostly in other shards. An image is held from
    its first use to its last among ``jobs``, while the held bytes stay within
    ``budget``; beyond it, an image is read again at its next use. Records share the
    one bytes object.
    """

    def __init__(self, jobs: Sequence[SampleJob], encoding: Encoding,
                 budget: int = IMAGE_STORE_BYTES):
        self.encoding, self.budget = encoding, budget
        self._uses: dict[str, int] = {}  # path -> its uses not yet asked for
        for job in jobs:
            for source in job.images:
                if source is not None:
                    self._uses[source.path] = self._uses.get(source.path, 0) + 1
        self._held: dict[str, bytes] = {}
        self._bytes = 0

    def get(self, source: Source, job: SampleJob) -> bytes:
        """The bytes to store for ``source``, an image of ``job``
        (:func:`~geoprep.shards.codec.stored_image`).

        Raises:
            GeoprepError: missing, corrupt or wrongly sized image (names the file).
        """
        path = source.path
        left = self._uses.get(path, 1) - 1
        self._uses[path] = left
        data = self._held.pop(path, None) if left <= 0 else self._held.get(path)
        if data is None:
            data = stored_image(path, job.depth_size, self.encoding.resize,
                                self.encoding.codec)
            if left > 0 and self._bytes + len(data) <= self.budget:
                self._held[path] = data
                self._bytes += len(data)
        elif left <= 0:
            self._bytes -= len(data)
        return data


def build_record(job: SampleJob, encoding: Encoding, depth: Depth,
                 images: StoredImages | None = None) -> dict[str, Any]:
    """The record of ``job`` as a dict keyed by schema field.

    ``depth``: its ground truth from :func:`window_depths`. ``images``: the image bytes
    of the shards being written (default: of this record alone).

    Raises:
        GeoprepError: any source missing or corrupt (names the file).
    """
    images = StoredImages([job], encoding) if images is None else images
    index, value = depth
    image, stereo, prev, next_ = (None if s is None else {"bytes": images.get(s, job),
                                                          "path": s.rel} for s in job.images)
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
