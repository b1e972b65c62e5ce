"""One synthetic drive: its configuration, everything fixed before rendering (calibration,
timestamps, motion, scene, poses, gravity truth), and the rendering of one frame.

Each frame is rendered at its trigger time t_trig (``velodyne_points/timestamps.txt``,
the Velodyne facing forward): both cameras expose at the IMU pose of that time
(``SynthDrive.T_world_imu_render``); their timestamps come ~10.5 ms later (latency). The
LiDAR spin follows the convention of :mod:`geoprep.synth.lidar`: with ``lidar="rolling"``
every beam is cast from the Velodyne pose at its own capture time t(phi) and reported in
the Velodyne frame of that time; with ``"instant"`` all beams come from the pose at
t_trig. OXTS packets and ``SynthDrive.T_world_imu`` are at the OXTS timestamps. Motion
time 0 is oxts[0].
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.synth.calib import SynthCalib, make_calib
from geoprep.synth.camera import CameraImage, render_camera
from geoprep.synth.lidar import LidarScan, capture_times_ns, ray_columns, scan
from geoprep.synth.motion import MotionProfile, oxts_packets, pose_world_imu, \
    profile_from_seed, station
from geoprep.synth.rigs import rig_for
from geoprep.synth.scene import Scene, build_scene
from geoprep.synth.timestamps import seconds_since, sensor_times_ns

CAMERAS = (2, 3)
"""The rendered rectified colour cameras."""
LIDAR_MODES = ("rolling", "instant")
"""Values of ``SynthConfig.lidar``: each beam from the pose at its own capture time
(realistic, KITTI's raw scans), or every beam from the pose at t_trig."""
_SCENE_BEHIND, _SCENE_AHEAD = 40.0, 150.0  # m of street before the start / after the end


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_calendar_day(date: str) -> bool:
    try:
        return dt.datetime.strptime(date, "%Y_%m_%d").year >= 1970
    except ValueError:
        return False


@dataclass(frozen=True)
class SynthConfig:
    """Arguments of a synthetic drive; validated on construction.

    ``size`` None: the date's KITTI image size (:func:`geoprep.synth.rigs.rig_for`).

    Raises:
        GeoprepError: frames < 1, size below 64x32, seed < 0, drive outside 0..9999,
            date not a real ``YYYY_MM_DD`` day from 1970 on, or lidar not in
            :data:`LIDAR_MODES`.
    """

    frames: int = 20
    size: tuple[int, int] | None = None
    seed: int = 0
    date: str = "2011_01_01"
    drive: int = 1
    lidar: str = "rolling"

    def __post_init__(self) -> None:
        if not _is_int(self.frames) or self.frames < 1:
            raise GeoprepError(f"frames must be an integer >= 1, got {self.frames!r}")
        if not (isinstance(self.date, str) and re.fullmatch(r"\d{4}_\d{2}_\d{2}", self.date)
                and _is_calendar_day(self.date)):
            raise GeoprepError(f"date must be a calendar day from 1970 on, written "
                               f"YYYY_MM_DD, got {self.date!r}")
        size = rig_for(self.date).size if self.size is None else self.size
        if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(map(_is_int, size))
                and size[0] >= 64 and size[1] >= 32):
            raise GeoprepError(f"size must be two integers (width, height) of at least "
                               f"64x32, got {size!r}")
        object.__setattr__(self, "size", (int(size[0]), int(size[1])))
        if not _is_int(self.seed) or self.seed < 0:
            raise GeoprepError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not _is_int(self.drive) or not 0 <= self.drive <= 9999:
            raise GeoprepError(f"drive must be an integer in 0..9999, got {self.drive!r}")
        if not (isinstance(self.lidar, str) and self.lidar in LIDAR_MODES):
            raise GeoprepError(f"lidar must be one of {', '.join(LIDAR_MODES)}, "
                               f"got {self.lidar!r}")
        for name in ("frames", "seed", "drive"):
            object.__setattr__(self, name, int(getattr(self, name)))

    @property
    def drive_name(self) -> str:
        """The drive folder name, ``<date>_drive_<NNNN>_sync``."""
        return f"{self.date}_drive_{self.drive:04d}_sync"


