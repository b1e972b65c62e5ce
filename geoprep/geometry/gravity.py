"""Gravity in the IMU and camera frames from OXTS attitude or accelerations.

Frames: IMU/body x forward, y left, z up; level frame = world rotated by yaw only;
world ENU, where gravitational acceleration points along (0, 0, -1). Accelerations are
specific force (a level unit at rest reads (0, 0, +g)), as OXTS reports them.
"""

from __future__ import annotations

import numpy as np

from geoprep.geometry.rotations import normalize, rotate_minimal

DOWN_WORLD = np.array([0.0, 0.0, -1.0])
"""Unit gravitational acceleration in the world (ENU) and level frames."""


def gravity_imu_from_attitude(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """``R_imu_world @ (0, 0, -1)`` for ``R_world_imu = Rz(yaw) Ry(pitch) Rx(roll)``.

    Yaw drops out. Closed form: (sin p, -sin r cos p, -cos r cos p).
    Shape: (N,), (N,) -> (N, 3) unit vectors in the IMU frame.
    """
    roll, pitch = np.asarray(roll, float), np.asarray(pitch, float)
    cp = np.cos(pitch)
    return np.stack([np.sin(pitch), -np.sin(roll) * cp, -np.cos(roll) * cp], axis=-1)


def _solve_cos_sin(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The angle t nearest 0 with ``a cos t - b sin t = c`` (clipped where unsolvable)."""
    amplitude = np.hypot(a, b)
    phase = np.arctan2(b, a)
    base = np.arccos(np.clip(c / np.where(amplitude > 0, amplitude, 1.0), -1.0, 1.0))
    wrap = lambda t: (t + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    t1, t2 = wrap(base - phase), wrap(-base - phase)
    return np.where(np.abs(t1) <= np.abs(t2), t1, t2)


def roll_pitch_from_accel(accel_body: np.ndarray, accel_level: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch of the zero-yaw rotation taking level-frame to body-frame acceleration.

    The body and level frames differ by ``R_level_imu = Ry(pitch) Rx(roll)`` only, so
    ``Rx(roll) b = Ry(pitch)^T s`` for the unit vectors b (body) and s (level). Its x row
    gives pitch, its y row roll, exactly when the two measurements are consistent
    (unlike the minimal rotation, which ignores that the rotation has no yaw part).

    Shape: (N, 3), (N, 3) -> (N,), (N,) radians (the solution nearest level).
    """
    b, s = normalize(np.asarray(accel_body, float)), normalize(np.asarray(accel_level, float))
    pitch = _solve_cos_sin(s[:, 0], s[:, 2], b[:, 0])
    roll = _solve_cos_sin(b[:, 1], b[:, 2], s[:, 1])
    return roll, pitch


def gravity_imu_from_accel(accel_body: np.ndarray, accel_level: np.ndarray) -> np.ndarray:
    """Gravity in the IMU frame from the zero-yaw rotation of :func:`roll_pitch_from_accel`.

    Shape: (N, 3), (N, 3) -> (N, 3) unit vectors.
    """
    return gravity_imu_from_attitude(*roll_pitch_from_accel(accel_body, accel_level))


def gravity_imu_from_accel_minimal(accel_body: np.ndarray, accel_level: np.ndarray
                                   ) -> np.ndarray:
    """Gravity in the IMU frame from the minimal rotation level -> body acceleration.

    The estimator of the paper's published code (Sect. IV-B): R_bs is the smallest
    rotation mapping (af, al, au) onto (ax, ay, az); gamma_b = R_bs (0, 0, -1). Its
    error grows with horizontal acceleration times tilt.
    Shape: (N, 3), (N, 3) -> (N, 3) unit vectors.
    """
    return rotate_minimal(accel_level, accel_body, DOWN_WORLD)


def gravity_to_camera(R_cam_imu: np.ndarray, gravity_imu: np.ndarray) -> np.ndarray:
    """Rotate IMU-frame gravity into the rectified camera frame and renormalise.

    Shape: (3, 3), (N, 3) -> (N, 3) unit vectors (x right, y down, z forward).
    """
    R = np.asarray(R_cam_imu, float)
    if R.shape != (3, 3):
        raise ValueError(f"R_cam_imu must be (3, 3), got {R.shape}")
    return normalize(np.asarray(gravity_imu, float) @ R.T)
