"""Velodyne points -> sparse depth map of a rectified camera (KITTI's projected depth).

A point X (Velodyne frame) lands in rectified camera N at ``P_rect_0N R_rect_00
T_cam0_velo X``; geoprep composes this as ``K (T_camN_velo X)``, which is exact (see
``geoprep.kitti.calib``). Conventions, measured against KITTI's own projected PNGs:

- pixel index (0-based) = (round(u), round(v)), rounding half up;
- points with camera z below ``min_depth`` are dropped (a camera-z test, not LiDAR x);
- where several points hit one pixel the nearest (smallest depth) wins.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

DepthKind = Literal["camera_z", "lidar_x"]


def project_to_pixels(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                      size: tuple[int, int], min_depth: float = 0.1
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels hit by the points in front of the camera and inside the image.

    Computed in the points' float precision (float32 for KITTI scans: ~1e-4 px at
    u ~ 1000) on (3, N) rows, which numpy handles far faster than (N, 3) broadcasting.

    Args:
        points_velo: (N, >=3) points in the Velodyne frame (extra columns ignored).
        T_cam_velo: (4, 4) Velodyne -> rectified camera.
        K: (3, 3) rectified intrinsics. size: (width, height) in pixels.
        min_depth: points with camera z below this (m) are dropped.

    Returns:
        keep (M,) int64 indices of the kept points, rows (M,) and cols (M,) int64
        pixels, and their camera z (M,) in metres.
    """
    points_velo = np.asarray(points_velo)
    if points_velo.ndim != 2 or points_velo.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {points_velo.shape}")
    width, height = size
    dtype = np.float32 if points_velo.dtype == np.float32 else np.float64
    M = (np.asarray(K, dtype=np.float64) @ np.asarray(T_cam_velo, dtype=np.float64)[:3])
    M = M.astype(dtype)
    q = M[:, :3] @ points_velo[:, :3].astype(dtype, copy=False).T
    z = q[2] + M[2, 3]
    keep = np.flatnonzero(z >= min_depth)
    z = z[keep]
    cols = np.floor((q[0][keep] + M[0, 3]) / z + 0.5).astype(np.int64)
    rows = np.floor((q[1][keep] + M[1, 3]) / z + 0.5).astype(np.int64)
    inside = np.flatnonzero((cols >= 0) & (cols < width) & (rows >= 0) & (rows < height))
    return keep[inside], rows[inside], cols[inside], z[inside]


def frustum_mask(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], min_depth: float, margin: float) -> np.ndarray:
    """Which points lie within ``margin`` (m) of the camera's view frustum.

    The frustum is bounded by the plane z = ``min_depth`` and the four planes through
    the camera centre and the image borders (pixel centres 0..W-1 round from
    [-0.5, W - 0.5)). A point moved by at most ``margin`` can only land in the image
    if this is true, so it selects the points worth motion-compensating. Computed in
    the points' precision (float32 for scans) on a (5, N) distance block.

    Shape: (N, >=3) Velodyne points -> (N,) bool.
    """
    width, height = size
    K = np.asarray(K, dtype=np.float64)
    e3 = np.array([0.0, 0.0, 1.0])
    normals = np.stack([K[0] + 0.5 * e3, (width - 0.5) * e3 - K[0],
                        K[1] + 0.5 * e3, (height - 0.5) * e3 - K[1], e3])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    T = np.asarray(T_cam_velo, dtype=np.float64)
    points_velo = np.asarray(points_velo)
    dtype = np.float32 if points_velo.dtype == np.float32 else np.float64
    planes_velo = (normals @ T[:3, :3]).astype(dtype)  # n.(R p + t) = (R^T n).p + n.t
    thresholds = -(normals @ T[:3, 3]) + np.array([0, 0, 0, 0, min_depth]) - margin
    signed = planes_velo @ points_velo[:, :3].astype(dtype, copy=False).T
    return (signed >= thresholds[:, None].astype(dtype)).all(axis=0)


def sparse_depth(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], min_depth: float = 0.1,
                 kind: DepthKind = "camera_z") -> np.ndarray:
    """Sparse depth map of a rectified camera from one scan; nearest point per pixel.

    ``kind``: ``camera_z`` (depth along the camera's optical axis, default) or
    ``lidar_x`` (the historical Eigen ground truth: the point's Velodyne x, as
    monodepth2's ``vel_depth=True``; pixels still go to the point nearest in camera z).

    Shape: (N, >=3) Velodyne points -> (height, width) float32 metres, 0 = no point.
    """
    if kind not in ("camera_z", "lidar_x"):
        raise ValueError(f"kind must be 'camera_z' or 'lidar_x', got {kind!r}")
    width, height = size
    keep, rows, cols, z = project_to_pixels(points_velo, T_cam_velo, K, size, min_depth)
    pixel = rows * width + cols
    if kind == "camera_z":
        return nearest_per_pixel(pixel, z, (height, width))
    return nearest_per_pixel(pixel, z, (height, width), values=np.asarray(points_velo)[keep, 0])


def nearest_per_pixel(pixel: np.ndarray, depth: np.ndarray, shape: tuple[int, int],
                      values: np.ndarray | None = None) -> np.ndarray:
    """Scatter to flat pixel indices, keeping per pixel the point of smallest ``depth``.

    One sort of 64-bit keys ``pixel << 32 | bits(depth)`` (positive float32 bit
    patterns order like the floats), then the first of each pixel's run wins; no
    Python loop and no reliance on the order of repeated fancy assignments.

    Shape: (M,) int pixels, (M,) depths > 0 -> ``shape`` float32 holding the winners'
    depth, or their ``values`` (M,) if given; 0 = empty.
    """
    out = np.zeros(shape[0] * shape[1], dtype=np.float32)
    if pixel.size == 0:
        return out.reshape(shape)
    bits = np.ascontiguousarray(depth, dtype=np.float32).view(np.uint32)
    keys = (pixel.astype(np.int64) << 32) | bits.astype(np.int64)
    if values is None:
        keys.sort()
        winner_keys = keys
    else:
        order = np.argsort(keys)
        winner_keys = keys[order]
    pix = winner_keys >> 32
    first = np.ones(pix.size, dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    if values is None:
        out[pix[first]] = (winner_keys[first] & 0xFFFFFFFF).astype(np.uint32).view(np.float32)
    else:
        out[pix[first]] = np.asarray(values, dtype=np.float32)[order[first]]
    return out.reshape(shape)
