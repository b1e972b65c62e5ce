"""Velodyne scans: ``velodyne_points/data/<frame>.bin``, float32 (x, y, z, reflectance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError


def load_velodyne(path: str | Path) -> np.ndarray:
    """Load one scan.

    Returns:
        (N, 4) float32: x, y, z (m, Velodyne frame: x forward, y left, z up), reflectance.

    Raises:
        GeoprepError: missing file, size not a multiple of 16 bytes, empty, or non-finite.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except FileNotFoundError:
        raise GeoprepError("Velodyne scan missing", path) from None
    if raw.size == 0:
        raise GeoprepError("Velodyne scan is empty", path)
    if raw.size % 4:
        raise GeoprepError(f"size {raw.size * 4} bytes is not a multiple of 16 "
                           "(float32 x, y, z, reflectance)", path)
    points = raw.reshape(-1, 4)
    if not np.isfinite(points).all():
        raise GeoprepError("Velodyne scan has non-finite values", path)
    return points
