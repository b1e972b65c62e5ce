"""``geoprep depth --legacy-eigen`` and ``--eval-format monodepth2`` against an independent
implementation of monodepth2's ground-truth steps, written here from their description
(``export_gt_depth.py`` -> ``kitti_utils.generate_depth_map(calib_dir, velo, 2, True)``):

1. P = P_rect_0N . [R_rect_00 padded to 4x4] . [R T; 0 0 0 1] (calib_velo_to_cam);
2. keep the points with LiDAR x >= 0, homogeneous w = 1; project; divide by the 3rd row;
3. depth = LiDAR x;
4. column = round(u) - 1, row = round(v) - 1, numpy rounding (half to even), kept where
   inside the S_rect_02 image;
5. write every point's depth at its pixel in scan order (a later point overwrites);
6. linear index k = row * (W - 1) + column - 1; for each k of more than one point, the
   pixel of the first of them gets the smallest depth of all of them;
7. negative depth -> 0.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.geometry.legacy_eigen import legacy_eigen_depth
from geoprep.io.depth_png import depth_to_uint16, read_depth_png
from geoprep.kitti.discovery import find_drives
from geoprep.workdir import depth_png_path
from geoprep.stages.synth import run_synth
from tests.conftest import DATE, DRIVE


def _calib_values(path):
    """``key: numbers`` lines of a KITTI calibration file (text values left out)."""
    values = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()])
        except ValueError:
            pass
    return values


def reference_points(points, P, width, height):
    """Steps 2-7 for (N, 4) points and a (3, 4) P: {(row, col): depth} of kept pixels."""
    front = points[points[:, 0] >= 0].astype(np.float64)
    front[:, 3] = 1.0
    projected = front @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        cols = np.round(projected[:, 0] / projected[:, 2]) - 1
        rows = np.round(projected[:, 1] / projected[:, 2]) - 1
    written = {}
    groups = {}  # k -> [pixel of the first point, count, smallest depth]
    for col, row, depth in zip(cols, rows, front[:, 0]):
        if not (0 <= col < width and 0 <= row < height):
            continue
        pixel = (int(row), int(col))
        written[pixel] = depth
        k = row * (width - 1) + col - 1
        if k in groups:
            groups[k][1] += 1
            groups[k][2] = min(groups[k][2], depth)
        else:
            groups[k] = [pixel, 1, depth]
    for pixel, count, smallest in groups.values():
        if count > 1:
            written[pixel] = smallest
    return {p: d for p, d in written.items() if d > 0}


def reference_map(date_dir, scan_path, camera=2):
    """monodepth2's map of one scan, (H, W) float32, from the calibration text."""
    c2c = _calib_values(date_dir / "calib_cam_to_cam.txt")
    v2c = _calib_values(date_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :3] = v2c["R"].reshape(3, 3)
    velo_to_cam[:3, 3] = v2c["T"]
    rect = np.eye(4)
    rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    P = c2c[f"P_rect_0{camera}"].reshape(3, 4) @ rect @ velo_to_cam
    width, height = c2c["S_rect_02"].astype(int)
    points = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)
    out = np.zeros((height, width), dtype=np.float32)
    for (row, col), depth in reference_points(points, P, width, height).items():
        out[row, col] = depth
    return out


def _depth(args):
    result = CliRunner().invoke(app, ["depth", *map(str, args), "-q", "--workers", "1"])
    assert result.exit_code == 0, result.output
    return result.output


def test_each_of_monodepth2s_quirks_on_crafted_points():
    """Identity-like P (u = 10 y / x + 4, v = 10 z / x + 3, camera z = x - 1) on an 8 x 6
    image, points placed to hit each step."""
    width, height = 8, 6
    P = np.array([[4.0, 10, 0, -4], [3, 0, 10, -3], [1, 0, 0, -1]])  # (u z, v z, z)

    def point(col, row, x):  # lands at (round(u) - 1, round(v) - 1) = (col, row)
        z = x - 1.0
        return [x, (col + 1 - 4) * z / 10, (row + 1 - 3) * z / 10, 0.0]

    points = np.array([
        point(2, 1, 9.0), point(2, 1, 5.0), point(2, 1, 7.0),   # duplicates: min 5
        point(7, 2, 9.0), point(0, 3, 4.0),                     # k collide: (2,7) first
        point(0, 4, 3.0), point(7, 3, 8.0),                     # k collide: (4,0) first
        [-3.0, 0.0, 0.0, 0.0],                                  # x < 0: dropped
        [0.5, 0.04, -0.01, 0.0],                                # behind the camera, kept
        [6.0, 0.75, 0.5, 0.0],                                  # u = 5.5, v = 4: rounds to 6
        [6.0, 0.25, 0.5, 0.0],                                  # u = 4.5: rounds to 4
    ], dtype=np.float32)
    expected = {(1, 2): 5.0, (2, 7): 4.0, (3, 0): 4.0, (4, 0): 3.0, (3, 7): 8.0,
                (3, 5): 6.0, (3, 3): 6.0}
    # the mirrored point: u = 10 * 0.04 / -0.5 + 4 = 3.2 -> col 2, v = 3.2 -> row 2
    expected[(2, 2)] = 0.5
    reference = reference_points(points, P, width, height)
    assert {p: pytest.approx(d) for p, d in expected.items()} == reference
    depth = legacy_eigen_depth(points, P, (width, height))
    assert {tuple(map(int, p)): depth[tuple(p)] for p in np.argwhere(depth)} == pytest.approx(
        {p: np.float32(d) for p, d in expected.items()})


