"""Ray casting against the analytic scene, in float64 and fully vectorised.

Rays are ``origin + t * direction`` in the world frame; each ray may have its own
origin (``origins`` (N, 3)) or all share one (``(3,)``). Directions need not be unit:
``t`` is in units of the direction's length, so camera rays ``R K^-1 [u, v, 1]`` give
``t`` = camera-z depth. Culling is the caller's job: it passes, per object, the indices
of the rays that may hit it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoprep.synth.scene import ROAD, SKY, Boxes, Cylinders, Ellipsoids, Scene, ground_surface

EPS = 1e-9
"""Smallest accepted ray parameter."""
NO_HIT, GROUND = -1, -2
"""Object ids of :class:`Surface` besides objects 0..M-1."""


def _columns(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.asarray(a)
    return a[..., 0], a[..., 1], a[..., 2]


def ground_t(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(N,) ray parameter of the plane z = 0 seen from above (inf where missed)."""
    oz, dz = np.asarray(origins)[..., 2], dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -oz / dz
    return np.where((dz < 0) & (oz > 0), t, np.inf)


def _entry(b: np.ndarray, c: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Smaller root of ``a t^2 + 2 b t + c`` for rays starting outside (c > 0), approaching
    (b < 0); inf otherwise. Uses the cancellation-free form ``c / (-b + sqrt(b^2 - a c))``."""
    disc = b * b - a * c
    ok = (disc >= 0) & (b < 0) & (c > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = c / (np.sqrt(np.where(ok, disc, 0.0)) - b)
    return np.where(ok, t, np.inf)


def box_t(o: np.ndarray, d: np.ndarray, center: np.ndarray, half: np.ndarray,
          yaw: float) -> np.ndarray:
    """(K,) entry parameter of rays (o (K, 3) or (3,), d (K, 3)) into one box."""
    c, s = np.cos(yaw), np.sin(yaw)
    rx, ry, rz = _columns(np.asarray(o) - center)
    dx, dy, dz = _columns(d)
    local_o = (c * rx + s * ry, c * ry - s * rx, rz)
    local_d = (c * dx + s * dy, c * dy - s * dx, dz)
    near, far = np.full(len(d), -np.inf), np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for lo, ld, h in zip(local_o, local_d, half):
            inv = 1.0 / ld
            t1, t2 = (-h - lo) * inv, (h - lo) * inv
            near = np.maximum(near, np.minimum(t1, t2))
            far = np.minimum(far, np.maximum(t1, t2))
    return np.where((near <= far) & (near > EPS), near, np.inf)


def cylinder_t(o: np.ndarray, d: np.ndarray, axis: np.ndarray, z_range: np.ndarray,
               radius: float) -> np.ndarray:
    """(K,) entry parameter of rays into one closed vertical cylinder (side or caps)."""
    ox, oy, oz = _columns(o)
    dx, dy, dz = _columns(d)
    px, py = ox - axis[0], oy - axis[1]
    side = _entry(px * dx + py * dy, px * px + py * py - radius * radius, dx * dx + dy * dy)
    z = oz + side * dz
    best = np.where((z >= z_range[0]) & (z <= z_range[1]), side, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for cap in z_range:
            t = (cap - oz) / dz
            qx, qy = px + t * dx, py + t * dy
            ok = (t > EPS) & (qx * qx + qy * qy <= radius * radius)
            best = np.where(ok & (t < best), t, best)
    return best


def ellipsoid_t(o: np.ndarray, d: np.ndarray, center: np.ndarray,
                radii: np.ndarray) -> np.ndarray:
    """(K,) entry parameter of rays into one axis-aligned ellipsoid."""
    p = (np.asarray(o) - center) / radii
    q = d / radii
    p = np.broadcast_to(p, q.shape)
    return _entry(np.einsum("ij,ij->i", p, q), np.einsum("ij,ij->i", p, p) - 1.0,
                  np.einsum("ij,ij->i", q, q))


def _object_t(scene: Scene, k: int, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    boxes, cylinders, ellipsoids = scene.shapes()
    if k < len(boxes.label):
        return box_t(o, d, boxes.center[k], boxes.half[k], boxes.yaw[k])
    k -= len(boxes.label)
    if k < len(cylinders.label):
        return cylinder_t(o, d, cylinders.axis[k], cylinders.z_range[k], cylinders.radius[k])
    k -= len(cylinders.label)
    return ellipsoid_t(o, d, ellipsoids.center[k], ellipsoids.radii[k])


def nearest_hits(scene: Scene, origins: np.ndarray, dirs: np.ndarray,
                 candidates: Sequence[np.ndarray], max_t: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest surface along each of N rays.

    Args:
        origins: (N, 3) or (3,) world ray origins; dirs: (N, 3) world directions.
        candidates: per object (scene numbering), int indices of the rays to test.
        max_t: surfaces farther than this ray parameter count as no hit.
    Returns:
        t (N,) float64 (inf: no hit) and object id (N,) int32 (:data:`GROUND`,
        :data:`NO_HIT` or the object number).
    """
    per_ray = np.ndim(origins) == 2
    best = ground_t(origins, dirs)
    ids = np.where(np.isfinite(best), GROUND, NO_HIT).astype(np.int32)
    for k, rays in enumerate(candidates):
        if len(rays) == 0:
            continue
        t = _object_t(scene, k, origins[rays] if per_ray else origins, dirs[rays])
        closer = t < best[rays]
        best[rays[closer]] = t[closer]
        ids[rays[closer]] = k
    far = best > max_t
    best[far], ids[far] = np.inf, NO_HIT
    return best, ids


@dataclass(frozen=True, eq=False)
class Surface:
    """What each of N rays hit. t (N,) ray parameter (inf: none); ids (N,) object id;
    point (N, 3) world hit point (the origin where nothing was hit), normal (N, 3) unit
    world normal and albedo (N, 3) (zeros where nothing was hit); label (N,) uint8
    train id (sky where nothing was hit)."""

    t: np.ndarray
    ids: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    label: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool: the ray hit a surface within range."""
        return self.ids != NO_HIT


def _box_normals(boxes: Boxes, k: np.ndarray, p: np.ndarray) -> np.ndarray:
    c, s = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
    r = p - boxes.center[k]
    half = boxes.half[k]
    qx = (c * r[:, 0] + s * r[:, 1]) / half[:, 0]
    qy = (c * r[:, 1] - s * r[:, 0]) / half[:, 1]
    qz = r[:, 2] / half[:, 2]
    ax, ay, az = np.abs(qx), np.abs(qy), np.abs(qz)
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    nx = np.where(on_x, np.sign(qx), 0.0)
    ny = np.where(on_y, np.sign(qy), 0.0)
    nz = np.where(on_x | on_y, 0.0, np.sign(qz))
    return np.stack([c * nx - s * ny, s * nx + c * ny, nz], -1)


def _cylinder_normals(cylinders: Cylinders, k: np.ndarray, p: np.ndarray) -> np.ndarray:
    radial = p[:, :2] - cylinders.axis[k]
    dist = np.linalg.norm(radial, axis=1)
    bottom, top = cylinders.z_range[k].T
    to_bottom, to_top = np.abs(p[:, 2] - bottom), np.abs(p[:, 2] - top)
    on_cap = np.minimum(to_bottom, to_top) < np.abs(dist - cylinders.radius[k])
    side = radial / np.maximum(dist, 1e-12)[:, None]
    return np.column_stack([np.where(on_cap[:, None], 0.0, side),
                            np.where(on_cap, np.where(to_top < to_bottom, 1.0, -1.0), 0.0)])


def _ellipsoid_normals(ellipsoids: Ellipsoids, k: np.ndarray, p: np.ndarray) -> np.ndarray:
    g = (p - ellipsoids.center[k]) / ellipsoids.radii[k] ** 2
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def trace(scene: Scene, origins: np.ndarray, dirs: np.ndarray,
          candidates: Sequence[np.ndarray], max_t: float) -> Surface:
    """:func:`nearest_hits`, then the hit points, normals, albedo and labels."""
    t, ids = nearest_hits(scene, origins, dirs, candidates, max_t)
    hit = ids != NO_HIT
    point = origins + np.where(hit, t, 0.0)[:, None] * dirs
    # Per-id tables, indexed by id + 2 (GROUND -> 0, NO_HIT -> 1, objects -> 2..).
    label = np.concatenate([[ROAD, SKY], scene.label()]).astype(np.uint8)[ids + 2]
    albedo = np.concatenate([np.zeros((2, 3)), scene.color()])[ids + 2]
    normal = np.zeros_like(point)
    ground = np.flatnonzero(ids == GROUND)
    label[ground], albedo[ground] = ground_surface(scene.profile, point[ground, :2])
    normal[ground, 2] = 1.0
    start = 0
    for shapes, normals in zip(scene.shapes(),
                               (_box_normals, _cylinder_normals, _ellipsoid_normals)):
        count = len(shapes.label)
        sel = np.flatnonzero((ids >= start) & (ids < start + count))
        if len(sel):
            normal[sel] = normals(shapes, ids[sel] - start, point[sel])
        start += count
    return Surface(t, ids, point, normal, albedo, label)
