"""Velodyne scans: ``velodyne_points/data/<frame>.bin``, float32 (x, y, z, reflectance)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.depth_png import MAX_DEPTH


MAX_POINT_RANGE_M = MAX_DEPTH
"""Farthest point accepted (255.996 m, the most a KITTI depth PNG holds; the HDL-64E
reaches 120 m): a farther one is corrupt data, refused rather than clipped."""
_SAFE_VALUE = 0.999 * MAX_POINT_RANGE_M / np.sqrt(3.0)
"""Where every value of a scan lies within +-this (m), each point is finite and within
:data:`MAX_POINT_RANGE_M` (with a margin for float32 rounding of the squared range)."""


def load_velodyne(path: str | Path) -> np.ndarray:
    """Load one scan.

    Returns:
        (N, 4) float32: x, y, z (m, Velodyne frame: x forward, y left, z up), reflectance.

    Raises:
        GeoprepError: missing file, size not a multiple of 16 bytes, empty, non-finite
            values, or a point farther than :data:`MAX_POINT_RANGE_M` (names the point).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            raw = np.fromfile(f, dtype="<f4")
    except FileNotFoundError:
        raise GeoprepError("Velodyne scan missing", path) from None
    except OSError as exc:
        raise GeoprepError(f"Velodyne scan unreadable: {exc.strerror}", path) from None
    if size == 0:
        raise GeoprepError("Velodyne scan is empty", path)
    if size % 16 or raw.size * 4 != size:
        raise GeoprepError(f"size {size} bytes is not a multiple of 16 "
                           "(float32 x, y, z, reflectance)", path)
    points = raw.reshape(-1, 4)
    # the scan's min and max (a NaN propagates into both) vouch for every point in 0.07
    # ms; the per-point checks below, which name the bad point, took ~2.4 ms
    if -_SAFE_VALUE <= raw.min() and raw.max() <= _SAFE_VALUE:
        return points
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise GeoprepError(f"Velodyne scan has non-finite values (point "
                           f"{int(np.argmin(finite))})", path)
    far = np.einsum("ij,ij->i", points[:, :3], points[:, :3]) > MAX_POINT_RANGE_M ** 2
    if far.any():
        i = int(np.argmax(far))
        raise GeoprepError(f"point {i} is {float(np.linalg.norm(points[i, :3].astype(np.float64))):.3g} m away, "
                           f"beyond {MAX_POINT_RANGE_M:.3f} m (corrupt scan)", path)
    return points
