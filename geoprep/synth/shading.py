"""Procedural texture, Lambertian shading, sky colour and LiDAR reflectance.

Texture is a function of the 3D world surface point only (three octaves of hashed
cell noise), so stereo and temporal views of a surface agree. Octaves finer than a
pixel's footprint fade to their mean to limit aliasing.
"""

from __future__ import annotations

import numpy as np

from geoprep.synth.scene import (BUILDING, CAR, FENCE, POLE, ROAD, SIDEWALK, TERRAIN,
                                 TRAFFIC_LIGHT, TRAFFIC_SIGN, TRUCK, VEGETATION, WALL)

SUN = (np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])).astype(np.float32)
"""Unit world direction towards the sun."""
AMBIENT = 0.42
"""Share of light that reaches every surface regardless of its orientation."""
_OCTAVES = ((0.06, 0.40), (0.23, 0.35), (0.90, 0.25))  # (cell size m, weight)
_LATTICE_SHIFT = np.array([0.371, 0.613, 0.287], dtype=np.float32)  # z = 0 off boundaries
_HASH = np.array([0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D], dtype=np.uint32)
_MIX = ((16, np.uint32(0x7FEB352D)), (15, np.uint32(0x846CA68B)))  # lowbias32 rounds
_SKY_HORIZON = np.array([0.86, 0.90, 0.95])
_SKY_ZENITH = np.array([0.42, 0.58, 0.86])
_WINDOW = np.array([0.10, 0.13, 0.18])
_CLASS_REFLECTANCE = {ROAD: 0.22, SIDEWALK: 0.30, BUILDING: 0.35, WALL: 0.32, FENCE: 0.20,
                      POLE: 0.45, TRAFFIC_LIGHT: 0.50, TRAFFIC_SIGN: 0.90, VEGETATION: 0.18,
                      TERRAIN: 0.15, CAR: 0.40, TRUCK: 0.45}
_REFLECTANCE = np.full(19, 0.3)
_REFLECTANCE[list(_CLASS_REFLECTANCE)] = list(_CLASS_REFLECTANCE.values())


def cell_noise(points: np.ndarray, cell: float, salt: int) -> np.ndarray:
    """(N,) float32 in [0, 1): a hash of the ``cell``-sized lattice cell of each (N, 3)
    world point (float32 is plenty); ``salt`` selects an independent pattern."""
    q = np.floor(points * np.float32(1.0 / cell) + _LATTICE_SHIFT).astype(np.int32)
    q = q.view(np.uint32)
    h = q[:, 0] * _HASH[0] + q[:, 1] * _HASH[1] + q[:, 2] * _HASH[2] + np.uint32(salt)
    for shift, factor in _MIX:
        h ^= h >> np.uint32(shift)
        h *= factor
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(2.0**-24)


def texture(points: np.ndarray, footprint: np.ndarray | float) -> np.ndarray:
    """(N,) float32 texture value in [0, 1] at (N, 3) world points. ``footprint`` (N,)
    or scalar: size (m) of the sample on the surface; octaves with cells below twice
    the footprint fade to 0.5 (0 keeps every octave)."""
    points = points.astype(np.float32)
    footprint = np.asarray(footprint, dtype=np.float32)
    tex = np.full(len(points), 0.5, dtype=np.float32)
    for salt, (cell, weight) in enumerate(_OCTAVES):
        with np.errstate(divide="ignore"):
            fade = np.clip(np.float32(cell) / footprint - np.float32(1.0), 0.0, 1.0)
        tex += np.float32(weight) * fade * (cell_noise(points, cell, salt) - np.float32(0.5))
    return tex


def _windows(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) bool: facade points (N, 3) with normals (N, 3) inside a window of a grid."""
    along = points[:, 0] * -normals[:, 1] + points[:, 1] * normals[:, 0]
    col, row = np.mod(along / 3.1, 1.0), np.mod(points[:, 2] / 3.2, 1.0)
    return ((np.abs(normals[:, 2]) < 0.5) & (points[:, 2] > 1.0)
            & (col > 0.25) & (col < 0.75) & (row > 0.35) & (row < 0.8))


def shade(points: np.ndarray, normals: np.ndarray, albedo: np.ndarray, labels: np.ndarray,
          footprint: np.ndarray | float) -> np.ndarray:
    """(N, 3) float32 linear RGB in [0, 1] of surface points (N, 3) with unit normals
    (N, 3), albedo (N, 3) and labels (N,): textured albedo (facade windows on buildings)
    times ambient + diffuse sunlight."""
    colour = albedo.astype(np.float32)
    facade = np.flatnonzero(labels == BUILDING)
    colour[facade[_windows(points[facade], normals[facade])]] = _WINDOW
    light = AMBIENT + (1.0 - AMBIENT) * np.clip(normals.astype(np.float32) @ SUN, 0.0, None)
    modulation = 0.55 + 0.9 * texture(points, footprint)
    return np.clip(colour * (modulation * light)[:, None], 0.0, 1.0)


def sky(dirs: np.ndarray) -> np.ndarray:
    """(N, 3) float32 sky colour for (N, 3) world ray directions (by elevation)."""
    up = np.clip(dirs[:, 2] / np.linalg.norm(dirs, axis=1), 0.0, 1.0) ** 0.6
    return (_SKY_HORIZON + up[:, None] * (_SKY_ZENITH - _SKY_HORIZON)).astype(np.float32)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """float RGB in [0, 1] -> uint8."""
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def reflectance(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(N,) float32 LiDAR reflectance in [0, 1]: a class value, +-20 % by texture."""
    variation = 0.8 + 0.4 * cell_noise(points.astype(np.float32), 0.25, salt=7)
    return np.clip(_REFLECTANCE[labels] * variation, 0.0, 1.0).astype(np.float32)
