"""Rendering of one rectified pinhole camera: colour, camera-z depth and labels.

Pixel (u, v) (0-based, centres at integers) views the ray ``K^-1 [u, v, 1]`` of the
camera frame (x right, y down, z forward); its ray parameter is the camera-z depth.
Each object is only tested against the pixels of its projected bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from geoprep.synth import shading
from geoprep.synth.raycast import trace
from geoprep.synth.scene import BOX_EDGES, Scene

NEAR = 0.05
"""Near plane (m) used to clip bounding boxes before projecting them."""
MAX_DEPTH = 300.0
"""Surfaces deeper than this (m) are rendered as sky (depth 0)."""


@dataclass(frozen=True, eq=False)
class CameraImage:
    """rgb (H, W, 3) uint8; depth (H, W) float32 camera-z (m), 0 = no surface;
    labels (H, W) uint8 train ids."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H * W, 3) camera-frame rays ``K^-1 [u, v, 1]`` (z = 1), row-major over (v, u)."""
    width, height = size
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x.ravel(), y.ravel(), np.ones(width * height)], -1)


def pixel_rects(corners_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(M, 4) int (u0, u1, v0, v1) inclusive pixel rectangles enclosing the projection of
    each convex hull of (M, 8, 3) camera-frame box corners, clipped at :data:`NEAR`;
    u0 > u1 or v0 > v1 where nothing is in front of the camera."""
    a, b = corners_cam[:, BOX_EDGES[:, 0]], corners_cam[:, BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR) * (zb - NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crosses, (NEAR - za) / (zb - za), 0.0)
    points = np.concatenate([corners_cam, a + s[..., None] * (b - a)], axis=1)
    valid = np.concatenate([corners_cam[..., 2] >= NEAR, crosses], axis=1)
    uvw = points @ K.T
    z = np.where(valid, uvw[..., 2], 1.0)
    u, v = uvw[..., 0] / z, uvw[..., 1] / z
    width, height = size
    u0 = np.floor(np.where(valid, u, np.inf).min(axis=1))
    u1 = np.ceil(np.where(valid, u, -np.inf).max(axis=1))
    v0 = np.floor(np.where(valid, v, np.inf).min(axis=1))
    v1 = np.ceil(np.where(valid, v, -np.inf).max(axis=1))
    rects = np.stack([np.clip(u0, 0, width), np.clip(u1, -1, width - 1),
                      np.clip(v0, 0, height), np.clip(v1, -1, height - 1)], -1)
    return rects.astype(np.int64)


def rect_pixels(rect: np.ndarray, width: int) -> np.ndarray:
    """Flat row-major indices of the pixels of one (u0, u1, v0, v1) rectangle."""
    u0, u1, v0, v1 = rect
    if u0 > u1 or v0 > v1:
        return np.empty(0, dtype=np.int64)
    return (np.arange(v0, v1 + 1)[:, None] * width + np.arange(u0, u1 + 1)).ravel()


@lru_cache(maxsize=4)
def _cached_rays(K_bytes: bytes, size: tuple[int, int]) -> np.ndarray:
    rays = pixel_rays(np.frombuffer(K_bytes).reshape(3, 3), size)
    rays.setflags(write=False)
    return rays


def render_camera(scene: Scene, K: np.ndarray, size: tuple[int, int],
                  T_world_cam: np.ndarray) -> CameraImage:
    """Render the camera with intrinsics K (3, 3), image ``size`` (width, height) and
    pose T_world_cam (4, 4) (rotation block applied as given, its exact inverse used
    to bring the scene into the camera frame)."""
    width, height = size
    dirs = _cached_rays(np.ascontiguousarray(K, dtype=np.float64).tobytes(), size) \
        @ T_world_cam[:3, :3].T
    T_cam_world = np.linalg.inv(T_world_cam)
    corners = scene.corners() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    candidates = [rect_pixels(r, width) for r in pixel_rects(corners, K, size)]
    surface = trace(scene, T_world_cam[:3, 3], dirs, candidates, MAX_DEPTH)
    hit = surface.hit
    length = np.linalg.norm(dirs, axis=1)
    cosine = np.abs(np.einsum("ij,ij->i", surface.normal, dirs)) / length
    depth = np.where(hit, surface.t, 0.0)
    footprint = depth * length / K[0, 0] / np.sqrt(np.maximum(cosine, 0.05))
    rgb = shading.shade(surface.point, surface.normal, surface.albedo, surface.label, footprint)
    sky = np.flatnonzero(~hit)
    rgb[sky] = shading.sky(dirs[sky])
    return CameraImage(shading.to_uint8(rgb).reshape(height, width, 3),
                       depth.astype(np.float32).reshape(height, width),
                       surface.label.reshape(height, width))
