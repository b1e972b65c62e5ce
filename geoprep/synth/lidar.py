"""An HDL-64E-like scan in the Velodyne frame (x forward, y left, z up), and its timing.

64 beams (32 from +2 deg to -8.33 deg, 32 from -8.87 deg to -24.9 deg), 2000 azimuth
steps of 0.18 deg over the full turn, returns up to :data:`MAX_RANGE` m, none from the
sky. Rays are ordered ring-major like KITTI's files: top beam first, azimuth from 0
(forward) increasing counter-clockwise. Every ray may carry its own sensor pose.

Spin convention (KITTI raw scans are not motion-compensated):

- The HDL-64 spins **clockwise seen from above**: azimuth phi = atan2(y, x) in the
  Velodyne frame (x forward, y left, z up) *decreases* with time. The spin starts facing
  backwards (phi = +pi, at ``timestamps_start``), passes the left side (phi = +pi/2),
  faces forward (phi = 0) at the trigger time t_trig = ``timestamps.txt``, then the right
  side, and ends facing backwards (phi = -pi) at ``timestamps_end``.
- A beam fired at sensor azimuth phi in (-pi, pi] is captured at
  t(phi) = t_trig - (phi / 2 pi) * T_spin, with T_spin = t_end - t_start.
- A point is reported in the Velodyne frame *at its own capture time* (that is what the
  raw ``.bin`` holds).

All 64 beams of one azimuth step fire together, at that step's capture time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geoprep.synth import shading
from geoprep.synth.raycast import trace
from geoprep.synth.scene import Scene

BEAM_ELEVATIONS = np.radians(np.concatenate([np.linspace(2.0, -8.33, 32),
                                             np.linspace(-8.87, -24.9, 32)]))
"""(64,) beam elevations (rad), top beam first."""
AZIMUTH_STEPS = 2000
"""Azimuth samples per turn."""
MAX_RANGE = 120.0
"""Farthest return (m)."""


@dataclass(frozen=True, eq=False)
class LidarScan:
    """points (N, 4) float32 x, y, z (Velodyne frame of each point's ray), reflectance
    in [0, 1]; labels (N,) uint8 train ids; rays (N,) int64 index of each point's ray;
    world (N, 3) float64 world hit points."""

    points: np.ndarray
    labels: np.ndarray
    rays: np.ndarray
    world: np.ndarray


def _signed_steps() -> np.ndarray:
    """(AZIMUTH_STEPS,) int steps k of each azimuth column, k in (-S/2, S/2] with
    S = AZIMUTH_STEPS: phi = 2 pi k / S."""
    k = np.arange(AZIMUTH_STEPS)
    return np.where(k > AZIMUTH_STEPS // 2, k - AZIMUTH_STEPS, k)


def column_azimuths() -> np.ndarray:
    """(AZIMUTH_STEPS,) sensor azimuth phi in (-pi, pi] of each azimuth column (rad)."""
    return _signed_steps() * (math.pi / (AZIMUTH_STEPS // 2))


def ray_columns() -> np.ndarray:
    """(64 * AZIMUTH_STEPS,) azimuth column of each ray (ring-major order)."""
    return np.tile(np.arange(AZIMUTH_STEPS), len(BEAM_ELEVATIONS))


def capture_times_ns(trigger_ns: int, spin_ns: int) -> np.ndarray:
    """(AZIMUTH_STEPS,) int64 capture time of each azimuth column,
    t(phi) = t_trig - (phi / 2 pi) T_spin rounded to the ns (t_trig at phi = 0; t_start at
    phi = pi for an even T_spin in ns, as :mod:`geoprep.synth.timestamps` writes it)."""
    offset = np.rint(_signed_steps() * float(spin_ns) / AZIMUTH_STEPS).astype(np.int64)
    return np.int64(trigger_ns) - offset


def beam_directions() -> np.ndarray:
    """(64 * AZIMUTH_STEPS, 3) unit ray directions in the Velodyne frame, ring-major."""
    el, az = np.meshgrid(BEAM_ELEVATIONS, column_azimuths(), indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                    -1).reshape(-1, 3)


def candidate_rays(corners: np.ndarray, margin_m: float = 0.0,
                   margin_rad: float = 0.0) -> list[np.ndarray]:
    """Per object, the indices of the rays that may hit it.

    Args:
        corners: (M, 8, 3) object bounding-box corners in the reference Velodyne frame.
        margin_m: how far any ray origin may be from the reference origin.
        margin_rad: how far any ray's sensor orientation may be from the reference one.
    """
    step = 2 * math.pi / AZIMUTH_STEPS
    center = corners.mean(axis=1)
    radius = np.linalg.norm(corners - center[:, None], axis=2).max(axis=1) + margin_m
    dist = np.linalg.norm(center, axis=1)
    everything = np.arange(len(BEAM_ELEVATIONS) * AZIMUTH_STEPS)
    out = []
    for c, r, dst in zip(center, radius, dist):
        if dst <= r * (1 + 1e-9):
            out.append(everything)
            continue
        alpha = math.asin(r / dst) + margin_rad + 1e-9
        elevation = math.asin(c[2] / dst)
        rows = np.flatnonzero(np.abs(BEAM_ELEVATIONS - elevation) <= alpha)
        spread = math.sin(alpha) / math.cos(elevation) if abs(elevation) + alpha < math.pi / 2 \
            else 2.0
        if spread >= 1.0:
            cols = np.arange(AZIMUTH_STEPS)
        else:
            azimuth, half = math.atan2(c[1], c[0]), math.asin(spread)
            cols = np.arange(math.floor((azimuth - half) / step),
                             math.ceil((azimuth + half) / step) + 1) % AZIMUTH_STEPS
        out.append((rows[:, None] * AZIMUTH_STEPS + cols[None, :]).ravel())
    return out


def _rotation_angle(R_ref: np.ndarray, R: np.ndarray) -> float:
    cos = (np.einsum("ji,nji->n", R_ref, R) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)).max())


def scan(scene: Scene, T_world_velo: np.ndarray) -> LidarScan:
    """Scan ``scene`` from pose T_world_velo: (4, 4) for the whole scan, or
    (64 * AZIMUTH_STEPS, 4, 4), one pose per ray (a moving, rolling capture)."""
    sensor_dirs = beam_directions()
    if T_world_velo.ndim == 2:
        T_ref, origins = T_world_velo, T_world_velo[:3, 3]
        dirs = sensor_dirs @ T_world_velo[:3, :3].T
        margin_m = margin_rad = 0.0
    else:
        T_ref, origins = T_world_velo[len(T_world_velo) // 2], T_world_velo[:, :3, 3]
        dirs = np.einsum("nij,nj->ni", T_world_velo[:, :3, :3], sensor_dirs)
        margin_m = float(np.linalg.norm(origins - T_ref[:3, 3], axis=1).max())
        margin_rad = _rotation_angle(T_ref[:3, :3], T_world_velo[:, :3, :3])
    T_ref_world = np.linalg.inv(T_ref)
    corners = scene.corners() @ T_ref_world[:3, :3].T + T_ref_world[:3, 3]
    surface = trace(scene, origins, dirs, candidate_rays(corners, margin_m, margin_rad),
                    MAX_RANGE)
    rays = np.flatnonzero(surface.hit)
    xyz = surface.t[rays, None] * sensor_dirs[rays]
    intensity = shading.reflectance(surface.point[rays], surface.label[rays])
    points = np.column_stack([xyz, intensity]).astype(np.float32)
    return LidarScan(points, surface.label[rays], rays, surface.point[rays])
