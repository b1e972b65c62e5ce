"""Velodyne poses of the real sample at its scan trigger times, for physical checks."""

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from geoprep.kitti.calib import Calibration
from geoprep.kitti.timestamps import read_timestamps


def velodyne_world_poses(drive: Path, calib: Calibration) -> dict[int, np.ndarray]:
    """frame -> (4, 4) T_world_velo at ``velodyne_points/timestamps.txt``, interpolated
    from pykitti's OXTS poses (the scans trigger ~14 ms before the OXTS packets)."""
    import pykitti

    raw = pykitti.raw(str(drive.parents[1]), drive.parent.name, drive.name.split("_")[4])
    T = np.array([packet.T_w_imu for packet in raw.oxts])
    t_oxts = read_timestamps(drive / "oxts" / "timestamps.txt").ns / 1e9
    t_scan = read_timestamps(drive / "velodyne_points" / "timestamps.txt").ns / 1e9
    slerp = Slerp(t_oxts, Rotation.from_matrix(T[:, :3, :3]))
    poses = {}
    for frame in range(1, 6):
        pose = np.eye(4)
        pose[:3, :3] = slerp([t_scan[frame]]).as_matrix()[0]
        pose[:3, 3] = [np.interp(t_scan[frame], t_oxts, T[:, i, 3]) for i in range(3)]
        poses[frame] = pose @ np.linalg.inv(calib.T_velo_imu)
    return poses
