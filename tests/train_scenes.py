"""Analytic test geometry for the training tests: what a pinhole camera sees of a plane.

Pure numpy float64, independent of geoprep.train: a pixel (u, v) looks along the ray
r = K^-1 [u, v, 1] (z = 1), which meets the plane {X : n.X = c} at depth Z = c / (n.r).
"""

from __future__ import annotations

import numpy as np

FX, FY, CX, CY = 90.0, 92.0, 63.5, 20.0
"""Intrinsics of a small KITTI-like camera at 48 x 128 pixels (about KITTI's f/w)."""
BASELINE = 0.54
"""KITTI's stereo baseline (m)."""


def intrinsics() -> np.ndarray:
    """(3, 3) K of the test camera."""
    return np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


def rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) rays K^-1 [u, v, 1] of every pixel centre (z = 1)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    return pix @ np.linalg.inv(K).T


def plane_depth(K: np.ndarray, height: int, width: int, normal: np.ndarray, offset: float,
                max_depth: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the plane n.X = offset (offset > 0) at every pixel, and where it is seen.

    Returns (H, W) depth (m, 1.0 where unseen) and (H, W) bool, seen in front within
    ``max_depth``.
    """
    facing = rays(K, height, width) @ normal
    with np.errstate(divide="ignore"):
        depth = offset / facing
    seen = (facing > 1e-9) & (depth < max_depth)
    return np.where(seen, depth, 1.0), seen


def depth_to_disparity(depth: np.ndarray, K: np.ndarray, baseline: float = BASELINE) -> np.ndarray:
    """Disparity as a fraction of width, f_x b / (Z w), of an (H, W) depth map."""
    return K[0, 0] * baseline / (depth * depth.shape[1])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
