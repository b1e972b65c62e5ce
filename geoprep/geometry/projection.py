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
BLAS_CHUNK = 8192
"""Points per block of the thin (R, 3) x (3, N) products. OpenBLAS threads a product
once M N K exceeds 262144; on busy cores the thread hand-off made a whole-scan product
~10x slower (11 ms vs 1 ms for the frustum test of a 126k-point scan), while blocks of
this size stay single-threaded and in cache."""


def thin_product(A: np.ndarray, points: np.ndarray, dtype: type) -> np.ndarray:
    """``A @ points[:, :3].T`` in ``dtype``, computed in blocks of :data:`BLAS_CHUNK`
    points (bit-equal to the whole product: each entry is the same 3-term dot product).

    Shape: (R, 3), (N, >=3) -> (R, N).
    """
    A = np.asarray(A).astype(dtype)
    out = np.empty((A.shape[0], points.shape[0]), dtype=dtype)
    for start in range(0, points.shape[0], BLAS_CHUNK):
        block = points[start:start + BLAS_CHUNK, :3].astype(dtype, copy=False)
        np.matmul(A, block.T, out=out[:, start:start + BLAS_CHUNK])
    return out


def project_to_pixels(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                      size: tuple[int, int], min_depth: float = 0.1
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels hit by the points in front of the camera and inside the image.

    Computed in the points' float precision (float32 for KITTI scans: ~1e-4 px at
    u ~ 1000) on (3, N) rows, which numpy handles far faster than (N, 3) broadcasting,
    the product in blocks (:func:`thin_product`).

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
    q = thin_product(M[:, :3], points_velo, dtype)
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
    signed = thin_product(planes_velo, points_velo, dtype)
    return (signed >= thresholds[:, None].astype(dtype)).all(axis=0)


def sparse_depth_points(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                        size: tuple[int, int], min_depth: float = 0.1,
                        kind: DepthKind = "camera_z") -> tuple[np.ndarray, np.ndarray]:
    """The pixels of :func:`sparse_depth` that hold a point, without the dense map.

    Shape: (N, >=3) Velodyne points -> (P,) int64 flat row-major pixel indices,
    ascending and distinct, and (P,) float32 depths (metres, ``kind`` as there).
    """
    if kind not in ("camera_z", "lidar_x"):
        raise ValueError(f"kind must be 'camera_z' or 'lidar_x', got {kind!r}")
    width = size[0]
    keep, rows, cols, z = project_to_pixels(points_velo, T_cam_velo, K, size, min_depth)
    pixel = rows * width + cols
    if kind == "camera_z":
        return nearest_points(pixel, z)
    return nearest_points(pixel, z, values=np.asarray(points_velo)[keep, 0])


def sparse_depth(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], min_depth: float = 0.1,
                 kind: DepthKind = "camera_z") -> np.ndarray:
    """Sparse depth map of a rectified camera from one scan; nearest point per pixel.

    ``kind``: ``camera_z`` (depth along the camera's optical axis, default) or
    ``lidar_x`` (the historical Eigen ground truth: the point's Velodyne x, as
    monodepth2's ``vel_depth=True``; pixels still go to the point nearest in camera z).

    Shape: (N, >=3) Velodyne points -> (height, width) float32 metres, 0 = no point.
    """
    pixel, depth = sparse_depth_points(points_velo, T_cam_velo, K, size, min_depth, kind)
    return scatter(pixel, depth, (size[1], size[0]))


def scatter(pixel: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A dense map holding ``values`` at distinct flat ``pixel`` indices, 0 elsewhere.

    Shape: (P,) int, (P,) -> ``shape`` float32.
    """
    out = np.zeros(shape[0] * shape[1], dtype=np.float32)
    out[pixel] = values
    return out.reshape(shape)


def nearest_points(pixel: np.ndarray, depth: np.ndarray, values: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per distinct pixel, the point of smallest ``depth``.

    One sort of 64-bit keys ``pixel << 32 | bits(depth)`` (positive float32 bit
    patterns order like the floats), then the first of each pixel's run wins; no
    Python loop and no reliance on the order of repeated fancy assignments.

    Shape: (M,) int pixels, (M,) depths > 0 -> (P,) int64 ascending distinct pixels and
    (P,) float32 winners' depth, or their ``values`` (M,) if given.
    """
    bits = np.ascontiguousarray(depth, dtype=np.float32).view(np.uint32)
    keys = (np.asarray(pixel).astype(np.int64) << 32) | bits.astype(np.int64)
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
        won = (winner_keys[first] & 0xFFFFFFFF).astype(np.uint32).view(np.float32)
    else:
        won = np.asarray(values, dtype=np.float32)[order[first]]
    return pix[first], won


def nearest_per_pixel(pixel: np.ndarray, depth: np.ndarray, shape: tuple[int, int],
                      values: np.ndarray | None = None) -> np.ndarray:
    """Scatter to flat pixel indices, keeping per pixel the point of smallest ``depth``
    (:func:`nearest_points`).

    Shape: (M,) int pixels, (M,) depths > 0 -> ``shape`` float32 holding the winners'
    depth, or their ``values`` (M,) if given; 0 = empty.
    """
    return scatter(*nearest_points(pixel, depth, values), shape)
