"""Analytic vehicle motion and the exact OXTS packets it produces.

Frames: world = ENU (x east, y north, z up) with the road plane at z = 0; IMU/body =
x forward, y left, z up; *level* = world rotated by the yaw only. Attitude follows
KITTI's dataformat: ``R_world_imu = Rz(yaw) Ry(pitch) Rx(roll)`` (roll > 0: left side
up, pitch > 0: front down, yaw 0 = east, counter-clockwise).

The path lives in a *road frame*: the world rotated by ``heading`` about z, with
coordinates ``u`` (along the road axis) and ``w`` (left of it). The IMU follows
``w = f(u)``, a sinusoid, at constant height; ``u(t)`` has a sinusoidal speed. All
derivatives are analytic, so every OXTS field is exact for the motion. Times ``t_s``
are seconds since the first OXTS packet, where the IMU is at the world origin (x, y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from geoprep.synth.seeding import rng_for

GRAVITY = 9.81
"""Magnitude of gravity (m/s^2); ``g_world = (0, 0, -GRAVITY)``."""
EARTH_RADIUS = 6378137.0
"""Earth radius of pykitti's Mercator projection (m)."""

OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode")
"""Column order of :func:`oxts_packets` (that of ``schemas/kitti_oxts.json``)."""
OXTS_STATUS = {"navstat": 4, "numsats": 10, "posmode": 4, "velmode": 4, "orimode": 0}
"""The integer fields, constant over a synthetic drive."""


@dataclass(frozen=True)
class MotionProfile:
    """Parameters of the analytic drive (angles rad, lengths m, rates rad/s, speeds m/s).

    ``accel_scale`` scales the speed oscillation and the path's lateral amplitude, hence
    all horizontal acceleration (0: constant speed on a straight line); ``tilt_scale``
    scales the roll and pitch amplitudes (0: level). Roll and pitch rates peak at ~2 deg/s
    (std ~1.4 deg/s, as wx, wy on the real 2011_09_26 sample).
    """

    heading: float = 0.0
    speed_mean: float = 8.5
    speed_amp: float = 2.5
    speed_omega: float = 1.2
    speed_phase: float = 0.3
    curve_amp: float = 8.0
    curve_wavelength: float = 160.0
    curve_phase: float = 0.0
    roll_amp: float = math.radians(2.0)
    roll_omega: float = 1.0
    roll_phase: float = 0.0
    pitch_amp: float = math.radians(1.5)
    pitch_omega: float = 1.3
    pitch_phase: float = 0.0
    imu_height: float = 0.93
    accel_scale: float = 1.0
    tilt_scale: float = 1.0
    lat0: float = 49.011
    lon0: float = 8.4229
    alt0: float = 112.0

    def __post_init__(self) -> None:
        if not abs(self.speed_amp * self.accel_scale) < self.speed_mean:
            raise ValueError("speed_amp * accel_scale must stay below speed_mean "
                             "(the car must keep driving forward)")
        if self.curve_wavelength <= 0:
            raise ValueError("curve_wavelength must be positive")


def profile_from_seed(seed: int) -> MotionProfile:
    """The default profile with seeded road heading, curve phase and tilt phases.

    The speed phase stays fixed so that every 2 s drive accelerates, then brakes.
    """
    rng = rng_for(seed, "motion")
    heading, curve, roll, pitch = rng.uniform(-math.pi, math.pi, 4)
    return MotionProfile(heading=float(heading), curve_phase=float(curve),
                         roll_phase=float(roll), pitch_phase=float(pitch))


