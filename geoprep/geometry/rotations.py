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
    return v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product (cheaper than ``np.cross`` for (N, 3)). Shape: (N, 3) x2 -> (N, 3)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) between corresponding vectors, accurate near 0 (atan2 form).

    Shape: (N, 3), (N, 3) -> (N,).
    """
    a, b = _check_vectors(a, "a"), _check_vectors(b, "b")
    c = cross(a, b)
    return np.degrees(np.arctan2(np.sqrt(np.einsum("ij,ij->i", c, c)), np.einsum("ij,ij->i", a, b)))


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the directions of ``a`` onto those of ``b``.

    Rodrigues' formula about ``k = a_hat x b_hat``: ``R = c I + [k]x + k k^T / (1 + c)``
    with ``c = a_hat . b_hat``; (near-)antiparallel pairs rotate by pi about an axis
    orthogonal to ``a``. Shape: (N, 3), (N, 3) -> (N, 3, 3) with ``R @ a_hat = b_hat``.
    """
    a = normalize(_check_vectors(a, "a"))
    b = normalize(_check_vectors(b, "b"))
    k = cross(a, b)
    c = np.einsum("ij,ij->i", a, b)
    x, y, z = k[:, 0], k[:, 1], k[:, 2]
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    flip = c < -1 + 1e-12
    scale = 1.0 / np.where(flip, 1.0, 1.0 + c)
    R = c[:, None, None] * np.eye(3) + skew + scale[:, None, None] * k[:, :, None] * k[:, None, :]
    if flip.any():
        helper = np.where(np.abs(a[flip, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        R[flip] = axis_angle_to_matrix(normalize(cross(a[flip], helper)),
                                       np.full(int(flip.sum()), np.pi))
    return R


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (rad) about unit ``axis``. Shape: (N, 3), (N,) -> (N, 3, 3)."""
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)
