"""KITTI raw calibration: ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``,
``calib_imu_to_velo.txt`` of a date folder, parsed into immutable objects.

Conventions follow pykitti: ``T_dest_src`` maps homogeneous points of frame ``src``
into frame ``dest``. ``camN`` is the *rectified* camera N; its orientation is that of
the rectified camera 0 for every N, and its centre is offset by ``K^-1 P_rect[:, 3]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.geometry.camera import CameraCalib

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
IMU_TO_VELO = "calib_imu_to_velo.txt"


def parse_calib_text(text: str, path: Path) -> dict[str, tuple[int, list[float]]]:
    """Parse ``key: v1 v2 ...`` lines into ``{key: (line_number, values)}``.

    Blank lines, trailing spaces and text-valued keys (``calib_time``) are tolerated;
    text values are kept out of the result (they are never needed numerically).

    Raises:
        GeoprepError: a line without ``key:``, a non-numeric value, or a key given twice
            (names file and line).
    """
    out: dict[str, tuple[int, list[float]]] = {}
    seen: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise GeoprepError(f"expected 'key: values', got {line[:60]!r}", path, number)
        key = key.strip()
        if key in seen:
            raise GeoprepError(f"key {key!r} given twice (first on line {seen[key]})", path,
                               number)
        seen[key] = number
        try:
            values = [float(v) for v in value.split()]
        except ValueError:
            if key == "calib_time" or not any(c.isdigit() for c in value):
                continue
            raise GeoprepError(f"non-numeric value for {key!r}: {value.strip()[:60]!r}",
                               path, number) from None
        out[key] = (number, values)
    return out


def _read_calib_file(path: Path) -> dict[str, tuple[int, list[float]]]:
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise GeoprepError("calibration file missing", path) from None
    except UnicodeDecodeError:
        raise GeoprepError("calibration file is not text", path) from None
    return parse_calib_text(text, path)


ABSURD = 1e6
"""Largest magnitude of a calibration value (pixels, metres): KITTI's stay below ~1.4e3."""


def _take(values: dict[str, tuple[int, list[float]]], key: str, shape: tuple[int, ...],
          path: Path) -> np.ndarray:
    if key not in values:
        raise GeoprepError(f"missing key {key!r}", path)
    line, data = values[key]
    size = math.prod(shape)
    if len(data) != size:
        raise GeoprepError(f"key {key!r} has {len(data)} values, expected {size}", path, line)
    if not all(map(math.isfinite, data)):
        raise GeoprepError(f"non-finite value for {key!r}", path, line)
    if max(map(abs, data)) > ABSURD:
        raise GeoprepError(f"absurd value for {key!r}: {max(data, key=abs):.3g} (no KITTI "
                           f"calibration value exceeds {ABSURD:g})", path, line)
    return np.array(data, dtype=np.float64).reshape(shape)


ROTATION_TOLERANCE = 1e-5
"""Largest ``|R R^T - I|`` entry and ``|det R - 1|`` accepted: KITTI prints 7 significant
digits (rounding error <= 5e-7 an entry, ~1e-7 measured on the real calibrations)."""


def _rotation(values: dict[str, tuple[int, list[float]]], key: str, path: Path) -> np.ndarray:
    """``_take`` of a (3, 3) rotation, refused unless orthonormal with det +1."""
    R = _take(values, key, (3, 3), path)
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if error > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise GeoprepError(f"{key!r} is not a rotation (|R R^T - I| = {error:.2g}, det "
                           f"{det:.6g}; expected orthonormal with det +1 to "
                           f"{ROTATION_TOLERANCE:g})", path, values[key][0])
    return R


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.base is not None:
        a = a.copy()
    a.setflags(write=False)
    return a


def solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``A x = b`` for one (3, 3) system by Cramer's rule, in Python floats.

    ``np.linalg.solve`` costs ~100 us per call here (its ``errstate`` context), which
    dominated calibration loading. Raises ``ZeroDivisionError`` for singular ``A``.
    """
    (a, b_, c), (d, e, f), (g, h, i) = A.tolist()
    x, y, z = np.ravel(b).tolist()
    co = (e * i - f * h, f * g - d * i, d * h - e * g)  # cofactors of the first row
    det = a * co[0] + b_ * co[1] + c * co[2]
    if abs(det) < 1e-12:
        raise ZeroDivisionError("singular 3x3 system")
    x0 = x * co[0] + b_ * (f * z - y * i) + c * (y * h - e * z)
    x1 = a * (y * i - f * z) + x * co[1] + c * (d * z - y * g)
    x2 = a * (e * z - y * h) + b_ * (y * g - d * z) + x * co[2]
    return np.array([x0, x1, x2]) / det


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


@dataclass(frozen=True)
class Calibration:
    """Calibration of one KITTI date folder.

    Attributes:
        date_dir: the folder the three files were read from.
        R_rect_00: (3, 3) unrectified camera 0 -> rectified camera 0.
        T_cam0unrect_velo: (4, 4) Velodyne -> unrectified camera 0 (``calib_velo_to_cam``).
        T_velo_imu: (4, 4) IMU -> Velodyne (``calib_imu_to_velo``).
        cameras: the four rectified cameras, indexed by camera number.
        R_cam_imu: (3, 3) IMU -> rectified camera orientation (the same for all cameras),
            ``R_rect_00 @ R_cam0_velo @ R_velo_imu``.
        baseline_m: stereo baseline of cameras 2 and 3 in metres (x offset of centres).
    """

    date_dir: Path
    R_rect_00: np.ndarray
    T_cam0unrect_velo: np.ndarray
    T_velo_imu: np.ndarray
    cameras: tuple[CameraCalib, CameraCalib, CameraCalib, CameraCalib]
    R_cam_imu: np.ndarray
    baseline_m: float

    def camera(self, index: int) -> CameraCalib:
        """The rectified camera ``index`` (0..3)."""
        if index not in range(4):
            raise ValueError(f"camera index must be 0..3, got {index}")
        return self.cameras[index]


def load_calibration(date_dir: str | Path) -> Calibration:
    """Read the three calibration files of a KITTI date folder.

    Raises:
        GeoprepError: a file is missing, a key is missing, or a value is malformed;
            the message names the file (and line).
    """
    date_dir = Path(date_dir)
    c2c_path, v2c_path, i2v_path = (date_dir / n for n in (CAM_TO_CAM, VELO_TO_CAM, IMU_TO_VELO))
    c2c = _read_calib_file(c2c_path)
    v2c = _read_calib_file(v2c_path)
    i2v = _read_calib_file(i2v_path)

    R_rect_00 = _rotation(c2c, "R_rect_00", c2c_path)
    T_cam0unrect_velo = rigid(_rotation(v2c, "R", v2c_path), _take(v2c, "T", (3,), v2c_path))
    T_velo_imu = rigid(_rotation(i2v, "R", i2v_path), _take(i2v, "T", (3,), i2v_path))
    T_rect0_velo = rigid(R_rect_00, np.zeros(3)) @ T_cam0unrect_velo

    cameras = []
    for n in range(4):
        P = _take(c2c, f"P_rect_0{n}", (3, 4), c2c_path)
        width, height = _take(c2c, f"S_rect_0{n}", (2,), c2c_path)
        if not (width > 0 and height > 0 and width == int(width) and height == int(height)):
            raise GeoprepError(f"S_rect_0{n} must be two positive integers", c2c_path,
                               c2c[f"S_rect_0{n}"][0])
        K = P[:, :3]
        try:
            T_cam_cam0 = rigid(np.eye(3), solve3(K, P[:, 3]))
        except ZeroDivisionError:
            raise GeoprepError(f"P_rect_0{n} has a singular intrinsic block", c2c_path,
                               c2c[f"P_rect_0{n}"][0]) from None
        T_cam_velo = T_cam_cam0 @ T_rect0_velo
        cameras.append(CameraCalib(
            index=n, P_rect=_frozen(P), K=_frozen(K), S_rect=(int(width), int(height)),
            T_cam_cam0=_frozen(T_cam_cam0), T_cam_velo=_frozen(T_cam_velo),
            T_cam_imu=_frozen(T_cam_velo @ T_velo_imu)))

    R_cam_imu = R_rect_00 @ T_cam0unrect_velo[:3, :3] @ T_velo_imu[:3, :3]
    baseline = float(cameras[2].T_cam_cam0[0, 3] - cameras[3].T_cam_cam0[0, 3])
    return Calibration(
        date_dir=date_dir, R_rect_00=_frozen(R_rect_00),
        T_cam0unrect_velo=_frozen(T_cam0unrect_velo), T_velo_imu=_frozen(T_velo_imu),
        cameras=tuple(cameras), R_cam_imu=_frozen(R_cam_imu), baseline_m=baseline)
