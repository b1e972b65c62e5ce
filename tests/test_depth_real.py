"""geoprep depth on the real KITTI sample (6 scans)."""

import hashlib

import numpy as np
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.geometry.scan_depth import ScanMotion, compensate, scan_depth
from geoprep.io.depth_png import depth_to_uint16, read_depth_png
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.oxts import read_oxts
from geoprep.kitti.velodyne import load_velodyne
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.scan_motion import drive_motion, spin_periods
from geoprep.workdir import depth_png_path
from tests.conftest import DATE, DRIVE, copy_sample


def _depth(args):
    result = CliRunner().invoke(app, ["depth", *map(str, args), "-q", "--workers", "1"])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def depth_run(kitti_sample, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("work")
    output = _depth([kitti_sample, "-w", workdir, "--camera", "both", "--preview", "1"])
    return workdir, output


def _map(workdir, camera, frame, legacy=False):
    return read_depth_png(depth_png_path(workdir, DRIVE, camera, frame, legacy))


def test_valid_pixel_counts_are_plausible_and_stable(depth_run):
    workdir, output = depth_run
    counts = np.array([np.count_nonzero(_map(workdir, 2, f)) for f in range(6)])
    assert counts.min() > 19000 and counts.max() < 22000  # ~20,000 at 1242x375
    assert counts.std() / counts.mean() < 0.02
    assert "image_02: valid pixels per map median" in output
    assert _map(workdir, 2, 0).shape == (375, 1242)


def test_png_is_exactly_the_quantised_projection(depth_run, kitti_sample):
    workdir, _ = depth_run
    calib = load_calibration(kitti_sample / DATE)
    (drive,) = find_drives(kitti_sample)
    assert spin_periods(drive)[3] == pytest.approx(0.1033, abs=2e-4)
    motion = drive_motion(drive, True).motion(3, calib)
    scan = load_velodyne(kitti_sample / DATE / DRIVE / "velodyne_points/data/0000000003.bin")
    expected = scan_depth(scan, calib.camera(2), motion)
    written = _map(workdir, 2, 3)
    np.testing.assert_array_equal(depth_to_uint16(written), depth_to_uint16(expected))
    raw = scan_depth(scan, calib.camera(2), None)
    assert not np.array_equal(depth_to_uint16(raw), depth_to_uint16(expected))


def test_camera3_agrees_with_camera2_through_the_baseline(depth_run, kitti_sample):
    """A point at depth Z in image_02 column u appears in image_03 at u - f b / Z."""
    workdir, _ = depth_run
    calib = load_calibration(kitti_sample / DATE)
    fx, baseline = calib.camera(2).K[0, 0], calib.baseline_m
    left, right = _map(workdir, 2, 0), _map(workdir, 3, 0)
    rows, cols = np.nonzero(left)
    z = left[rows, cols]
    target = np.round(cols - fx * baseline / z).astype(int)
    seen = target >= 1
    error = np.full(rows.size, np.inf)
    for shift in (-1, 0, 1):
        other = right[rows, np.clip(target + shift, 0, right.shape[1] - 1)]
        error = np.minimum(error, np.where(other > 0, np.abs(other - z), np.inf))
    assert (error[seen] < 0.05).mean() > 0.75  # the rest: occlusions between the views


def test_legacy_eigen_is_lidar_x_without_compensation(depth_run, kitti_sample):
    workdir, _ = depth_run
    _depth([kitti_sample, "-w", workdir, "--legacy-eigen", "--frames", "0"])
    legacy, modern = _map(workdir, 2, 0, legacy=True), _map(workdir, 2, 0)
    assert np.count_nonzero(legacy) == pytest.approx(np.count_nonzero(modern), rel=0.02)
    both = (legacy > 0) & (modern > 0)
    offset = np.median(legacy[both] - modern[both])
    assert 0.2 < offset < 0.35  # LiDAR x vs camera z: the Velodyne sits ~0.27 m behind


def test_resume_and_force_give_the_same_bytes(kitti_sample, tmp_path):
    first = tmp_path / "a"
    _depth([kitti_sample, "-w", first, "--frames", "0-2"])
    done = depth_png_path(first, DRIVE, 2, 1)
    stamp = done.stat().st_mtime_ns
    output = _depth([kitti_sample, "-w", first])
    assert "wrote 3 frame(s), 3 already done" in output
    assert done.stat().st_mtime_ns == stamp
    fresh = tmp_path / "b"
    _depth([kitti_sample, "-w", fresh, "--workers", "2"])
    for frame in range(6):
        a, b = (depth_png_path(w, DRIVE, 2, frame).read_bytes() for w in (first, fresh))
        assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest()
    changed = CliRunner().invoke(app, ["depth", str(kitti_sample), "-w", str(first), "-q",
                                       "--no-deskew"])
    assert changed.exit_code == 1 and "pass --force" in changed.output
    _depth([kitti_sample, "-w", first, "--no-deskew", "--force"])
    assert depth_png_path(first, DRIVE, 2, 1).stat().st_mtime_ns != stamp


def test_export_eval_npz_keeps_native_sizes_without_pickle(depth_run, kitti_sample, tmp_path):
    workdir, _ = depth_run
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 0000000004 l\n{DATE}/{DRIVE} 0000000002 r\n")
    out = tmp_path / "gt.npz"
    result = CliRunner().invoke(app, ["depth", str(kitti_sample), "-w", str(workdir), "-q",
                                      "--export-eval", str(split), str(out)])
    assert result.exit_code == 0, result.output
    with np.load(out, allow_pickle=False) as data:
        assert list(data["samples"]) == split.read_text().splitlines()
        assert data["depth_00000"].shape == (375, 1242) and data["depth_00000"].dtype == np.float32
        np.testing.assert_array_equal(depth_to_uint16(data["depth_00000"]),
                                      depth_to_uint16(_map(workdir, 2, 4)))
        np.testing.assert_array_equal(depth_to_uint16(data["depth_00001"]),
                                      depth_to_uint16(_map(workdir, 3, 2)))


def test_split_selects_samples_and_reports_missing_ones(kitti_sample, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 0000000001 r\n{DATE}/2011_09_26_drive_0002_sync "
                     "0000000069 l\n")
    output = _depth([kitti_sample, "-w", tmp_path / "w", "--split", split])
    assert "1 split sample(s) have no scan" in output
    assert depth_png_path(tmp_path / "w", DRIVE, 3, 1).exists()
    assert not depth_png_path(tmp_path / "w", DRIVE, 2, 1).exists()


def test_without_oxts_falls_back_to_no_compensation(kitti_sample, tmp_path):
    import shutil

    raw = copy_sample(kitti_sample, tmp_path / "raw", scans=2)
    shutil.rmtree(raw / DATE / DRIVE / "oxts")
    output = _depth([raw, "-w", tmp_path / "w"])
    assert "warning: no motion compensation" in output
    _depth([raw, "-w", tmp_path / "n", "--no-deskew"])
    for frame in (0, 1):
        assert (depth_png_path(tmp_path / "w", DRIVE, 2, frame).read_bytes()
                == depth_png_path(tmp_path / "n", DRIVE, 2, frame).read_bytes())


def test_spin_direction_and_timing_fit_the_real_drive(kitti_sample):
    """Consecutive scans, each deskewed with capture offsets scaled by s and placed in the
    world by the OXTS poses, agree best near s = 1: the clockwise, trigger-at-forward
    convention (s = -1 is the opposite spin, s = 0 no compensation)."""
    from scipy.spatial import cKDTree

    from tests.real_poses import velodyne_world_poses

    calib = load_calibration(kitti_sample / DATE)
    oxts = read_oxts(kitti_sample / DATE / DRIVE)
    poses = velodyne_world_poses(kitti_sample / DATE / DRIVE, calib)
    scans = [load_velodyne(kitti_sample / DATE / DRIVE / f"velodyne_points/data/{f:010d}.bin")
             for f in (2, 3, 4)]
    scans = [s[(np.linalg.norm(s[:, :3], axis=1) > 4) & (np.linalg.norm(s[:, :3], axis=1) < 35)]
             for s in scans]

    def residual(scale):
        world = []
        for frame, scan in zip((2, 3, 4), scans):
            motion = ScanMotion.from_oxts(
                oxts.column("roll")[frame], oxts.column("pitch")[frame],
                oxts.columns("vf", "vl", "vu")[frame], oxts.columns("wx", "wy", "wz")[frame],
                calib.T_velo_imu, 0.1033 * scale)
            points = compensate(scan, motion) if scale else scan[:, :3].astype(float)
            world.append(points @ poses[frame][:3, :3].T + poses[frame][:3, 3])
        errors = []
        for a, b in zip(world[:-1], world[1:]):
            dist, idx = cKDTree(a).query(b[::5], k=12)
            ok = dist[:, -1] < 0.6
            neighbours = a[idx[ok]]
            centred = neighbours - neighbours.mean(axis=1, keepdims=True)
            normal = np.linalg.svd(centred)[2][:, -1]
            e = np.abs(np.einsum("ij,ij->i", b[::5][ok] - neighbours.mean(axis=1), normal))
            errors.append(e[e < 0.2].mean())
        return float(np.mean(errors))

    scores = {s: residual(s) for s in (-1.0, 0.0, 1.0, 2.0)}
    assert scores[1.0] < scores[0.0] < scores[-1.0]
    assert scores[1.0] < scores[2.0]
