import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.calib import load_calibration, parse_calib_text, solve3
from tests.conftest import DATE


def test_real_calibration_matches_pykitti_and_projection(kitti_sample):
    import pykitti

    calib = load_calibration(kitti_sample / DATE)
    ref = pykitti.raw(str(kitti_sample), DATE, "0005", frames=[0]).calib
    np.testing.assert_allclose(calib.camera(2).K, ref.K_cam2, atol=1e-12)
    np.testing.assert_allclose(calib.camera(2).T_cam_velo[:3, :3], ref.T_cam2_velo[:3, :3],
                               atol=1e-12)
    np.testing.assert_allclose(calib.R_cam_imu, ref.T_cam2_imu[:3, :3], atol=1e-12)
    np.testing.assert_allclose(calib.T_velo_imu, ref.T_velo_imu, atol=1e-12)
    assert calib.baseline_m == pytest.approx(ref.b_rgb, abs=2e-3)
    assert calib.camera(2).S_rect == (1242, 375)
    assert not calib.R_cam_imu.flags.writeable


def test_camera_transform_reproduces_p_rect_projection(kitti_sample):
    """T_camN_velo must reproduce P_rect_0N R_rect_00 T_cam0_velo exactly, including the
    y/z parts of P_rect's fourth column that pykitti's T_camN_velo ignores."""
    calib = load_calibration(kitti_sample / DATE)
    points = np.random.default_rng(0).uniform([5, -10, -2], [60, 10, 2], (100, 3))
    homog = np.c_[points, np.ones(100)]
    rect = np.eye(4)
    rect[:3, :3] = calib.R_rect_00
    for n in (2, 3):
        cam = calib.camera(n)
        expected = (cam.P_rect @ rect @ calib.T_cam0unrect_velo @ homog.T).T
        ours = (cam.K @ (cam.T_cam_velo @ homog.T)[:3]).T
        np.testing.assert_allclose(ours, expected, rtol=1e-12, atol=1e-9)


def test_tolerates_blank_lines_trailing_spaces_and_text_keys(kitti_sample, tmp_path):
    src = kitti_sample / DATE
    dst = tmp_path / DATE
    dst.mkdir()
    for f in src.glob("calib_*.txt"):
        lines = f.read_text().splitlines()
        (dst / f.name).write_text("\n\n".join(line + "   " for line in lines) + "\n\n")
    a, b = load_calibration(src), load_calibration(dst)
    np.testing.assert_array_equal(a.camera(3).T_cam_imu, b.camera(3).T_cam_imu)


def test_missing_file_names_it(kitti_sample, tmp_path):
    (tmp_path / DATE).mkdir()
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (tmp_path / DATE / name).write_bytes((kitti_sample / DATE / name).read_bytes())
    with pytest.raises(GeoprepError, match="calib_imu_to_velo.txt: calibration file missing"):
        load_calibration(tmp_path / DATE)


def test_missing_key_and_bad_values_are_named(kitti_sample, tmp_path):
    src = kitti_sample / DATE
    dst = tmp_path / DATE
    dst.mkdir()
    for f in src.glob("calib_*.txt"):
        (dst / f.name).write_text(f.read_text())
    c2c = dst / "calib_cam_to_cam.txt"
    text = c2c.read_text()
    c2c.write_text("\n".join(line for line in text.splitlines()
                             if not line.startswith("P_rect_03")) + "\n")
    with pytest.raises(GeoprepError, match=r"calib_cam_to_cam.txt: missing key 'P_rect_03'"):
        load_calibration(dst)
    c2c.write_text(text.replace("R_rect_00: 9.999239e-01", "R_rect_00: 9.99x239e-01"))
    with pytest.raises(GeoprepError, match=r"calib_cam_to_cam.txt:\d+: non-numeric value for "
                                           r"'R_rect_00'") as info:
        load_calibration(dst)
    assert text.splitlines()[info.value.line - 1].startswith("R_rect_00")
    c2c.write_text(text.replace("R_rect_00: 9.999239e-01 ", "R_rect_00: "))
    with pytest.raises(GeoprepError, match="key 'R_rect_00' has 8 values, expected 9"):
        load_calibration(dst)


def test_parse_calib_text_rejects_lines_without_colon(tmp_path):
    with pytest.raises(GeoprepError, match=r"x.txt:2: expected 'key: values'"):
        parse_calib_text("R: 1 2 3\nnonsense 1 2\n", tmp_path / "x.txt")


def test_solve3_matches_numpy_and_rejects_singular():
    rng = np.random.default_rng(1)
    for _ in range(50):
        A, b = rng.normal(size=(3, 3)), rng.normal(size=3)
        np.testing.assert_allclose(solve3(A, b), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    with pytest.raises(ZeroDivisionError):
        solve3(np.ones((3, 3)), np.ones(3))
