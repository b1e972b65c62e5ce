"""The projection core: pixel convention, nearest-wins, depth kinds, deskew maths."""

import numpy as np
import pytest
from scipy.linalg import expm

from geoprep.geometry.deskew import capture_offsets, deskew, displacement_bound, series_order
from geoprep.geometry.projection import (
    border_planes,
    frustum_mask,
    nearest_per_pixel,
    sparse_depth,
)
from geoprep.io.depth_png import depth_to_uint16, encode_depth_png, read_depth_png

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
T_CAM_VELO = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
SIZE = (64, 48)
PLANES = border_planes(T_CAM_VELO, K, SIZE)


def _velo(cam_points):
    """Camera-frame points -> Velodyne frame for T_CAM_VELO (x fwd, y left, z up)."""
    cam = np.asarray(cam_points, dtype=np.float64)
    return np.c_[cam[:, 2], -cam[:, 0], -cam[:, 1]]


def test_pixel_is_round_u_v_zero_based():
    # u = 32 + 100 x / z: x/z = 0.104 -> u = 42.4 -> 42; x/z = 0.106 -> 42.6 -> 43
    points = _velo([[1.04, 0.0, 10.0], [2.12, 0.51, 20.0]])
    depth = sparse_depth(points, T_CAM_VELO, K, SIZE)
    assert depth[24, 42] == pytest.approx(10.0)
    assert depth[int(np.floor(24 + 100 * 0.51 / 20 + 0.5)), 43] == pytest.approx(20.0)
    assert np.count_nonzero(depth) == 2


def test_nearest_point_wins_whatever_the_order():
    ray = np.array([0.05, -0.02, 1.0])
    points = _velo(np.stack([ray * z for z in (30.0, 5.0, 12.0, 5.5)]))
    for order in ([0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2]):
        depth = sparse_depth(points[order], T_CAM_VELO, K, SIZE)
        assert np.count_nonzero(depth) == 1 and depth.max() == pytest.approx(5.0)


def test_min_depth_is_a_camera_z_test():
    T = T_CAM_VELO.copy()
    T[2, 3] = -1.0  # the camera sits 1 m ahead of the Velodyne: z_cam = x_velo - 1
    points = _velo([[0.0, 0.0, 1.5], [0.0, 0.0, 6.0]])  # x_velo 1.5 and 6.0
    depth = sparse_depth(points, T, K, SIZE, min_depth=1.0)
    assert np.count_nonzero(depth) == 1 and depth.max() == pytest.approx(5.0)


def test_nearest_per_pixel_matches_minimum_at():
    rng = np.random.default_rng(0)
    pixel, depth = rng.integers(0, 200, 5000), rng.uniform(0.5, 80, 5000).astype(np.float32)
    ref = np.full(200, np.inf, dtype=np.float32)
    np.minimum.at(ref, pixel, depth)
    ref[np.isinf(ref)] = 0
    np.testing.assert_array_equal(nearest_per_pixel(pixel, depth, (10, 20)).ravel(), ref)


def test_depth_png_round_trip(tmp_path):
    depth = np.zeros((5, 7), dtype=np.float32)
    depth[1, 2], depth[3, 4], depth[4, 6] = 12.3456, 0.004, 300.0
    path = tmp_path / "d.png"
    path.write_bytes(encode_depth_png(depth))
    back = read_depth_png(path)
    np.testing.assert_array_equal(depth_to_uint16(back), depth_to_uint16(depth))
    assert back[1, 2] == pytest.approx(12.3456, abs=1 / 512) and back[3, 4] == 1 / 256
    assert back[4, 6] == pytest.approx(65535 / 256) and back[0, 0] == 0


def test_deskew_is_the_se3_exponential():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(40, 3)) * 30
    dt = rng.uniform(-0.052, 0.052, 40)
    omega, v = np.array([0.2, -0.1, 0.9]), np.array([20.0, 0.5, -0.3])
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]
    xi[:3, 3] = v
    expected = [(expm(xi * t) @ np.r_[p, 1])[:3] for p, t in zip(points, dt)]
    np.testing.assert_allclose(deskew(points, dt, omega, v, chunk=7), expected, atol=1e-6)
    moved = np.linalg.norm(deskew(points, dt, omega, v) - points, axis=1)
    assert moved.max() <= displacement_bound(0.104, omega, v, max_range=np.linalg.norm(
        points, axis=1).max())


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.3, 1.0])
def test_deskew_picks_the_order_its_tolerance_needs(rate):
    """Fewer series terms for slower turns (1 for a pure translation), each within
    1e-7 m of the SE(3) exponential at 130 m; and a point moves the same in any subset
    of a scan (build-shards compensates a frame's scan once for both cameras)."""
    rng = np.random.default_rng(3)
    points = rng.normal(size=(9000, 3))
    points *= 130 / np.linalg.norm(points, axis=1, keepdims=True)
    dt = rng.uniform(-0.052, 0.052, len(points))
    omega, v = rate * np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97]), \
        np.array([25.0, 0.4, -0.2])
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]
    xi[:3, 3] = v
    expected = np.array([(expm(xi * t) @ np.r_[p, 1])[:3] for p, t in zip(points[:300], dt)])
    moved = deskew(points, dt, omega, v)
    np.testing.assert_allclose(moved[:300], expected, atol=1e-7 + 1e-13)
    orders = [series_order(0.052, omega * s, v) for s in (0.0, 0.5, 1.0)]
    assert orders[0] == 1 and orders == sorted(orders)
    subset = np.sort(rng.choice(len(points), 3001, replace=False))
    np.testing.assert_array_equal(deskew(points[subset], dt[subset], omega, v, chunk=1000),
                                  moved[subset])


def test_capture_offsets_follow_the_clockwise_convention():
    T = 0.1
    points = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [-1.0, 1e-9, 0],
                       [-1.0, -1e-9, 0]])
    np.testing.assert_allclose(capture_offsets(points, T), [0, -T / 4, T / 4, -T / 2, T / 2],
                               atol=1e-7)


def test_frustum_mask_keeps_exactly_what_can_reach_the_image():
    rng = np.random.default_rng(2)
    points = rng.uniform([-20, -40, -5], [60, 40, 5], (20000, 3)).astype(np.float32)
    exact = sparse_depth(points, T_CAM_VELO, K, SIZE) > 0
    inside = frustum_mask(points, PLANES, 0.0)
    kept = sparse_depth(points[inside], T_CAM_VELO, K, SIZE) > 0
    np.testing.assert_array_equal(kept, exact)
    assert inside.sum() < 0.2 * len(points)
    wider = frustum_mask(points, PLANES, 2.0)
    assert wider.sum() > inside.sum() and not (inside & ~wider).any()
    # a scan's (N, 4) rows with reflectance, and float64 points, select the same points
    scan = np.c_[points, rng.uniform(size=len(points))].astype(np.float32)
    np.testing.assert_array_equal(frustum_mask(scan, PLANES, 2.0), wider)
    np.testing.assert_array_equal(
        frustum_mask(points.astype(np.float64), PLANES, 2.0), wider)
