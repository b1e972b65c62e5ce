"""The road plane seen by the LiDAR: a physical check of gravity in the camera frame.

On a level road the road normal is parallel to gravity, so the angle between a plane
fitted to the road points and ``gravity_cam`` exposes a wrong calibration chain
(degrees) or a wrong attitude convention, independently of the IMU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprep.geometry.plane import Plane, fit_plane_ransac
from geoprep.geometry.scan_depth import ScanMotion, compensate


@dataclass(frozen=True)
class RoadCorridor:
    """The box of Velodyne-frame points taken as road candidates (metres).

    Defaults: the lane ahead (3-20 m forward, +-4 m lateral), below the sensor by
    1.2-3 m (a KITTI HDL-64 sits ~1.73 m above the road). Measured on the real sample:
    this corridor with a 2 cm inlier band gives 0.03-0.18 deg on frames 0-5, a wider one
    (40 m, +-12 m) 0.33-0.41 deg, as road camber and slope grow with distance.
    """

    forward: tuple[float, float] = (3.0, 20.0)
    lateral: float = 4.0
    below: tuple[float, float] = (1.2, 3.0)
    threshold: float = 0.02

    def mask(self, points_velo: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the (N, >=3) Velodyne-frame points are candidates."""
        x, y, z = points_velo[:, 0], points_velo[:, 1], points_velo[:, 2]
        return ((x > self.forward[0]) & (x < self.forward[1]) & (np.abs(y) < self.lateral)
                & (z < -self.below[0]) & (z > -self.below[1]))


def road_plane_cam(points_velo: np.ndarray, T_cam_velo: np.ndarray,
                   corridor: RoadCorridor = RoadCorridor(),
                   motion: ScanMotion | None = None) -> Plane | None:
    """Fit the road plane in the camera frame; its normal points down (camera +y).

    With ``motion`` the candidate points are first motion-compensated to the trigger
    time (a rolling scan otherwise tilts the plane by the pitch/roll rate).
    Shape: (N, >=3) Velodyne points, (4, 4) Velodyne -> camera.
    Returns None when fewer than 50 candidate points remain.
    """
    candidates = points_velo[corridor.mask(points_velo), :3].astype(np.float64)
    if candidates.shape[0] < 50:
        return None
    if motion is not None:
        candidates = compensate(candidates, motion)
    points_cam = candidates @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
    plane = fit_plane_ransac(points_cam, threshold=corridor.threshold)
    sign = 1.0 if plane.normal[1] >= 0 else -1.0
    return Plane(normal=sign * plane.normal, offset=sign * plane.offset,
                 inliers=plane.inliers, rms=plane.rms)
