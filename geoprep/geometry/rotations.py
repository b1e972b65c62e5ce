"""Batched rotation matrices and vector angles.

All functions take and return float64 arrays and broadcast over a leading batch axis.
"""

from __future__ import annotations

import numpy as np


def _check_vectors(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {v.shape}")
    return v


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Rotation about x by ``angle`` (rad). Shape: (N,) -> (N, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([one, zero, zero, zero, c, -s, zero, s, c], -1).reshape(*c.shape, 3, 3)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Rotation about y by ``angle`` (rad). Shape: (N,) -> (N, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([c, zero, s, zero, one, zero, -s, zero, c], -1).reshape(*c.shape, 3, 3)


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Rotation about z by ``angle`` (rad). Shape: (N,) -> (N, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(*c.shape, 3, 3)


def R_world_imu_from_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """OXTS attitude as a rotation, ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (KITTI dataformat).

    Shape: (N,), (N,), (N,) -> (N, 3, 3) IMU (x fwd, y left, z up) -> world (ENU).
    """
    return rot_z(np.asarray(yaw, float)) @ rot_y(np.asarray(pitch, float)) @ rot_x(
        np.asarray(roll, float))


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along ``v``. Shape: (N, 3) -> (N, 3)."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) between corresponding vectors, accurate near 0 (atan2 form).

    Shape: (N, 3), (N, 3) -> (N,).
    """
    a, b = _check_vectors(a, "a"), _check_vectors(b, "b")
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.einsum("ij,ij->i", a, b)))


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the directions of ``a`` onto those of ``b``.

    Rodrigues' formula about ``a x b``; antiparallel pairs rotate by pi about an axis
    orthogonal to ``a``. Shape: (N, 3), (N, 3) -> (N, 3, 3) with ``R @ a_hat = b_hat``.
    """
    a = normalize(_check_vectors(a, "a"))
    b = normalize(_check_vectors(b, "b"))
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=1)
    cos = np.einsum("ij,ij->i", a, b)
    flip = sin < 1e-12
    helper = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    axis = np.where(flip[:, None], np.cross(a, helper), axis)
    axis = normalize(axis)
    angle = np.where(flip, np.where(cos > 0, 0.0, np.pi), np.arctan2(sin, cos))
    return axis_angle_to_matrix(axis, angle)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (rad) about unit ``axis``. Shape: (N, 3), (N,) -> (N, 3, 3)."""
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)
