"""geoprep depth against synthetic drives whose depth, labels and capture are known."""

import cv2
import numpy as np
import pytest
from scipy.ndimage import maximum_filter, minimum_filter

from geoprep.geometry.projection import project_to_pixels, sparse_depth
from geoprep.geometry.projection import border_planes, frustum_mask
from geoprep.geometry.scan_depth import compensate, near_views, scan_depth, scan_depths_points
from geoprep.geometry.deskew import displacement_bound
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.scan_motion import drive_motion
from geoprep.kitti.velodyne import load_velodyne
from geoprep.stages.synth import run_synth
from geoprep.synth.lidar import beam_directions

SIZE = (640, 192)
FRAMES = 3
CARS = (13, 14, 15)


def _drive(tmp_path_factory, lidar):
    root = tmp_path_factory.mktemp(lidar) / "raw"
    summary = run_synth(root, frames=FRAMES, size=SIZE, seed=5, lidar=lidar, progress=False)
    (drive,) = find_drives(root)
    return summary, drive, load_calibration(drive.date_dir)


@pytest.fixture(scope="module")
def instant(tmp_path_factory):
    return _drive(tmp_path_factory, "instant")


@pytest.fixture(scope="module")
def rolling(tmp_path_factory):
    return _drive(tmp_path_factory, "rolling")


def _truth(summary, kind, frame, camera=2):
    folder = summary.truth_dir / f"{kind}_0{camera}"
    if kind == "labels":
        return cv2.imread(str(folder / f"{frame:010d}.png"), cv2.IMREAD_UNCHANGED)
    return np.load(folder / f"{frame:010d}.npy", allow_pickle=False)


@pytest.mark.parametrize("camera", [2, 3])
def test_every_pixel_matches_the_analytic_depth_within_pixel_rounding(instant, camera):
    """A point lands at (round(u), round(v)), within half a pixel of the pixel centre, so
    its depth lies within the dense truth's range over the 3x3 neighbourhood (bound: that
    range +-0.2%, for float32 and curved corners), except where the camera cannot see the
    point (LiDAR-camera parallax behind an edge): then it is farther, never nearer.
    On smooth surfaces 1/depth is linear in (u, v), so bilinear 1/depth at the point's
    exact subpixel position gives its depth to float precision."""
    summary, drive, calib = instant
    cam = calib.camera(camera)
    for frame in range(FRAMES):
        scan = load_velodyne(drive.sensor_file("velodyne_points", frame))
        depth = scan_depth(scan, cam)
        truth = _truth(summary, "depth", frame, camera)
        rows, cols = np.nonzero(depth[1:-1, 1:-1])  # centres all around: no border pixels
        rows, cols = rows + 1, cols + 1
        assert rows.size > 2000
        lo = minimum_filter(truth, size=3)[rows, cols]
        hi = maximum_filter(truth, size=3)[rows, cols]
        z = depth[rows, cols]
        tol = 2e-3 * hi + 1e-3
        within = (z >= lo - tol) & (z <= hi + tol)
        assert within.mean() > 0.97
        assert np.all(z[~within] > hi[~within])  # hidden from the camera: farther only
        smooth = (hi - lo) < 0.02 * hi
        assert np.median(np.abs(z - truth[rows, cols])[smooth]) < 0.01
        # exact check at the subpixel positions, away from edges
        keep, r, c, zc = project_to_pixels(scan, cam.T_cam_velo, cam.K, cam.S_rect)
        X = scan[keep, :3].astype(np.float64) @ cam.T_cam_velo[:3, :3].T + cam.T_cam_velo[:3, 3]
        uv = (X @ cam.K.T)[:, :2] / X[:, 2:]
        u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inner = (u0 >= 1) & (u0 < SIZE[0] - 2) & (v0 >= 1) & (v0 < SIZE[1] - 2)
        u0, v0, uv, Z = u0[inner], v0[inner], uv[inner], X[inner, 2]
        patch = np.stack([truth[v0, u0], truth[v0, u0 + 1], truth[v0 + 1, u0],
                          truth[v0 + 1, u0 + 1]])
        with np.errstate(divide="ignore"):
            inv_patch = 1.0 / patch.astype(np.float64)
        # one plane under the four centres: 1/depth is affine in (u, v) there
        flat = (patch > 0).all(0) & (np.abs(inv_patch[0] + inv_patch[3] - inv_patch[1]
                                            - inv_patch[2]) < 1e-6 * inv_patch[0])
        fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
        inv = ((1 - fu) * (1 - fv) / patch[0] + fu * (1 - fv) / patch[1]
               + (1 - fu) * fv / patch[2] + fu * fv / patch[3])
        assert flat.sum() > 1000
        relative = np.abs(1 / inv[flat] - Z[flat]) / Z[flat]
        assert np.median(relative) < 1e-6 and (relative < 1e-4).mean() > 0.97


