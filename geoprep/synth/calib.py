"""Synthetic KITTI calibration: realistic values, rounded to KITTI's printed precision
(``%e``, 7 significant digits) before any use, and the three KITTI calibration texts.

Because every matrix is rounded first, the written files are the exact truth used for
rendering, LiDAR and truth maps. Conventions: ``T_dest_src`` maps points of ``src``
into ``dest``; rectified camera N has the orientation of rectified camera 0 and its
centre at ``-K^-1 P_rect_0N[:, 3]`` in it (``X_camN = X_rect0 + K^-1 P_rect_0N[:, 3]``).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from geoprep.synth.rigs import Rig, rig_for
from geoprep.synth.seeding import rng_for

_RAW_SIZE = (1392, 512)
"""Unrectified image size of the 1242x375 rig; other rigs scale it."""
_RAW_REFERENCE = (1242, 375)
# Small rotations (rotation vectors, rad) near those of the real 2011_09_26 calibration.
_VELO_TO_CAM_BASE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
_VELO_TO_CAM_ROTVEC = np.array([-0.00067, 0.01481, -0.00753])
_VELO_TO_CAM_T = np.array([-4.07e-3, -7.63e-2, -2.718e-1])
_IMU_TO_VELO_ROTVEC = np.array([0.01482, -0.00203, -0.00077])
_IMU_TO_VELO_T = np.array([-0.8087, 0.3196, -0.7997])
_GRAY_BASELINE = 0.5371
# Unrectified camera N relative to unrectified camera 0 (cams 2, 3; cam 1 follows from
# the gray stereo rectification, cam 0 is the reference).
_T_0N = {2: np.array([5.96e-2, 2.9e-4, 2.58e-3]), 3: np.array([-4.804e-1, 5.6e-3, -5.3e-3])}
_DISTORTION = np.array([-0.367, 0.189, 1.2e-3, 2.5e-4, -0.062])


def kitti_round(values: np.ndarray | float) -> np.ndarray:
    """``values`` rounded to what KITTI's ``%e`` prints (7 significant digits), float64."""
    a = np.asarray(values, dtype=np.float64)
    return np.array([float(f"{v:e}") + 0.0 for v in a.ravel()]).reshape(a.shape)


def format_values(values: np.ndarray) -> str:
    """Space-separated ``%e`` text of ``values`` (row-major), as in KITTI calib files."""
    return " ".join(f"{v + 0.0:e}" for v in np.ravel(values))


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation block and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass(frozen=True, eq=False)
class RawCameras:
    """Unrectified camera entries of ``calib_cam_to_cam.txt`` (written, never rendered).

    Attributes: S (4, 2) sizes, K (4, 3, 3), D (4, 5), R (4, 3, 3) and T (4, 3) camera 0
    -> camera N, R_rect (4, 3, 3) unrectified camera N -> rectified frame.
    """

    S: np.ndarray
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    T: np.ndarray
    R_rect: np.ndarray


@dataclass(frozen=True, eq=False)
class SynthCalib:
    """Calibration of a synthetic date folder; every array holds the rounded values.

    Attributes:
        size: (width, height) of every rectified image (``S_rect_0N``).
        K: (3, 3) rectified intrinsics, shared by all cameras (``P_rect_0N[:, :3]``).
        P_rect: (4, 3, 4) projections of rectified-camera-0 points into image N.
        R_rect_00: (3, 3) unrectified camera 0 -> rectified camera 0.
        T_cam0unrect_velo: (4, 4) Velodyne -> unrectified camera 0 (``calib_velo_to_cam``).
        T_velo_imu: (4, 4) IMU -> Velodyne (``calib_imu_to_velo``).
        raw: the unrectified camera entries.
        calib_times: ``calib_time`` strings of cam_to_cam, velo_to_cam, imu_to_velo.
    """

    size: tuple[int, int]
    K: np.ndarray
    P_rect: np.ndarray
    R_rect_00: np.ndarray
    T_cam0unrect_velo: np.ndarray
    T_velo_imu: np.ndarray
    raw: RawCameras
    calib_times: tuple[str, str, str]

    def T_cam_rect0(self, n: int) -> np.ndarray:
        """(4, 4) rectified camera 0 -> rectified camera ``n`` (translation only)."""
        return rigid(np.eye(3), np.linalg.solve(self.K, self.P_rect[n][:, 3]))

    def T_cam_imu(self, n: int) -> np.ndarray:
        """(4, 4) IMU -> rectified camera ``n``."""
        T_rect0_velo = rigid(self.R_rect_00, np.zeros(3)) @ self.T_cam0unrect_velo
        return self.T_cam_rect0(n) @ T_rect0_velo @ self.T_velo_imu


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(rotvec).as_matrix()


def _calib_times(date: str) -> tuple[str, str, str]:
    day = dt.datetime.strptime(date, "%Y_%m_%d")
    month = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov",
             "Dec")[day.month - 1]
    stamp = f"{day.day:02d}-{month}-{day.year}"
    return f"{stamp} 09:12:31", f"{stamp} 09:47:05", f"{stamp} 10:03:58"


