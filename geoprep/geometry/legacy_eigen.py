"""The historical Eigen-split ground truth, exactly as monodepth2's ``export_gt_depth.py``
computes it (``kitti_utils.generate_depth_map(calib_dir, velo, cam, vel_depth=True)``),
the maps behind the published KITTI Eigen numbers.

Its steps, each of which changes pixels against geoprep's default maps:

1. ``P = P_rect_0N [R_rect_00 | 0; 0 1] [R T; 0 1]`` (velodyne -> image), in float64;
2. keep the points with LiDAR x >= 0 (no camera-z test: a point just in front of the
   LiDAR but behind the camera plane projects through the centre, mirrored);
3. depth = the point's LiDAR x, not its camera z; no motion compensation;
4. column = round(u) - 1, row = round(v) - 1 (numpy rounding, half to even), kept where
   0 <= column < W and 0 <= row < H: the map is shifted one pixel up and left against
   KITTI's own ``velodyne_raw``;
5. every point written in scan order, so the last one of a pixel stays; then, for each
   index ``row (W - 1) + column - 1`` shared by several points (monodepth2's ``sub2ind``,
   which also pairs the last column of a row with the first of the next), the pixel of
   the first such point gets the smallest depth of all of them;
6. negative depths set to 0.
"""

from __future__ import annotations

import numpy as np

from geoprep.geometry.projection import scatter


def legacy_projection(P_rect: np.ndarray, R_rect_00: np.ndarray, T_cam0unrect_velo: np.ndarray
                      ) -> np.ndarray:
    """Velodyne -> image matrix of step 1, multiplied in the reference's order.

    Shape: (3, 4), (3, 3), (4, 4) -> (3, 4) float64.
    """
    R = np.eye(4)
    R[:3, :3] = R_rect_00
    return (np.asarray(P_rect, dtype=np.float64) @ R) @ np.asarray(T_cam0unrect_velo, dtype=np.float64)


def _runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stable order of ``keys`` and the start of each run of equal keys in it."""
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
    return order, starts


def legacy_eigen_points(points_velo: np.ndarray, P_velo_image: np.ndarray, size: tuple[int, int]
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of :func:`legacy_eigen_depth` that hold a depth, without the dense map.

    Shape: (N, >=3) Velodyne points, (3, 4), (width, height) -> (P,) int64 ascending
    flat row-major pixel indices and (P,) float32 depths (LiDAR x, metres).
    """
    points_velo = np.asarray(points_velo)
    if points_velo.ndim != 2 or points_velo.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {points_velo.shape}")
    width, height = size
    front = points_velo[points_velo[:, 0] >= 0]
    homogeneous = np.ones((front.shape[0], 4))
    homogeneous[:, :3] = front[:, :3]
    q = homogeneous @ np.asarray(P_velo_image, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):  # z = 0: nan/inf, dropped below
        col = np.round(q[:, 0] / q[:, 2]) - 1
        row = np.round(q[:, 1] / q[:, 2]) - 1
    inside = (col >= 0) & (row >= 0) & (col < width) & (row < height)
    col, row = col[inside].astype(np.int64), row[inside].astype(np.int64)
    depth = front[inside, 0].astype(np.float64)
    out = np.zeros(width * height)
    if depth.size:
        pixel = row * width + col
        order, starts = _runs(pixel)  # the last point of each pixel's run stays
        ends = np.r_[starts[1:], order.size] - 1
        out[pixel[order[ends]]] = depth[order[ends]]
        order, starts = _runs(row * (width - 1) + col - 1)
        counts = np.diff(np.r_[starts, order.size])
        shared = counts > 1
        first = order[starts[shared]]  # stable sort: the earliest point of the run
        out[pixel[first]] = np.minimum.reduceat(depth[order], starts)[shared]
    out[out < 0] = 0
    kept = np.flatnonzero(out)
    return kept, out[kept].astype(np.float32)


def legacy_eigen_depth(points_velo: np.ndarray, P_velo_image: np.ndarray, size: tuple[int, int]
                       ) -> np.ndarray:
    """monodepth2's Eigen ground truth of one scan (module docstring), at native size.

    Shape: (N, >=3) Velodyne points -> (height, width) float32 metres, 0 = no point.
    """
    return scatter(*legacy_eigen_points(points_velo, P_velo_image, size), (size[1], size[0]))
