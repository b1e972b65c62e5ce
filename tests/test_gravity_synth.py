"""geoprep gravity against synthetic drives whose gravity is known exactly."""

import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.geometry.gravity import (
    gravity_imu_from_accel,
    gravity_imu_from_accel_minimal,
    gravity_imu_from_attitude,
    gravity_to_camera,
)
from geoprep.geometry.rotations import angle_between_deg
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.oxts import OXTS_FIELDS, read_oxts
from geoprep.kitti.timestamps import read_timestamps
from geoprep.stages.synth import run_synth
from geoprep.synth import MotionProfile, oxts_packets, plan_drive, SynthConfig

FRAMES = 8


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    """A small synthetic drive and `geoprep gravity` run on it."""
    root = tmp_path_factory.mktemp("synth") / "raw"
    summary = run_synth(root, frames=FRAMES, size=(320, 96), seed=3, progress=False)
    workdir = root.parent / "work"
    result = CliRunner().invoke(app, ["gravity", str(root), "-w", str(workdir), "-q"])
    assert result.exit_code == 0, result.output
    return summary, pq.read_table(workdir / "gravity.parquet").to_pydict()


def _truth(summary):
    return np.load(summary.truth_dir / "gravity_cam_oxts.npy", allow_pickle=False)


@pytest.mark.parametrize("column", ["gravity_cam", "gravity_cam_attitude", "gravity_cam_accel"])
def test_gravity_equals_truth(synth_run, column):
    summary, table = synth_run
    ours = np.array(table[column])
    assert ours.shape == (FRAMES, 3)
    np.testing.assert_allclose(ours, _truth(summary), atol=1e-9, rtol=0)


def test_minimal_rotation_within_half_a_degree_and_accel_agreement_zero(synth_run):
    _, table = synth_run
    assert max(table["accel_agreement_deg"]) < 1e-9
    assert 0 < max(table["accel_minimal_agreement_deg"]) < 0.5


def test_lidar_plane_recovers_the_level_road(synth_run):
    _, table = synth_run
    lidar = np.array(table["lidar_plane_deg"], dtype=float)
    assert np.isfinite(lidar).all() and lidar.max() < 0.05


def test_calibration_round_trips(synth_run):
    summary, _ = synth_run
    truth = plan_drive(SynthConfig(frames=FRAMES, size=(320, 96), seed=3)).calib
    calib = load_calibration(summary.date_dir)
    assert calib.camera(2).S_rect == (320, 96)
    np.testing.assert_array_equal(calib.R_rect_00, truth.R_rect_00)
    np.testing.assert_array_equal(calib.T_velo_imu, truth.T_velo_imu)
    for n in range(4):
        np.testing.assert_array_equal(calib.camera(n).P_rect, truth.P_rect[n])
        np.testing.assert_allclose(calib.camera(n).T_cam_imu, truth.T_cam_imu(n), atol=1e-13)
    assert abs(np.degrees(np.arccos((np.trace(truth.R_rect_00) - 1) / 2))) > 0.1  # non-identity


def test_timestamps_and_packets_exact(synth_run):
    summary, table = synth_run
    stamps = json.loads((summary.truth_dir / "timestamps_ns.json").read_text())
    for sensor in ("oxts", "image_02", "image_03", "velodyne_points"):
        assert read_timestamps(summary.drive_dir / sensor / "timestamps.txt").ns.tolist() == \
            stamps[sensor]
    assert table["timestamp_ns"] == stamps["oxts"]
    (drive,) = find_drives(summary.root)
    assert drive.inventory() == {s: FRAMES for s in
                                 ("oxts", "image_02", "image_03", "velodyne_points")}
    packets = plan_drive(SynthConfig(frames=FRAMES, size=(320, 96), seed=3)).oxts
    np.testing.assert_array_equal(read_oxts(drive.path).values, packets)
    assert len(OXTS_FIELDS) == packets.shape[1]


def test_minimal_rotation_error_grows_with_ego_acceleration(synth_run):
    """On the synthetic motion, scaling horizontal acceleration up scales the minimal
    rotation's error up (the zero-yaw solver stays exact), as the first-order model
    |theta . s_hat| * sin(angle(s, up)) predicts."""
    summary, _ = synth_run
    calib = load_calibration(summary.date_dir)
    t = np.linspace(0.0, 6.0, 61)
    index = {name: i for i, name in enumerate(OXTS_FIELDS)}
    worst = []
    for scale in (0.0, 0.25, 0.5, 1.0, 1.5):
        packets = oxts_packets(dataclasses.replace(MotionProfile(), accel_scale=scale), t)
        body = packets[:, [index["ax"], index["ay"], index["az"]]]
        level = packets[:, [index["af"], index["al"], index["au"]]]
        truth = gravity_to_camera(calib.R_cam_imu, gravity_imu_from_attitude(
            packets[:, index["roll"]], packets[:, index["pitch"]]))
        exact = gravity_to_camera(calib.R_cam_imu, gravity_imu_from_accel(body, level))
        minimal = gravity_to_camera(calib.R_cam_imu, gravity_imu_from_accel_minimal(body, level))
        assert angle_between_deg(exact, truth).max() < 1e-9
        worst.append(angle_between_deg(minimal, truth).max())
    assert worst[0] < 1e-9  # no horizontal acceleration: the minimal rotation is exact
    assert all(b > a for a, b in zip(worst, worst[1:]))
    assert worst[1] < 0.5  # small ego-acceleration: within half a degree
