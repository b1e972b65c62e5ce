"""load_velodyne's checks: the min/max shortcut accepts only scans the per-point checks
accept, and every bad value still gets the per-point error naming it."""

from __future__ import annotations

import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.velodyne import MAX_POINT_RANGE_M, load_velodyne


def _scan(tmp_path, points) -> str:
    path = tmp_path / "0000000000.bin"
    np.asarray(points, dtype="<f4").tofile(path)
    return str(path)


def _points() -> np.ndarray:
    rng = np.random.default_rng(0)
    points = rng.uniform(-80, 80, (1000, 4)).astype(np.float32)
    points[:, 3] = rng.uniform(0, 1, 1000)
    return points


def test_a_sound_scan_reads_back_exactly(tmp_path):
    points = _points()
    np.testing.assert_array_equal(load_velodyne(_scan(tmp_path, points)), points)


@pytest.mark.parametrize("value", [150.0, -200.0, 255.0])
def test_a_far_coordinate_within_range_is_accepted(tmp_path, value):
    """Past the shortcut's bound on one axis, but within range: the per-point check
    decides, and keeps it (as do a reflectance above the bound)."""
    points = _points()
    points[7, :3] = (value, 0.0, 0.0)
    points[8, 3] = 1000.0
    np.testing.assert_array_equal(load_velodyne(_scan(tmp_path, points)), points)


@pytest.mark.parametrize("column, value, message", [
    (0, np.nan, "non-finite values \\(point 7\\)"), (3, np.nan, "non-finite values \\(point 7\\)"),
    (2, np.inf, "non-finite values \\(point 7\\)"),
    (1, -np.inf, "non-finite values \\(point 7\\)"),
    (0, 300.0, "point 7 is 3[0-9][0-9] m away, beyond 255.996 m"),
])
def test_a_bad_value_is_named(tmp_path, column, value, message):
    points = _points()
    points[7, column] = value
    with pytest.raises(GeoprepError, match=message):
        load_velodyne(_scan(tmp_path, points))


def test_a_point_just_past_range_on_a_diagonal_is_refused(tmp_path):
    points = _points()
    points[7, :3] = np.full(3, (MAX_POINT_RANGE_M + 0.01) / np.sqrt(3.0))
    with pytest.raises(GeoprepError, match="point 7 is 256 m away"):
        load_velodyne(_scan(tmp_path, points))
