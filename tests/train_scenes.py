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


def textured_planes(K: np.ndarray, height: int, width: int, planes: list[tuple[np.ndarray, float]],
                    R_wc: np.ndarray | None = None, t_wc: np.ndarray | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the nearest of several world planes n.X = c from a camera at pose (R_wc, t_wc).

    A pixel's world ray is t_wc + lam R_wc K^-1 [u, v, 1], and lam is its camera-z depth.
    The texture is a smooth function of the world point (periods of metres), so every view
    of a surface agrees. Returns (H, W) depth (m), (H, W, 3) float image in [0, 1] and
    (H, W) int index of the plane seen (-1 where none).
    """
    R_wc = np.eye(3) if R_wc is None else R_wc
    t_wc = np.zeros(3) if t_wc is None else np.asarray(t_wc, dtype=np.float64)
    dirs = rays(K, height, width) @ R_wc.T
    best = np.full((height, width), np.inf)
    which = np.full((height, width), -1)
    for i, (normal, offset) in enumerate(planes):
        facing = dirs @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (offset - normal @ t_wc) / facing
        hit = (np.abs(facing) > 1e-9) & (lam > 1e-6) & (lam < best)
        best = np.where(hit, lam, best)
        which = np.where(hit, i, which)
    depth = np.where(which >= 0, best, 1.0)
    X = t_wc + depth[..., None] * dirs
    phases = np.array([0.0, 2.1, 4.2])
    image = (0.5 + 0.2 * np.sin(3.1 * X[..., :1] + 1.3 * X[..., 2:] + phases)
             + 0.2 * np.sin(2.3 * X[..., 1:2] - 0.7 * X[..., 2:] + 1.7 * X[..., :1] + 2 * phases))
    return depth, np.clip(image, 0.0, 1.0), which


def street(camera_height: float = 1.65, wall_depth: float = 15.0) -> list[tuple[np.ndarray, float]]:
    """A road plane (y = camera_height, y down) and a wall facing the camera at z =
    wall_depth, in the frame of a level camera at the origin."""
    return [(np.array([0.0, 1.0, 0.0]), camera_height), (np.array([0.0, 0.0, 1.0]), wall_depth)]
