"""OXTS relative camera poses against the synthetic truth and against pykitti."""

from __future__ import annotations

import numpy as np
import pytest

from geoprep.geometry.oxts_pose import invert_rigid, poses_world_imu, relative_camera_poses
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.oxts import read_oxts
from geoprep.stages.synth import run_synth


def _poses(oxts):
    return poses_world_imu(*oxts.columns("lat", "lon", "alt", "roll", "pitch", "yaw").T)


@pytest.fixture(scope="module")
def synth_drive(tmp_path_factory):
    return run_synth(tmp_path_factory.mktemp("poses"), frames=6, size=(128, 48), seed=5,
                     progress=False)


def test_relative_poses_match_the_synthetic_truth(synth_drive):
    oxts = read_oxts(synth_drive.drive_dir)
    T_cam_imu = load_calibration(synth_drive.date_dir).camera(2).T_cam_imu
    truth = np.load(synth_drive.truth_dir / "T_world_imu.npy", allow_pickle=False)
    ours = _poses(oxts)
    got = relative_camera_poses(ours[:-1], ours[1:], T_cam_imu)
    want = relative_camera_poses(truth[:-1], truth[1:], T_cam_imu)
    moved = np.linalg.norm(want[:, :3, 3], axis=1)
    assert moved.min() > 0.3  # the car moves between frames: the test can fail
    np.testing.assert_allclose(got[:, :3, :3], want[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(got[:, :3, 3], want[:, :3, 3], atol=2e-4)
    # T_prev_cur maps a point of the current camera into the previous camera:
    # the camera looks forward (z) and drives forward, so a point ahead is further
    # from the previous camera.
    ahead = np.array([0.0, 0.0, 10.0, 1.0])
    assert ((got @ ahead)[:, 2] > 10.0 + 0.3).all()


def test_invert_rigid_and_composition():
    T = poses_world_imu(np.array([49.0, 49.0001]), np.array([8.4, 8.4002]), np.array([110, 111]),
                        np.array([0.01, 0.02]), np.array([-0.03, 0.0]), np.array([1.0, 1.1]))
    np.testing.assert_allclose(invert_rigid(T) @ T, np.broadcast_to(np.eye(4), T.shape),
                               atol=1e-9)
    identity = relative_camera_poses(T, T, np.eye(4))
    np.testing.assert_allclose(identity, np.broadcast_to(np.eye(4), T.shape), atol=1e-9)


@pytest.mark.real
def test_relative_poses_match_pykitti_on_the_real_drive(real_drive):
    import pykitti

    raw = pykitti.raw(str(real_drive.parents[1]), real_drive.parent.name,
                      real_drive.name.split("_")[4])
    reference = np.array([packet.T_w_imu for packet in raw.oxts])
    calib = load_calibration(real_drive.parent)
    # geoprep's T_cam_imu offsets camera 3 by K^-1 P_rect[:, 3] (all three axes); pykitti
    # keeps only the x offset, ~2 mm apart: compare the IMU poses under one calibration.
    T_cam_imu = calib.camera(3).T_cam_imu
    ours = _poses(read_oxts(real_drive))
    got = relative_camera_poses(ours[:-1], ours[1:], T_cam_imu)
    want = relative_camera_poses(reference[:-1], reference[1:], T_cam_imu)
    np.testing.assert_allclose(got, want, atol=1e-6)
