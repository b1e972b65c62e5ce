"""Motion compensation ("deskew") of rolling Velodyne scans to the camera trigger time.

KITTI raw scans are not motion-compensated. Convention (KITTI's timestamp files, and
the sensor's spin):

- the HDL-64 spins **clockwise seen from above**: the azimuth phi = atan2(y, x) of the
  beam in the Velodyne frame (x forward, y left, z up) decreases with time. A spin
  starts facing backwards (phi = +pi, ``timestamps_start.txt``), passes the left side,
  faces forward (phi = 0) when it triggers the cameras (``timestamps.txt``), and ends
  facing backwards (phi = -pi, ``timestamps_end.txt``);
- a beam at azimuth phi is captured at ``t_trigger - (phi / 2 pi) * T_spin``
  (``T_spin = t_end - t_start``, ~0.103 s);
- each raw point is expressed in the Velodyne frame at its own capture time.

Deskewing moves every point into the Velodyne frame at the trigger time (the images'
capture time), assuming the Velodyne moves with the constant body twist (angular rate,
velocity) of the frame's OXTS packet: ``p' = exp(dt xi) p`` with dt the point's capture
offset.
"""

from __future__ import annotations

import numpy as np

from geoprep.geometry.rotations import R_world_imu_from_rpy


def capture_offsets(points_velo: np.ndarray, spin_period: float) -> np.ndarray:
    """Capture time of each point relative to the trigger (s), from its azimuth.

    Shape: (N, >=2) Velodyne-frame points -> (N,) in [-T/2, T/2]; negative = before.
    """
    y = np.asarray(points_velo[:, 1], dtype=np.float32)
    x = np.asarray(points_velo[:, 0], dtype=np.float32)
    phi = np.arctan2(y, x).astype(np.float64)  # float32 is SIMD-fast here; 1e-7 rad
    return phi * (-spin_period / (2 * np.pi))


def velodyne_twist(roll: float, pitch: float, velocity_level: np.ndarray,
                   omega_imu: np.ndarray, T_velo_imu: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Angular and linear velocity of the Velodyne in its own frame, from one packet.

    Args:
        roll, pitch: OXTS attitude (rad).
        velocity_level: (3,) (vf, vl, vu), IMU velocity in the level frame (m/s).
        omega_imu: (3,) (wx, wy, wz), body angular rate in the IMU frame (rad/s).
        T_velo_imu: (4, 4) IMU -> Velodyne.

    Returns:
        omega (3,) rad/s and v (3,) m/s of the Velodyne origin, in the Velodyne frame:
        v = R_velo_imu (v_imu + omega_imu x r), r the Velodyne origin in the IMU frame.
    """
    R_level_imu = R_world_imu_from_rpy(np.array([roll]), np.array([pitch]), np.zeros(1))[0]
    v_imu = R_level_imu.T @ np.asarray(velocity_level, dtype=np.float64)
    omega = np.asarray(omega_imu, dtype=np.float64)
    R_velo_imu, t_velo_imu = T_velo_imu[:3, :3], T_velo_imu[:3, 3]
    r = -np.linalg.solve(R_velo_imu, t_velo_imu)
    return R_velo_imu @ omega, R_velo_imu @ (v_imu + np.cross(omega, r))


def twist_powers(omega: np.ndarray, velocity: np.ndarray, order: int = 4) -> np.ndarray:
    """The affine rows of xi^n, n = 1..order, for the twist xi = [[omega]x, v; 0, 0].

    Shape: (3,), (3,) -> (order, 3, 4).
    """
    w = np.asarray(omega, dtype=np.float64)
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    xi[:3, 3] = velocity
    out, power = [], np.eye(4)
    for _ in range(order):
        power = power @ xi
        out.append(power[:3])
    return np.stack(out)


MAX_RANGE = 130.0
"""Metres: beyond the HDL-64's range (120 m), so a safe radius for every point."""
SERIES_TOLERANCE = 1e-7
"""Metres: the truncation error :func:`series_order` allows (a float32 scan coordinate
is stored to ~4e-6 m at 80 m)."""
MAX_ORDER = 8


def series_order(dt_max: float, omega: np.ndarray, velocity: np.ndarray,
                 tolerance: float = SERIES_TOLERANCE, max_range: float = MAX_RANGE) -> int:
    """The fewest terms n of the series of ``exp(dt xi) p`` whose truncation error,
    ``dt^(n+1) / (n+1)! |omega|^n (|omega| r + |v|)`` (as |xi^(n+1) p| <= |omega|^n
    (|omega| |p| + |v|)), is within ``tolerance`` for every |dt| <= ``dt_max`` and
    |p| <= ``max_range``: 1 for a pure translation, 2-3 in usual driving, 5 at 1 rad/s
    (at most :data:`MAX_ORDER`)."""
    w, v = float(np.linalg.norm(omega)), float(np.linalg.norm(velocity))
    term = abs(dt_max) * (w * max_range + v)  # n = 0: the whole motion, dt (|w| r + |v|)
    for n in range(1, MAX_ORDER):
        term *= abs(dt_max) * w / (n + 1)
        if term <= tolerance:
            return n
    return MAX_ORDER


def deskew(points: np.ndarray, dt: np.ndarray, omega: np.ndarray, velocity: np.ndarray,
           chunk: int = 8192) -> np.ndarray:
    """Move points captured at ``t_ref + dt`` into the sensor frame at ``t_ref``.

    Constant body twist xi = (omega, v): the sensor pose at ``t_ref + dt`` relative to
    ``t_ref`` is ``exp(dt xi)``, so ``p' = exp(dt xi) p``, evaluated as the series
    ``p + sum_n dt^n / n! xi^n p`` by Horner's rule to the order :func:`series_order`
    picks (truncation error within 1e-7 m up to 130 m). Runs on (4, chunk) blocks so
    that numpy's temporaries stay small and in cache, into a (3, N) array returned
    transposed (rows of it are contiguous for the projection).

    Shape: (N, >=3) points, (N,) dt (s), (3,) omega (rad/s), (3,) v (m/s) -> (N, 3)
    float64 (a column-major view), same frame convention as the input.
    """
    points = np.asarray(points)
    dt = np.asarray(dt, dtype=np.float64)
    n = points.shape[0]
    order = series_order(float(np.abs(dt).max()) if n else 0.0, omega, velocity)
    powers = twist_powers(omega, velocity, order)
    out = np.empty((3, n))
    block = np.ones((4, min(chunk, n)))
    scaled = np.empty(min(chunk, n))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        rows = block[:, :stop - start]
        rows[:3] = points[start:stop, :3].T
        step = dt[start:stop]
        acc = powers[-1] @ rows
        for k in range(order - 1, 0, -1):
            acc *= np.multiply(step, 1.0 / (k + 1), out=scaled[:stop - start])
            acc += powers[k - 1] @ rows
        acc *= step
        acc += rows[:3]
        out[:, start:stop] = acc
    return out.T


def displacement_bound(spin_period: float, omega: np.ndarray, velocity: np.ndarray,
                       max_range: float = MAX_RANGE) -> float:
    """Upper bound (m) on how far :func:`deskew` moves any point within ``max_range``.

    Over half a spin a point moves by at most ``T/2 (|v| + |omega| r)``; 5% + 5 cm are
    added for the rounded (not exactly orthonormal) calibration rotations.
    """
    reach = np.linalg.norm(velocity) + np.linalg.norm(omega) * max_range
    return float(1.05 * 0.5 * spin_period * reach + 0.05)