def path_offset(profile: MotionProfile, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """Lateral offset ``f(u)`` of the path in the road frame and ``f'``, ``f''``; (N,)."""
    amp = profile.curve_amp * profile.accel_scale
    k = 2 * math.pi / profile.curve_wavelength
    phase = k * np.asarray(u, dtype=np.float64) + profile.curve_phase
    return (amp * (np.sin(phase) - math.sin(profile.curve_phase)),
            amp * k * np.cos(phase), -amp * k * k * np.sin(phase))


def _rotate_z(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def road_to_world(profile: MotionProfile, u: np.ndarray, d: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """World (N, 2) x, y of road-frame points at station ``u``, lateral offset ``d`` from
    the path (left positive, measured along the road frame's w), and the path heading
    (N,) at ``u`` (world yaw of the path tangent)."""
    f, f1, _ = path_offset(profile, u)
    xy = _rotate_z(np.stack([np.asarray(u, dtype=np.float64), f + d], -1), profile.heading)
    return xy, profile.heading + np.arctan(f1)


def world_to_road(profile: MotionProfile, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`road_to_world` for (N, 2) world points: station ``u`` and
    lateral offset ``d`` from the path, each (N,)."""
    uw = _rotate_z(xy, -profile.heading)
    return uw[..., 0], uw[..., 1] - path_offset(profile, uw[..., 0])[0]


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Motion at F times. position, velocity, acceleration: (F, 3) world; euler, euler_rate:
    (F, 3) roll, pitch, yaw and their time derivatives (yaw wrapped to [-pi, pi))."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    euler: np.ndarray
    euler_rate: np.ndarray


def station(profile: MotionProfile, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
    """Road-frame station ``u(t)`` and its first two time derivatives, each (F,)."""
    t = np.asarray(t_s, dtype=np.float64)
    amp, omega, phase = profile.speed_amp * profile.accel_scale, profile.speed_omega, \
        profile.speed_phase
    arg = omega * t + phase
    u = profile.speed_mean * t - amp / omega * (np.cos(arg) - math.cos(phase))
    return u, profile.speed_mean + amp * np.sin(arg), amp * omega * np.cos(arg)


def _oscillation(amp: float, omega: float, phase: float, t: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    return amp * np.sin(omega * t + phase), amp * omega * np.cos(omega * t + phase)


def kinematics(profile: MotionProfile, t_s: np.ndarray) -> Kinematics:
    """Position, velocity, acceleration and attitude of the IMU at times ``t_s`` (F,)."""
    t = np.asarray(t_s, dtype=np.float64)
    u, u1, u2 = station(profile, t)
    f, f1, f2 = path_offset(profile, u)
    zeros = np.zeros_like(t)
    position = np.column_stack([_rotate_z(np.stack([u, f], -1), profile.heading),
                                np.full_like(t, profile.imu_height)])
    velocity = np.column_stack([_rotate_z(np.stack([u1, u1 * f1], -1), profile.heading), zeros])
    accel = np.stack([u2, u2 * f1 + u1 * u1 * f2], -1)
    acceleration = np.column_stack([_rotate_z(accel, profile.heading), zeros])
    tilt = profile.tilt_scale
    roll, roll_rate = _oscillation(tilt * profile.roll_amp, profile.roll_omega,
                                   profile.roll_phase, t)
    pitch, pitch_rate = _oscillation(tilt * profile.pitch_amp, profile.pitch_omega,
                                     profile.pitch_phase, t)
    yaw = np.mod(profile.heading + np.arctan(f1) + math.pi, 2 * math.pi) - math.pi
    yaw_rate = f2 * u1 / (1 + f1 * f1)
    return Kinematics(position, velocity, acceleration, np.stack([roll, pitch, yaw], -1),
                      np.stack([roll_rate, pitch_rate, yaw_rate], -1))


def _attitude(euler: np.ndarray) -> Rotation:
    """R_world_imu = Rz(yaw) Ry(pitch) Rx(roll) for (F, 3) roll, pitch, yaw."""
    return Rotation.from_euler("ZYX", euler[:, ::-1])


def pose_world_imu(profile: MotionProfile, t_s: np.ndarray) -> np.ndarray:
    """(F, 4, 4) pose T_world_imu of the IMU at times ``t_s`` (F,)."""
    kin = kinematics(profile, t_s)
    T = np.tile(np.eye(4), (len(kin.position), 1, 1))
    T[:, :3, :3] = _attitude(kin.euler).as_matrix()
    T[:, :3, 3] = kin.position
    return T


def latlon_from_world(profile: MotionProfile, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude, longitude (deg), each (F,), of (F, 2) world x, y, inverting pykitti's
    Mercator convention with ``scale = cos(lat0)``: the origin maps to (lat0, lon0)."""
    scale_er = math.cos(math.radians(profile.lat0)) * EARTH_RADIUS
    y0 = scale_er * math.log(math.tan((90.0 + profile.lat0) * math.pi / 360.0))
    lon = profile.lon0 + xy[:, 0] * 180.0 / (math.pi * scale_er)
    lat = np.arctan(np.exp((y0 + xy[:, 1]) / scale_er)) * 360.0 / math.pi - 90.0
    return lat, lon


def oxts_packets(profile: MotionProfile, t_s: np.ndarray) -> np.ndarray:
    """(F, 30) OXTS packets at times ``t_s`` (F,), columns in :data:`OXTS_FIELDS` order.

    Accelerations are specific force ``a - g`` (a level unit at rest reads az = +g):
    ax..az in the body frame, af..au in the level frame; wx..wz / wf..wu are the angular
    velocity in the body / level frame; vf, vl, vu the velocity in the level frame.
    """
    t = np.asarray(t_s, dtype=np.float64)
    kin = kinematics(profile, t)
    roll_rate, pitch_rate, yaw_rate = kin.euler_rate.T
    roll, pitch, yaw = kin.euler.T
    level = Rotation.from_euler("z", yaw[:, None])
    tilt = Rotation.from_euler("YX", np.stack([pitch, roll], -1))  # R_level_imu
    force = kin.acceleration + np.array([0.0, 0.0, GRAVITY])
    w_level = np.stack([roll_rate * np.cos(pitch), pitch_rate,
                        yaw_rate - roll_rate * np.sin(pitch)], -1)
    lat, lon = latlon_from_world(profile, kin.position[:, :2])
    columns = {
        "lat": lat, "lon": lon, "alt": profile.alt0 + kin.position[:, 2],
        "roll": roll, "pitch": pitch, "yaw": yaw,
        "vn": kin.velocity[:, 1], "ve": kin.velocity[:, 0],
        **dict(zip(("vf", "vl", "vu"), level.inv().apply(kin.velocity).T)),
        **dict(zip(("ax", "ay", "az"), _attitude(kin.euler).inv().apply(force).T)),
        **dict(zip(("af", "al", "au"), level.inv().apply(force).T)),
        **dict(zip(("wx", "wy", "wz"), tilt.inv().apply(w_level).T)),
        **dict(zip(("wf", "wl", "wu"), w_level.T)),
        "pos_accuracy": 0.35 + 0.05 * np.sin(0.37 * t),
        "vel_accuracy": 0.06 + 0.01 * np.cos(0.53 * t),
        **{name: np.full_like(t, value) for name, value in OXTS_STATUS.items()},
    }
    return np.stack([columns[name] for name in OXTS_FIELDS], -1)
