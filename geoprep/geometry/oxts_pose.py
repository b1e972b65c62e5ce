"""Camera poses from OXTS packets (the paper's VIO-pose variant: pose from the inertial
system instead of a pose network).

The IMU pose follows pykitti (``pykitti.utils.pose_from_oxts_packet``): a Mercator
projection of (lat, lon) scaled by ``cos(lat_0)`` of the drive's first packet gives the
world (east, north) position, altitude the height, and ``Rz(yaw) Ry(pitch) Rx(roll)``
the attitude. Pure functions of arrays; no file I/O.
"""

from __future__ import annotations

import numpy as np

from geoprep.geometry.rotations import R_world_imu_from_rpy

EARTH_RADIUS_M = 6378137.0
"""WGS84 equatorial radius, as pykitti uses."""


def poses_world_imu(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, roll: np.ndarray,
                    pitch: np.ndarray, yaw: np.ndarray, lat0: float | None = None
                    ) -> np.ndarray:
    """IMU poses T_world_imu of F packets (degrees for lat/lon, metres, radians).

    ``lat0`` sets the Mercator scale ``cos(lat0)``; default: the first packet's latitude
    (pykitti's choice). The world frame is east-north-up, metres, origin at (0, 0) of
    the scaled Mercator projection (not at the first packet).

    Shape: (F,) each -> (F, 4, 4).
    """
    lat, lon, alt = (np.asarray(a, dtype=np.float64) for a in (lat, lon, alt))
    scale = np.cos(np.radians(lat[0] if lat0 is None else lat0))
    T = np.zeros((lat.size, 4, 4))
    T[:, 0, 3] = scale * np.radians(lon) * EARTH_RADIUS_M
    T[:, 1, 3] = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    T[:, 2, 3] = alt
    T[:, :3, :3] = R_world_imu_from_rpy(roll, pitch, yaw)
    T[:, 3, 3] = 1.0
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms. Shape: (..., 4, 4) -> (..., 4, 4)."""
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_camera_poses(T_world_imu_other: np.ndarray, T_world_imu_cur: np.ndarray,
                          T_cam_imu: np.ndarray) -> np.ndarray:
    """T_other_cur: points of the current camera frame -> the other frame's camera.

    ``T_cam_imu`` is the calibration (IMU -> rectified camera, e.g. ``T_camN_velo @
    T_velo_imu``); both poses are T_world_imu. Then
    T_other_cur = T_cam_imu · T_imu_world(other) · T_world_imu(cur) · T_imu_cam.

    Shape: (..., 4, 4), (..., 4, 4), (4, 4) -> (..., 4, 4).
    """
    T_imu_other_cur = invert_rigid(T_world_imu_other) @ T_world_imu_cur
    return T_cam_imu @ T_imu_other_cur @ invert_rigid(T_cam_imu)