def _raw_cameras(rng: np.random.Generator, size: tuple[int, int],
                 R_rect_00: np.ndarray) -> tuple[RawCameras, np.ndarray]:
    """Unrectified cameras and the (4, 3) rectified centre offsets ``K^-1 P_rect[:, 3]``."""
    sx, sy = size[0] / _RAW_REFERENCE[0], size[1] / _RAW_REFERENCE[1]
    S = np.tile([round(_RAW_SIZE[0] * sx), round(_RAW_SIZE[1] * sy)], (4, 1)).astype(float)
    f = 960.0 * sx * (1 + 0.02 * rng.standard_normal(4))
    K = np.zeros((4, 3, 3))
    K[:, 0, 0], K[:, 1, 1] = f, f * (1 + 0.003 * rng.standard_normal(4))
    K[:, 0, 2] = S[:, 0] / 2 + 5 * sx * rng.standard_normal(4)
    K[:, 1, 2] = 0.45 * S[:, 1] + 5 * sy * rng.standard_normal(4)
    K[:, 2, 2] = 1.0
    D = _DISTORTION * (1 + 0.03 * rng.standard_normal((4, 5)))
    R = np.stack([np.eye(3)] + [_rotation(rng.normal(0.0, math.radians(0.8), 3))
                                for _ in range(3)])
    R_rect = np.einsum("ij,nkj->nik", R_rect_00, R)  # R_rect_00 @ R_0N^T
    offsets = np.zeros((4, 3))
    offsets[1, 0] = -_GRAY_BASELINE * (1 + 1e-3 * rng.standard_normal())
    T = np.zeros((4, 3))
    T[1] = R_rect[1].T @ offsets[1]
    for n, t in _T_0N.items():
        T[n] = t + rng.normal(0.0, 1e-3, 3)
        offsets[n] = R_rect[n] @ T[n]
    rounded = RawCameras(*(kitti_round(a) for a in (S, K, D, R, T, R_rect)))
    return rounded, offsets


def rectified_K(rig: Rig, size: tuple[int, int]) -> np.ndarray:
    """(3, 3) rectified intrinsics of ``rig`` for images of ``size`` (width, height):
    the rig's values scaled by ``size / rig.size`` (fy scales with the width, as fx)."""
    sx, sy = size[0] / rig.size[0], size[1] / rig.size[1]
    return kitti_round([[rig.fx * sx, 0.0, rig.cx * sx], [0.0, rig.fx * sx, rig.cy * sy],
                        [0.0, 0.0, 1.0]])


def make_calib(size: tuple[int, int], date: str) -> SynthCalib:
    """Realistic calibration for image ``size`` (width, height) in the style of ``date``
    (``YYYY_MM_DD``): one rig per day, as in KITTI, so drives of one date share it.

    Rectified intrinsics are the day's (:func:`geoprep.synth.rigs.rig_for`), scaled to
    ``size``; ``R_rect_00`` is a 0.5 deg rotation about an axis seeded by the date;
    velo->cam and imu->velo are the real ones perturbed by ~0.1 deg, ~5 mm.
    """
    rng = rng_for(int(date.replace("_", "")), "calib")
    K = rectified_K(rig_for(date), size)
    axis = rng.standard_normal(3)
    R_rect_00 = kitti_round(_rotation(axis / np.linalg.norm(axis) * math.radians(0.5)))
    raw, offsets = _raw_cameras(rng, size, R_rect_00)
    P_rect = kitti_round(np.stack([K @ np.hstack([np.eye(3), t[:, None]]) for t in offsets]))
    R_v2c = _VELO_TO_CAM_BASE @ _rotation(_VELO_TO_CAM_ROTVEC
                                          + rng.normal(0.0, math.radians(0.1), 3))
    T_v2c = _VELO_TO_CAM_T + rng.normal(0.0, 5e-3, 3)
    R_i2v = _rotation(_IMU_TO_VELO_ROTVEC + rng.normal(0.0, math.radians(0.1), 3))
    T_i2v = _IMU_TO_VELO_T + rng.normal(0.0, 5e-3, 3)
    return SynthCalib(
        size=(int(size[0]), int(size[1])), K=K, P_rect=P_rect, R_rect_00=R_rect_00,
        T_cam0unrect_velo=rigid(kitti_round(R_v2c), kitti_round(T_v2c)),
        T_velo_imu=rigid(kitti_round(R_i2v), kitti_round(T_i2v)),
        raw=raw, calib_times=_calib_times(date))


def _lines(entries: list[tuple[str, np.ndarray]], calib_time: str) -> str:
    body = "".join(f"{key}: {format_values(value)}\n" for key, value in entries)
    return f"calib_time: {calib_time}\n{body}"


def cam_to_cam_text(calib: SynthCalib) -> str:
    """``calib_cam_to_cam.txt``: corner_dist, then S, K, D, R, T, S_rect, R_rect, P_rect
    of cameras 00..03, in KITTI's key order and number format."""
    raw = calib.raw
    entries: list[tuple[str, np.ndarray]] = [("corner_dist", np.array([9.95e-2]))]
    for n in range(4):
        entries += [(f"S_0{n}", raw.S[n]), (f"K_0{n}", raw.K[n]), (f"D_0{n}", raw.D[n]),
                    (f"R_0{n}", raw.R[n]), (f"T_0{n}", raw.T[n]),
                    (f"S_rect_0{n}", np.array(calib.size, dtype=float)),
                    (f"R_rect_0{n}", raw.R_rect[n]), (f"P_rect_0{n}", calib.P_rect[n])]
    return _lines(entries, calib.calib_times[0])


def velo_to_cam_text(calib: SynthCalib) -> str:
    """``calib_velo_to_cam.txt``: R, T (Velodyne -> unrectified camera 0), delta_f, delta_c."""
    T = calib.T_cam0unrect_velo
    return _lines([("R", T[:3, :3]), ("T", T[:3, 3]), ("delta_f", np.zeros(2)),
                   ("delta_c", np.zeros(2))], calib.calib_times[1])


def imu_to_velo_text(calib: SynthCalib) -> str:
    """``calib_imu_to_velo.txt``: R, T (IMU -> Velodyne)."""
    T = calib.T_velo_imu
    return _lines([("R", T[:3, :3]), ("T", T[:3, 3])], calib.calib_times[2])