def test_density_is_what_the_beam_pattern_predicts(instant):
    """One valid pixel per returned ray whose direction falls in the image (the beam
    pattern at infinity), less rays sharing a pixel and parallax."""
    _, drive, calib = instant
    cam = calib.camera(2)
    scan = load_velodyne(drive.sensor_file("velodyne_points", 1))
    at_infinity = scan[:, :3] / np.linalg.norm(scan[:, :3], axis=1, keepdims=True) * 1e5
    predicted = project_to_pixels(at_infinity, cam.T_cam_velo, cam.K, cam.S_rect)[0].size
    rays_in_view = project_to_pixels(beam_directions() * 1e5, cam.T_cam_velo, cam.K,
                                     cam.S_rect)[0].size
    valid = np.count_nonzero(scan_depth(scan, cam))
    assert predicted <= rays_in_view
    assert 0.9 * predicted < valid <= 1.02 * predicted


def test_points_behind_vehicles_never_win(instant):
    """Projected into a quarter-resolution camera, vehicle and background points share
    pixels at vehicle edges; the vehicle (nearer) point always wins."""
    summary, drive, calib = instant
    cam = calib.camera(2)
    K = cam.K.copy()
    K[:2] /= 4
    size = (SIZE[0] // 4, SIZE[1] // 4)
    labels_velo = np.load(summary.truth_dir / "velodyne_labels" / f"{1:010d}.npy")
    scan = load_velodyne(drive.sensor_file("velodyne_points", 1))
    keep, rows, cols, z = project_to_pixels(scan, cam.T_cam_velo, K, size)
    pixel = rows * size[0] + cols
    depth = sparse_depth(scan, cam.T_cam_velo, K, size).ravel()
    on_car = np.isin(labels_velo[keep], CARS)
    contested = np.intersect1d(pixel[on_car], pixel[~on_car & (z > 1.0)])
    contested = [p for p in contested
                 if z[~on_car & (pixel == p)].min() > z[on_car & (pixel == p)].min() + 1.0]
    assert len(contested) > 5  # background points do fall on vehicle pixels
    for p in contested:
        assert depth[p] == z[on_car & (pixel == p)].min()


def test_deskew_recovers_the_rolling_truth(rolling):
    summary, drive, calib = rolling
    motions = drive_motion(drive, True)
    cam = calib.camera(2)
    for frame in range(FRAMES):
        scan = load_velodyne(drive.sensor_file("velodyne_points", frame))
        truth = np.load(summary.truth_dir / "velodyne_deskewed" / f"{frame:010d}.npy")
        motion = motions.motion(frame, calib)
        error = np.linalg.norm(compensate(scan, motion) - truth, axis=1)
        raw_error = np.linalg.norm(scan[:, :3] - truth, axis=1)
        assert np.percentile(raw_error, 99) > 0.2  # the skew is real ...
        # ... and removed, up to the constant-twist model over ~0.1 s of accelerating,
        # curving motion (mm)
        # (0.5 a dt^2 = 4 mm at 3 m/s^2 over half a spin)
        assert np.median(error) < 0.002 and np.percentile(error, 99.9) < 0.01
        assert error.max() < 0.02
        ours = scan_depth(scan, cam, motion)
        ideal = sparse_depth(truth, cam.T_cam_velo, cam.K, cam.S_rect)
        same = (ours > 0) & (ideal > 0)
        assert same.sum() > 0.97 * np.count_nonzero(ideal)
        assert np.abs(ours[same] - ideal[same]).max() < 0.02
        dense = _truth(summary, "depth", frame)
        lo, hi = minimum_filter(dense, size=3), maximum_filter(dense, size=3)

        def nearer_than_visible(depth):
            """Fraction of inner pixels whose point is in front of what the camera sees:
            impossible for a correctly placed point (hidden ones are only farther)."""
            rows, cols = np.nonzero(depth[1:-1, 1:-1])
            rows, cols = rows + 1, cols + 1
            z = depth[rows, cols]
            return (z < lo[rows, cols] - 0.01 - 1e-3 * z).mean()

        assert nearer_than_visible(ours) < 1e-3
        assert nearer_than_visible(scan_depth(scan, cam, None)) > 3 * max(
            nearer_than_visible(ours), 1e-3)


def test_a_stereo_pair_compensated_once_gets_each_cameras_own_depth(rolling):
    """``scan_depths_points`` of both cameras (what build-shards and geoprep depth run
    per scan) equals each camera projected alone, bit for bit, and its one-pass union
    of the two view pyramids holds both cameras' points and not many more."""
    _, drive, calib = rolling
    motions = drive_motion(drive, True)
    cameras = (calib.camera(2), calib.camera(3))
    for frame in range(FRAMES):
        scan = load_velodyne(drive.sensor_file("velodyne_points", frame))
        motion = motions.motion(frame, calib)
        pair = scan_depths_points(scan, cameras, motion)
        for camera, (pixel, depth) in zip(cameras, pair):
            alone_pixel, alone_depth = scan_depths_points(scan, (camera,), motion)[0]
            np.testing.assert_array_equal(pixel, alone_pixel)
            np.testing.assert_array_equal(depth, alone_depth)
        margin = displacement_bound(motion.spin_period, motion.omega, motion.velocity)
        each = [frustum_mask(scan, border_planes(c.T_cam_velo, c.K, c.S_rect), margin)
                for c in cameras]
        union = near_views(scan, cameras, margin)
        assert not ((each[0] | each[1]) & ~union).any()
        assert union.sum() < 1.1 * (each[0] | each[1]).sum()
