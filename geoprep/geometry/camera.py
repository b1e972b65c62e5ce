"""A rectified camera of a rig: intrinsics, image size and its extrinsics to the rig's
sensors (the geometry layer's view of a calibration; readers such as
:mod:`geoprep.kitti.calib` build it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraCalib:
    """One rectified camera.

    Attributes:
        index: camera number 0..3 (2, 3 = colour left, right).
        P_rect: (3, 4) projection of rectified-camera-0 coordinates to this image.
        K: (3, 3) intrinsics of the rectified image, ``P_rect[:, :3]``.
        S_rect: (width, height) of the rectified image in pixels.
        T_cam_cam0: (4, 4) rectified camera 0 -> this camera (translation only).
        T_cam_velo: (4, 4) Velodyne -> this rectified camera.
        T_cam_imu: (4, 4) IMU (OXTS body) -> this rectified camera.
    """

    index: int
    P_rect: np.ndarray
    K: np.ndarray
    S_rect: tuple[int, int]
    T_cam_cam0: np.ndarray
    T_cam_velo: np.ndarray
    T_cam_imu: np.ndarray
