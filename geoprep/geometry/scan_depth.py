"""One Velodyne scan -> sparse depth of a rectified camera, motion-compensated or not.

The core that ``geoprep depth`` and ``geoprep build-shards`` share: pure functions of
the scan, the camera calibration and (for compensation) the scan's motion.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoprep.geometry.deskew import (
    capture_offsets,
    deskew,
    displacement_bound,
    velodyne_twist,
)
from geoprep.geometry.projection import (
    border_planes,
    frustum_mask,
    scatter,
    sparse_depth_points,
)
from geoprep.geometry.camera import CameraCalib

NOMINAL_SPIN_PERIOD = 0.1
"""Seconds per HDL-64 spin when the scan's start/end timestamps are unavailable (10 Hz)."""


@dataclass(frozen=True)
class ScanMotion:
    """How the Velodyne moved during one spin (constant twist, its own frame).

    Attributes:
        omega: (3,) angular rate (rad/s). velocity: (3,) velocity of its origin (m/s).
        spin_period: seconds per spin (``timestamps_end - timestamps_start``).
        reference_offset: the time to compensate to, minus the trigger time (s); 0 =
            the trigger (the images' capture time).
    """

    omega: np.ndarray
    velocity: np.ndarray
    spin_period: float
    reference_offset: float = 0.0

    @classmethod
    def from_oxts(cls, roll: float, pitch: float, velocity_level: np.ndarray,
                  omega_imu: np.ndarray, T_velo_imu: np.ndarray,
                  spin_period: float = NOMINAL_SPIN_PERIOD, reference_offset: float = 0.0
                  ) -> ScanMotion:
        """From one OXTS packet's roll, pitch, (vf, vl, vu), (wx, wy, wz)."""
        omega, velocity = velodyne_twist(roll, pitch, velocity_level, omega_imu, T_velo_imu)
        return cls(omega=omega, velocity=velocity, spin_period=float(spin_period),
                   reference_offset=float(reference_offset))


def compensate(points_velo: np.ndarray, motion: ScanMotion) -> np.ndarray:
    """All points of a rolling scan in the Velodyne frame at the trigger time (plus
    ``motion.reference_offset``).

    Shape: (N, >=3) raw points -> (N, 3) float64.
    """
    dt = capture_offsets(points_velo, motion.spin_period) - motion.reference_offset
    return deskew(points_velo, dt, motion.omega, motion.velocity)


def near_views(points_velo: np.ndarray, cameras: Sequence[CameraCalib], margin: float
               ) -> np.ndarray:
    """Which points lie within ``margin`` (m) of the view pyramid of any of ``cameras``.

    Cameras whose border planes share their normals (a rectified stereo pair: one
    rotation, one K) are tested in one pass against each normal's most permissive
    offset, a pyramid that holds all of theirs; others get a pass each.

    Shape: (N, >=3) Velodyne points -> (N,) bool.
    """
    planes = [border_planes(c.T_cam_velo, c.K, c.S_rect) for c in cameras]
    if all(np.array_equal(p[:, :3], planes[0][:, :3]) for p in planes):
        union = planes[0].copy()
        union[:, 3] = np.max([p[:, 3] for p in planes], axis=0)
        return frustum_mask(points_velo, union, margin)
    return np.logical_or.reduce([frustum_mask(points_velo, p, margin) for p in planes])


def scan_depths_points(points_velo: np.ndarray, cameras: Sequence[CameraCalib],
                       motion: ScanMotion | None = None, min_depth: float = 0.1
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per camera, the pixels of :func:`scan_depth` that hold a point, without the dense
    map; the scan is compensated once for all of ``cameras``.

    With ``motion``, only the points that can reach an image (within the deskew
    displacement bound of a view pyramid) are compensated. A camera's result does not
    depend on the others: the points near only their views stay out of its image, and
    :func:`~geoprep.geometry.deskew.deskew` moves each point the same in any subset.

    Shape: (N, >=3) Velodyne points -> per camera (P,) int64 ascending distinct flat
    row-major pixel indices of its ``S_rect`` image, and (P,) float32 depths (metres).
    """
    if motion is not None:
        margin = displacement_bound(motion.spin_period + 2 * abs(motion.reference_offset),
                                    motion.omega, motion.velocity)
        near = near_views(points_velo, cameras, margin)
        # np.take: boolean row indexing of (N, 4) is ~5x slower in numpy here
        points_velo = compensate(np.take(points_velo, np.flatnonzero(near), axis=0), motion)
    return [sparse_depth_points(points_velo, c.T_cam_velo, c.K, c.S_rect, min_depth)
            for c in cameras]


def scan_depths(points_velo: np.ndarray, cameras: Sequence[CameraCalib],
                motion: ScanMotion | None = None, min_depth: float = 0.1
                ) -> list[np.ndarray]:
    """Sparse depth map of each of ``cameras`` at its native ``S_rect`` size from one raw
    scan (:func:`scan_depths_points`). Without ``motion`` the raw points are projected.

    Shape: (N, >=3) Velodyne points -> per camera (height, width) float32 metres,
    0 = no point.
    """
    return [scatter(pixel, depth, (c.S_rect[1], c.S_rect[0])) for c, (pixel, depth) in
            zip(cameras, scan_depths_points(points_velo, cameras, motion, min_depth))]


def scan_depth(points_velo: np.ndarray, camera: CameraCalib, motion: ScanMotion | None = None,
               min_depth: float = 0.1) -> np.ndarray:
    """:func:`scan_depths` of one camera.

    Shape: (N, >=3) Velodyne points -> (height, width) float32 metres, 0 = no point.
    """
    return scan_depths(points_velo, (camera,), motion, min_depth)[0]
