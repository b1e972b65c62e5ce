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


def rotate_minimal(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``v`` by the smallest rotation taking the direction of ``a`` onto that of ``b``.

    Rodrigues' formula about ``k = a_hat x b_hat`` applied to vectors:
    ``R v = c v + k x v + k (k . v) / (1 + c)`` with ``c = a_hat . b_hat``; (near-)
    antiparallel pairs rotate by pi about an axis orthogonal to ``a``.
    Shape: (N, 3), (N, 3), (N, 3) or (3,) -> (N, 3).
    """
    a = normalize(_check_vectors(a, "a"))
    b = normalize(_check_vectors(b, "b"))
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), a.shape)
    c = np.einsum("ij,ij->i", a, b)
    flip = c < -1 + 1e-12
    if flip.any():  # rotate by pi about a unit axis n orthogonal to a: 2 n (n . v) - v
        helper = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        n = normalize(cross(a, helper))
        half_turn = 2 * n * np.einsum("ij,ij->i", n, v)[:, None] - v
    k = cross(a, b)
    rotated = (c[:, None] * v + cross(k, v)
               + k * (np.einsum("ij,ij->i", k, v) / np.where(flip, 1.0, 1.0 + c))[:, None])
    return np.where(flip[:, None], half_turn, rotated) if flip.any() else rotated