@dataclass(frozen=True, eq=False)
class SynthDrive:
    """Everything about a drive that rendering needs, F = number of frames.

    Attributes:
        config, calib, profile, scene: as named.
        times_ns: (F,) int64 timestamps per sensor (see ``timestamps.SENSORS``).
        oxts: (F, 30) packets at the OXTS timestamps.
        T_world_imu: (F, 4, 4) IMU pose at the OXTS timestamps (what the packets encode).
        T_world_imu_render: (F, 4, 4) IMU pose at the trigger times t_trig (the render
            pose of the cameras and of the Velodyne facing forward).
    """

    config: SynthConfig
    calib: SynthCalib
    profile: MotionProfile
    scene: Scene
    times_ns: dict[str, np.ndarray]
    oxts: np.ndarray
    T_world_imu: np.ndarray
    T_world_imu_render: np.ndarray

    def T_world_cam(self, camera: int) -> np.ndarray:
        """(F, 4, 4) render poses of rectified camera ``camera``."""
        return self.T_world_imu_render @ np.linalg.inv(self.calib.T_cam_imu(camera))

    def T_world_velo(self) -> np.ndarray:
        """(F, 4, 4) render poses of the Velodyne (at t_trig)."""
        return self.T_world_imu_render @ np.linalg.inv(self.calib.T_velo_imu)

    def T_world_velo_at(self, t_ns: np.ndarray) -> np.ndarray:
        """(K, 4, 4) Velodyne poses at the (K,) int64 times ``t_ns`` (ns since the epoch)."""
        t_s = seconds_since(t_ns, int(self.times_ns["oxts"][0]))
        return pose_world_imu(self.profile, t_s) @ np.linalg.inv(self.calib.T_velo_imu)

    def column_times_ns(self, frame: int) -> np.ndarray:
        """(AZIMUTH_STEPS,) int64 capture time of each azimuth column of ``frame``'s scan:
        t(phi) over the spin (rolling), or t_trig for all (instant)."""
        trigger = int(self.times_ns["velodyne_points"][frame])
        if self.config.lidar == "instant":
            return capture_times_ns(trigger, 0)
        spin = self.times_ns["velodyne_points_end"][frame] \
            - self.times_ns["velodyne_points_start"][frame]
        return capture_times_ns(trigger, int(spin))

    @property
    def gravity_cam(self) -> np.ndarray:
        """(F, 3) unit gravity (pointing down) in rectified camera 2 (and 3) at the render
        poses: ``normalize(R_cam_world (0, 0, -1))``, R_cam_world from the exact inverse."""
        return self._gravity_cam(self.T_world_imu_render)

    @property
    def gravity_cam_oxts(self) -> np.ndarray:
        """(F, 3) the same at the OXTS timestamps: the truth for each OXTS packet."""
        return self._gravity_cam(self.T_world_imu)

    def _gravity_cam(self, T_world_imu: np.ndarray) -> np.ndarray:
        T_world_cam = T_world_imu @ np.linalg.inv(self.calib.T_cam_imu(2))
        g = np.linalg.inv(T_world_cam)[:, :3, :3] @ np.array([0.0, 0.0, -1.0])
        return g / np.linalg.norm(g, axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class FrameData:
    """One rendered frame: the camera 2 and 3 images and the LiDAR scan; for the N scan
    points, deskewed (N, 3) float64 in the Velodyne frame at t_trig and time_ns (N,)
    int64 capture times."""

    images: tuple[CameraImage, CameraImage]
    scan: LidarScan
    deskewed: np.ndarray
    time_ns: np.ndarray


def plan_drive(config: SynthConfig) -> SynthDrive:
    """Fix calibration, timestamps, motion, scene and poses of ``config``'s drive."""
    calib = make_calib(config.size, config.date)
    profile = profile_from_seed(config.seed)
    times = sensor_times_ns(config.seed, config.frames, config.date)
    origin = int(times["oxts"][0])
    t_oxts = seconds_since(times["oxts"], origin)
    t_render = seconds_since(times["velodyne_points"], origin)
    u = station(profile, t_render)[0]
    scene = build_scene(profile, config.seed,
                        (float(u.min()) - _SCENE_BEHIND, float(u.max()) + _SCENE_AHEAD))
    return SynthDrive(config=config, calib=calib, profile=profile, scene=scene,
                      times_ns=times, oxts=oxts_packets(profile, t_oxts),
                      T_world_imu=pose_world_imu(profile, t_oxts),
                      T_world_imu_render=pose_world_imu(profile, t_render))


def render_frame(drive: SynthDrive, frame: int) -> FrameData:
    """Render both cameras of ``frame`` at t_trig and its LiDAR scan (rolling or instant)."""
    calib = drive.calib
    images = tuple(render_camera(drive.scene, calib.K, calib.size, drive.T_world_cam(n)[frame])
                   for n in CAMERAS)
    times, columns = drive.column_times_ns(frame), ray_columns()
    T_trig = drive.T_world_velo()[frame]
    poses = T_trig if drive.config.lidar == "instant" else drive.T_world_velo_at(times)[columns]
    lidar = scan(drive.scene, poses)
    T_velo_world = np.linalg.inv(T_trig)
    deskewed = lidar.world @ T_velo_world[:3, :3].T + T_velo_world[:3, 3]
    return FrameData(images, lidar, deskewed, times[columns[lidar.rays]])
