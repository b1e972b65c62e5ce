"""geoprep gravity on the real KITTI sample: the facts of ../shared/README.md."""

import hashlib

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.geometry.horizon import horizon_line
from geoprep.geometry.road import road_plane_cam
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.velodyne import load_velodyne
from tests.conftest import DATE, DRIVE


@pytest.fixture(scope="module")
def gravity_run(kitti_sample, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("work")
    result = CliRunner().invoke(app, ["gravity", str(kitti_sample), "-w", str(workdir), "-q",
                                      "--preview", "2"])
    assert result.exit_code == 0, result.output
    return workdir, result.output


def _rows(workdir):
    return pq.read_table(workdir / "gravity.parquet").to_pylist()


def test_frame0_gravity_and_schema(gravity_run):
    workdir, _ = gravity_run
    table = pq.read_table(workdir / "gravity.parquet")
    assert table.schema.metadata[b"geoprep.schema_version"] == b"1"
    rows = table.to_pylist()
    assert len(rows) == 154
    first = rows[0]
    assert (first["date"], first["drive"], first["frame"]) == (DATE, DRIVE, 0)
    assert first["timestamp_ns"] == 1317042272349659964
    np.testing.assert_allclose(first["gravity_cam"], [0.018, 0.9998, -0.008], atol=1e-3)
    assert np.linalg.norm(first["gravity_cam"]) == pytest.approx(1.0, abs=1e-12)
    assert (first["navstat"], first["posmode"]) == (4, 4)


def test_attitude_and_accel_agree_on_every_packet(gravity_run):
    agreement = np.array([r["accel_agreement_deg"] for r in _rows(gravity_run[0])])
    assert agreement.max() <= 0.5
    assert 0.03 < np.median(agreement) < 0.12  # the sample's median is 0.07 deg


def test_lidar_road_plane_matches_gravity(gravity_run):
    rows = _rows(gravity_run[0])
    lidar = [r["lidar_plane_deg"] for r in rows]
    assert all(v is not None for v in lidar[:6]) and all(v is None for v in lidar[6:])
    assert lidar[0] <= 0.2 and max(lidar[:6]) <= 0.5


def test_summary_reports_sensor_frames(gravity_run):
    _, output = gravity_run
    assert "154 packets" in output
    assert "oxts 154, image_02 6, image_03 6, velodyne_points 6" in output


def test_horizon_sits_on_the_road_vanishing_line(kitti_sample, gravity_run):
    """The gravity horizon and the vanishing line of the LiDAR road plane agree within
    2 px across the whole image width (a wrong chain is off by tens of pixels)."""
    calib = load_calibration(kitti_sample / DATE)
    K = calib.camera(2).K
    gravity = np.array(_rows(gravity_run[0])[0]["gravity_cam"])
    scan = load_velodyne(kitti_sample / DATE / DRIVE / "velodyne_points/data/0000000000.bin")
    road = road_plane_cam(scan, calib.camera(2).T_cam_velo)
    rows = []
    for line in (horizon_line(K, gravity), horizon_line(K, road.normal)):
        a, b, c = line
        rows.append([-(c + a * u) / b for u in (0, 620, 1241)])
    assert np.abs(np.subtract(*rows)).max() < 2.0
    assert 160 < rows[0][1] < 200  # near the principal row (172.9) for a level car
    previews = sorted((gravity_run[0] / "previews" / "gravity" / DRIVE).glob("*.png"))
    assert [p.name for p in previews] == ["0000000000.png", "0000000005.png"]


def test_rerun_gives_same_bytes_and_reuses_recorded_root(gravity_run):
    workdir, _ = gravity_run
    before = hashlib.sha256((workdir / "gravity.parquet").read_bytes()).hexdigest()
    result = CliRunner().invoke(app, ["gravity", "-w", str(workdir), "-q"])
    assert result.exit_code == 0, result.output
    assert hashlib.sha256((workdir / "gravity.parquet").read_bytes()).hexdigest() == before
