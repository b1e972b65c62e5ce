"""Velodyne points -> sparse depth map of a rectified camera (KITTI's projected depth).

A point X (Velodyne frame) lands in rectified camera N at ``P_rect_0N R_rect_00
T_cam0_velo X``; geoprep composes this as ``K (T_camN_velo X)``, which is exact (see
``geoprep.kitti.calib``). Conventions, measured against KITTI's own projected PNGs:

- pixel index (0-based) = (round(u), round(v)), rounding half up;
- points with camera z below ``min_depth`` are dropped (a camera-z test, not LiDAR x);
- where several points hit one pixel the nearest (smallest depth) wins.
"""

from __future__ import annotations

import cv2
import numpy as np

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
    q += M[:, 3:]
    z = q[2]
    with np.errstate(divide="ignore", invalid="ignore"):  # z <= 0: dropped below
        u = q[0] / z
        v = q[1] / z
    u += 0.5  # pixel = floor(u + 0.5), in [0, width) iff u + 0.5 in [0, width)
    v += 0.5
    keep = np.flatnonzero((z >= min_depth) & (u >= 0) & (u < width) & (v >= 0) & (v < height))
    return (keep, np.floor(v[keep]).astype(np.int64), np.floor(u[keep]).astype(np.int64),
            z[keep])


def border_planes(T_cam_velo: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The four planes through the camera centre and the image borders (pixel centres
    0..W-1 round from [-0.5, W - 0.5)), in the Velodyne frame.

    Their pyramid lies in front of the camera (opposite border planes sum to a positive
    multiple of z); the projection applies ``min_depth`` after it.

    Shape: (4, 4) rows (n, d), unit normal n: a point p is inside where n.p + d >= 0.
    """
    width, height = size
    K = np.asarray(K, dtype=np.float64)
    e3 = np.array([0.0, 0.0, 1.0])
    normals = np.stack([K[0] + 0.5 * e3, (width - 0.5) * e3 - K[0],
                        K[1] + 0.5 * e3, (height - 0.5) * e3 - K[1]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    T = np.asarray(T_cam_velo, dtype=np.float64)
    # n.(R p + t) = (R^T n).p + n.t
    return np.concatenate([normals @ T[:3, :3], (normals @ T[:3, 3])[:, None]], axis=1)


ALL_FOUR = np.frombuffer(np.ones(4, dtype=np.uint8).tobytes(), dtype=np.uint32)[0]
"""Four true bytes read as one uint32."""


def frustum_mask(points_velo: np.ndarray, planes: np.ndarray, margin: float) -> np.ndarray:
    """Which points lie within ``margin`` (m) of a view pyramid (:func:`border_planes`).

    A point moved by at most ``margin`` can only land in the image if this is true, so
    it selects the points worth motion-compensating. One ``cv2.transform`` of the points
    by the (4, C + 1) matrix of signed distances (SIMD for four output channels: ~2x a
    blocked numpy product at 126k points; a fifth, near plane made it 5x slower), its
    four signs read as one uint32 per point.

    Shape: (N, >=3) Velodyne points, (4, 4) planes -> (N,) bool.
    """
    points_velo = np.asarray(points_velo)
    if points_velo.ndim != 2 or points_velo.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {points_velo.shape}")
    if points_velo.dtype not in (np.float32, np.float64) or points_velo.shape[1] > 4:
        points_velo = points_velo[:, :3].astype(np.float64)
    channels = points_velo.shape[1]
    M = np.zeros((4, channels + 1))  # a scan's reflectance channel weighs 0
    M[:, :3] = planes[:, :3]
    M[:, channels] = planes[:, 3] + margin
    signed = cv2.transform(np.ascontiguousarray(points_velo).reshape(-1, 1, channels), M)
    return (signed >= 0).reshape(-1, 4).view(np.uint32).ravel() == ALL_FOUR


def sparse_depth_points(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                        size: tuple[int, int], min_depth: float = 0.1
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of :func:`sparse_depth` that hold a point, without the dense map.

    Shape: (N, >=3) Velodyne points -> (P,) int64 flat row-major pixel indices,
    ascending and distinct, and (P,) float32 camera-z depths (metres).
    """
    _, rows, cols, z = project_to_pixels(points_velo, T_cam_velo, K, size, min_depth)
    return nearest_points(rows * size[0] + cols, z)


def sparse_depth(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], min_depth: float = 0.1) -> np.ndarray:
    """Sparse depth map of a rectified camera from one scan: camera z (depth along the
    optical axis), nearest point per pixel. (monodepth2's Eigen maps:
    :mod:`geoprep.geometry.legacy_eigen`.)

    Shape: (N, >=3) Velodyne points -> (height, width) float32 metres, 0 = no point.
    """
    pixel, depth = sparse_depth_points(points_velo, T_cam_velo, K, size, min_depth)
    return scatter(pixel, depth, (size[1], size[0]))


def scatter(pixel: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A dense map holding ``values`` at distinct flat ``pixel`` indices, 0 elsewhere.

    Shape: (P,) int, (P,) -> ``shape`` float32.
    """
    out = np.zeros(shape[0] * shape[1], dtype=np.float32)
    out[pixel] = values
    return out.reshape(shape)


def nearest_points(pixel: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per distinct pixel, the point of smallest ``depth``.

    One sort of 64-bit keys ``pixel << 32 | bits(depth)`` (positive float32 bit
    patterns order like the floats), then the first of each pixel's run wins; no
    Python loop and no reliance on the order of repeated fancy assignments.

    Shape: (M,) int pixels, (M,) depths > 0 -> (P,) int64 ascending distinct pixels and
    (P,) float32 winners' depth.
    """
    bits = np.ascontiguousarray(depth, dtype=np.float32).view(np.uint32)
    keys = (np.asarray(pixel).astype(np.int64) << 32) | bits.astype(np.int64)
    keys.sort()
    pix = keys >> 32
    first = np.ones(pix.size, dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], (keys[first] & 0xFFFFFFFF).astype(np.uint32).view(np.float32)


def nearest_per_pixel(pixel: np.ndarray, depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Scatter to flat pixel indices, keeping per pixel the point of smallest ``depth``
    (:func:`nearest_points`).

    Shape: (M,) int pixels, (M,) depths > 0 -> ``shape`` float32 holding the winners'
    depth; 0 = empty.
    """
    return scatter(*nearest_points(pixel, depth), shape)
