"""Synthetic KITTI raw drives rendered from an analytic scene, with exact truth.

An independent source of truth: nothing here uses ``geoprep.kitti`` or
``geoprep.geometry``. ``generate(out, SynthConfig(...))`` writes the KITTI raw layout
under ``out/<date>/`` and the truth under ``out/truth/<drive>/``.
"""

from geoprep.synth.drive import (LIDAR_MODES, FrameData, SynthConfig, SynthDrive, plan_drive,
                                 render_frame)
from geoprep.synth.generate import generate, iter_generate, paths_for
from geoprep.synth.motion import (OXTS_FIELDS, MotionProfile, kinematics, oxts_packets,
                                  pose_world_imu, profile_from_seed)
from geoprep.synth.writer import DrivePaths

__all__ = ["LIDAR_MODES", "OXTS_FIELDS", "DrivePaths", "FrameData", "MotionProfile",
           "SynthConfig", "SynthDrive", "generate", "iter_generate", "kinematics",
           "oxts_packets", "paths_for", "plan_drive", "pose_world_imu", "profile_from_seed",
           "render_frame"]