@pytest.fixture(scope="module")
def legacy_real(kitti_sample, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("legacy")
    _depth([kitti_sample, "-w", workdir, "--legacy-eigen", "--camera", "both"])
    return workdir


@pytest.mark.real
def test_legacy_maps_equal_monodepth2s_steps_on_the_real_sample(legacy_real, kitti_sample):
    same = total = 0
    for frame in range(6):
        scan = kitti_sample / DATE / DRIVE / "velodyne_points/data" / f"{frame:010d}.bin"
        for camera in (2, 3):
            reference = depth_to_uint16(reference_map(kitti_sample / DATE, scan, camera))
            written = depth_to_uint16(read_depth_png(
                depth_png_path(legacy_real, DRIVE, camera, frame, legacy_eigen=True)))
            valid = (reference > 0) | (written > 0)
            same += int(np.sum(valid & (reference == written)))
            total += int(valid.sum())
    assert total > 12 * 19000
    assert same == total, f"{same} of {total} valid pixels identical"


@pytest.mark.real
def test_legacy_maps_are_the_default_maps_shifted_one_pixel(legacy_real, kitti_sample, tmp_path):
    """The shift the issue measured: few pixels coincide in place, nearly all shifted."""
    _depth([kitti_sample, "-w", tmp_path, "--no-deskew", "--frames", "0"])
    legacy = read_depth_png(depth_png_path(legacy_real, DRIVE, 2, 0, legacy_eigen=True)) > 0
    default = read_depth_png(depth_png_path(tmp_path, DRIVE, 2, 0)) > 0
    in_place = (legacy & default).sum() / legacy.sum()
    shifted = (legacy[:-1, :-1] & default[1:, 1:]).sum() / legacy.sum()
    assert in_place < 0.05 and shifted > 0.99


def test_legacy_maps_equal_monodepth2s_steps_on_a_synthetic_drive(tmp_path):
    root = tmp_path / "raw"
    run_synth(root, frames=2, size=(640, 192), seed=3, progress=False)
    (drive,) = find_drives(root)
    workdir = tmp_path / "work"
    _depth([root, "-w", workdir, "--legacy-eigen", "--camera", "both"])
    for frame in range(2):
        for camera in (2, 3):
            reference = reference_map(drive.date_dir, drive.sensor_file("velodyne_points", frame),
                                      camera)
            written = read_depth_png(depth_png_path(workdir, drive.name, camera, frame, True))
            assert np.count_nonzero(reference) > 5000
            np.testing.assert_array_equal(depth_to_uint16(written), depth_to_uint16(reference))


@pytest.mark.real
def test_monodepth2_npz_loads_with_its_own_call_and_holds_geoprep_maps(kitti_sample, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 0000000004 l\n{DATE}/{DRIVE} 0000000001 l\n"
                     f"{DATE}/{DRIVE} 0000000002 r\n")
    ours, theirs = tmp_path / "gt.npz", tmp_path / "gt_depths.npz"
    for out, fmt in ((ours, "geoprep"), (theirs, "monodepth2")):
        _depth([kitti_sample, "-w", tmp_path / "w", "--legacy-eigen", "--export-eval", split, out,
                "--eval-format", fmt])
    gt_depths = np.load(theirs, fix_imports=True, encoding="latin1", allow_pickle=True)["data"]  # monodepth2 interop
    assert gt_depths.dtype == object and gt_depths.shape == (3,)
    with np.load(ours, allow_pickle=False) as data:
        assert list(data["samples"]) == split.read_text().splitlines()
        for i, frame in enumerate((4, 1, 2)):
            assert gt_depths[i].dtype == np.float32 and gt_depths[i].shape == (375, 1242)
            np.testing.assert_array_equal(gt_depths[i], data[f"depth_{i:05d}"])
            scan = kitti_sample / DATE / DRIVE / "velodyne_points/data" / f"{frame:010d}.bin"
            np.testing.assert_array_equal(
                gt_depths[i], reference_map(kitti_sample / DATE, scan, 2 if i < 2 else 3))
    with pytest.raises(ValueError, match="allow_pickle"):
        np.load(theirs, allow_pickle=False)["data"]


@pytest.mark.real
def test_monodepth2_format_refuses_skipping(kitti_sample, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 0000000004 l\n")
    out = tmp_path / "gt_depths.npz"
    result = CliRunner().invoke(app, ["depth", str(kitti_sample), "-w", str(tmp_path / "w"), "-q",
                                      "--export-eval", str(split), str(out),
                                      "--eval-format", "monodepth2", "--on-error", "skip"])
    assert result.exit_code == 1 and "--on-error fail" in result.output
    assert not out.exists()
