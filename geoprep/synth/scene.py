"""The analytic street scene: a ground plane (road, sidewalk, terrain by lateral offset
from the path) and static objects placed, seeded, along both sides of the road.

Objects are boxes (upright, rotated about z), vertical cylinders and axis-aligned
ellipsoids, each with a Cityscapes train id and an albedo colour. All coordinates are
in the world frame (ENU, road plane z = 0). Labels are Cityscapes train ids.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from geoprep.synth.motion import MotionProfile, road_to_world, world_to_road
from geoprep.synth.seeding import rng_for

CLASS_NAMES = ("road", "sidewalk", "building", "wall", "fence", "pole", "traffic light",
               "traffic sign", "vegetation", "terrain", "sky", "person", "rider", "car",
               "truck", "bus", "train", "motorcycle", "bicycle")
"""Cityscapes train ids: ``CLASS_NAMES[id]``."""
(ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, TRAFFIC_LIGHT, TRAFFIC_SIGN, VEGETATION,
 TERRAIN, SKY) = range(11)
CAR, TRUCK = 13, 14

ROAD_HALF_WIDTH = 5.5
"""|lateral offset| below which the ground is road (m); the ego drives at offset 0."""
SIDEWALK_OUTER = 8.0
"""|lateral offset| below which (and above the road) the ground is sidewalk (m)."""
_GROUND_ALBEDO = {ROAD: (0.30, 0.30, 0.32), SIDEWALK: (0.60, 0.57, 0.53),
                  TERRAIN: (0.38, 0.46, 0.22)}
_MARKING_ALBEDO = (0.88, 0.88, 0.85)

CORNER_SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
"""(8, 3) corner signs of a box; corner i and j share an edge iff they differ in one sign."""
BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                      if np.count_nonzero(CORNER_SIGNS[i] != CORNER_SIGNS[j]) == 1])
"""(12, 2) corner index pairs of a box's edges."""


@dataclass(frozen=True, eq=False)
class Boxes:
    """B upright boxes. center (B, 3); half (B, 3) half-lengths along the box's own x
    (world direction ``yaw``), y, z; yaw (B,) rad; label (B,) uint8; color (B, 3)."""

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    label: np.ndarray
    color: np.ndarray

    def corners(self) -> np.ndarray:
        """(B, 8, 3) world corners, in :data:`CORNER_SIGNS` order."""
        local = CORNER_SIGNS[None] * self.half[:, None]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], -1) + self.center[:, None]


@dataclass(frozen=True, eq=False)
class Cylinders:
    """C vertical closed cylinders. axis (C, 2) x, y; z_range (C, 2) bottom, top;
    radius (C,); label (C,) uint8; color (C, 3)."""

    axis: np.ndarray
    z_range: np.ndarray
    radius: np.ndarray
    label: np.ndarray
    color: np.ndarray

    def corners(self) -> np.ndarray:
        """(C, 8, 3) corners of the axis-aligned bounding boxes."""
        low = np.column_stack([self.axis - self.radius[:, None], self.z_range[:, 0]])
        high = np.column_stack([self.axis + self.radius[:, None], self.z_range[:, 1]])
        return _aabb_corners(low, high)


@dataclass(frozen=True, eq=False)
class Ellipsoids:
    """E axis-aligned ellipsoids. center (E, 3); radii (E, 3); label (E,) uint8;
    color (E, 3)."""

    center: np.ndarray
    radii: np.ndarray
    label: np.ndarray
    color: np.ndarray

    def corners(self) -> np.ndarray:
        """(E, 8, 3) corners of the axis-aligned bounding boxes."""
        return _aabb_corners(self.center - self.radii, self.center + self.radii)


def _aabb_corners(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    mid, half = (low + high) / 2, (high - low) / 2
    return mid[:, None] + CORNER_SIGNS[None] * half[:, None]


@dataclass(frozen=True, eq=False)
class Scene:
    """The ground (defined by the drive's path) and the objects. Objects are numbered
    boxes first, then cylinders, then ellipsoids (:meth:`shapes` order)."""

    profile: MotionProfile
    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids

    def shapes(self) -> tuple[Boxes, Cylinders, Ellipsoids]:
        """The object sets, in object numbering order."""
        return self.boxes, self.cylinders, self.ellipsoids

    def corners(self) -> np.ndarray:
        """(M, 8, 3) world corners of a box enclosing each object (:data:`CORNER_SIGNS`
        order), for culling."""
        return np.concatenate([s.corners() for s in self.shapes()])

    def label(self) -> np.ndarray:
        """(M,) uint8 label of each object."""
        return np.concatenate([s.label for s in self.shapes()])

    def color(self) -> np.ndarray:
        """(M, 3) float64 albedo of each object."""
        return np.concatenate([s.color for s in self.shapes()])

    def to_json(self) -> list[dict]:
        """One JSON-ready dict per object, in object numbering order (floats exact)."""
        out = []
        b, c, e = self.shapes()
        for i in range(len(b.label)):
            out.append({"type": "box", "center": b.center[i].tolist(),
                        "half_size": b.half[i].tolist(), "yaw": float(b.yaw[i]),
                        **_json_common(b, i)})
        for i in range(len(c.label)):
            out.append({"type": "cylinder", "axis_xy": c.axis[i].tolist(),
                        "z_range": c.z_range[i].tolist(), "radius": float(c.radius[i]),
                        **_json_common(c, i)})
        for i in range(len(e.label)):
            out.append({"type": "ellipsoid", "center": e.center[i].tolist(),
                        "radii": e.radii[i].tolist(), **_json_common(e, i)})
        return out


def _json_common(shapes: Boxes | Cylinders | Ellipsoids, i: int) -> dict:
    label = int(shapes.label[i])
    return {"label": label, "class": CLASS_NAMES[label], "color": shapes.color[i].tolist()}


def ground_surface(profile: MotionProfile, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label (N,) uint8 and albedo (N, 3) of ground points at (N, 2) world x, y.

    Road within :data:`ROAD_HALF_WIDTH` of the path (with dashed lane lines at +-1.8 m
    and solid edge lines), sidewalk out to :data:`SIDEWALK_OUTER`, terrain beyond.
    """
    u, d = world_to_road(profile, xy)
    a = np.abs(d)
    label = np.where(a < ROAD_HALF_WIDTH, ROAD,
                     np.where(a < SIDEWALK_OUTER, SIDEWALK, TERRAIN)).astype(np.uint8)
    table = np.zeros((TERRAIN + 1, 3))
    for cls, rgb in _GROUND_ALBEDO.items():
        table[cls] = rgb
    albedo = table[label]
    marking = ((a > ROAD_HALF_WIDTH - 0.35) & (a < ROAD_HALF_WIDTH - 0.2)) | \
        ((np.abs(a - 1.8) < 0.075) & (np.mod(u, 9.0) < 3.0))
    albedo[marking] = _MARKING_ALBEDO
    return label, albedo


@dataclass
class _Builder:
    """Collects objects given in road coordinates (station u, lateral offset d)."""

    profile: MotionProfile
    rng: np.random.Generator
    boxes: list[tuple] = field(default_factory=list)
    cylinders: list[tuple] = field(default_factory=list)
    ellipsoids: list[tuple] = field(default_factory=list)

    def _place(self, u: float, d: float) -> tuple[np.ndarray, float]:
        xy, heading = road_to_world(self.profile, np.array([u]), np.array([d]))
        return xy[0], float(heading[0])

    def box(self, u: float, d: float, z: tuple[float, float], length: float, width: float,
            label: int, color: np.ndarray) -> None:
        """A box centred at (u, d), aligned with the path there, spanning heights ``z``."""
        xy, yaw = self._place(u, d)
        self.boxes.append(([xy[0], xy[1], (z[0] + z[1]) / 2],
                           [length / 2, width / 2, (z[1] - z[0]) / 2], yaw, label, color))

    def cylinder(self, u: float, d: float, z: tuple[float, float], radius: float, label: int,
                 color: np.ndarray) -> None:
        xy, _ = self._place(u, d)
        self.cylinders.append((xy, z, radius, label, color))

    def ellipsoid(self, u: float, d: float, z: float, radii: np.ndarray, label: int,
                  color: np.ndarray) -> None:
        xy, _ = self._place(u, d)
        self.ellipsoids.append(([xy[0], xy[1], z], radii, label, color))

    def jitter(self, rgb: tuple[float, float, float], amount: float = 0.06) -> np.ndarray:
        """``rgb`` with a little seeded variation, clipped to [0, 1]."""
        return np.clip(np.asarray(rgb) + self.rng.normal(0.0, amount, 3), 0.0, 1.0)

    def build(self) -> Scene:
        def cols(rows: list[tuple], dtypes: tuple) -> list[np.ndarray]:
            return [np.array([r[k] for r in rows], dtype=t).reshape(len(rows), *shape)
                    for k, (t, shape) in enumerate(dtypes)]

        f, u8 = np.float64, np.uint8
        boxes = Boxes(*cols(self.boxes, ((f, (3,)), (f, (3,)), (f, ()), (u8, ()), (f, (3,)))))
        cylinders = Cylinders(*cols(self.cylinders,
                                    ((f, (2,)), (f, (2,)), (f, ()), (u8, ()), (f, (3,)))))
        ellipsoids = Ellipsoids(*cols(self.ellipsoids,
                                      ((f, (3,)), (f, (3,)), (u8, ()), (f, (3,)))))
        return Scene(self.profile, boxes, cylinders, ellipsoids)


_FACADES = ((0.72, 0.55, 0.42), (0.80, 0.76, 0.66), (0.55, 0.55, 0.58), (0.62, 0.40, 0.32),
            (0.85, 0.82, 0.74))
_PAINTS = ((0.65, 0.06, 0.05), (0.10, 0.20, 0.55), (0.82, 0.82, 0.82), (0.08, 0.08, 0.09),
           (0.45, 0.46, 0.50), (0.18, 0.40, 0.22), (0.80, 0.60, 0.10))


def _building_row(b: _Builder, side: int, u_range: tuple[float, float],
                  setback: tuple[float, float], length: tuple[float, float],
                  height: tuple[float, float], gap_prob: float) -> None:
    """Facade boxes along one side (``side`` +1 left, -1 right); fences, walls in gaps."""
    rng = b.rng
    u = u_range[0] + rng.uniform(-10.0, 0.0)
    while u < u_range[1]:
        size = rng.uniform(*length)
        depth, front = rng.uniform(8.0, 14.0), rng.uniform(*setback)
        b.box(u + size / 2, side * (front + depth / 2), (0.0, rng.uniform(*height)), size,
              depth, BUILDING, b.jitter(_FACADES[rng.integers(len(_FACADES))]))
        u += size
        gap = rng.uniform(5.0, 12.0) if rng.random() < gap_prob else rng.uniform(0.3, 1.5)
        filler = rng.random()
        if gap > 4.0 and filler < 0.75:
            label, thick, top = (FENCE, 0.08, rng.uniform(1.1, 1.8)) if filler < 0.5 else \
                (WALL, 0.3, rng.uniform(1.0, 2.2))
            b.box(u + gap / 2, side * (front + thick / 2), (0.0, top), gap, thick, label,
                  b.jitter((0.42, 0.33, 0.24) if label == FENCE else (0.60, 0.60, 0.56)))
        u += gap


def _parked_vehicles(b: _Builder, side: int, u_range: tuple[float, float],
                     truck_after: float) -> None:
    """Parked cars (body + cabin) along one road edge; a truck beyond ``truck_after``
    (and now and then elsewhere)."""
    rng, truck_due = b.rng, True
    u = u_range[0] + rng.uniform(0.0, 8.0)
    while u < u_range[1]:
        truck = rng.random() < 0.05 or (truck_due and u > truck_after)
        truck_due &= not truck
        length = rng.uniform(7.0, 9.0) if truck else rng.uniform(3.9, 4.7)
        width = 2.45 if truck else rng.uniform(1.7, 1.85)
        d = side * (ROAD_HALF_WIDTH - 0.3 - width / 2)
        u_mid = u + length / 2
        if truck:
            paint = b.jitter((0.85, 0.85, 0.82), 0.04)
            b.box(u_mid - 0.12 * length, d, (0.5, 3.4), 0.76 * length, width, TRUCK, paint)
            b.box(u_mid + 0.38 * length, d, (0.4, 2.6), 0.22 * length, width, TRUCK,
                  b.jitter((0.2, 0.3, 0.6)))
        else:
            paint = b.jitter(_PAINTS[rng.integers(len(_PAINTS))], 0.03)
            b.box(u_mid, d, (0.12, 0.95), length, width, CAR, paint)
            b.box(u_mid - 0.08 * length, d, (0.95, 1.45), 0.55 * length, 0.9 * width, CAR,
                  0.5 * paint + 0.05)
        u += length + (rng.uniform(10.0, 25.0) if rng.random() < 0.3 else rng.uniform(1.0, 7.0))


def _poles(b: _Builder, side: int, u_range: tuple[float, float]) -> None:
    """Poles on the sidewalk; some carry a sign plate facing the traffic or a light."""
    rng = b.rng
    u = u_range[0] + rng.uniform(0.0, 15.0)
    d = side * (ROAD_HALF_WIDTH + 0.5)
    while u < u_range[1]:
        radius, top = rng.uniform(0.07, 0.12), rng.uniform(4.5, 7.5)
        b.cylinder(u, d, (0.0, top), radius, POLE, b.jitter((0.50, 0.50, 0.53), 0.04))
        kind = rng.random()
        if kind < 0.4:
            z = rng.uniform(2.2, 2.8)
            b.box(u - radius - 0.03, d, (z - 0.3, z + 0.3), 0.04, 0.6, TRAFFIC_SIGN,
                  b.jitter((0.15, 0.30, 0.75) if rng.random() < 0.5 else (0.80, 0.15, 0.12)))
        elif kind < 0.55:
            b.box(u - radius - 0.16, d, (top - 1.0, top - 0.1), 0.3, 0.3, TRAFFIC_LIGHT,
                  b.jitter((0.12, 0.12, 0.10), 0.02))
        u += rng.uniform(15.0, 30.0)


def _vegetation(b: _Builder, side: int, u_range: tuple[float, float]) -> None:
    """Trees (trunk + crown) and bushes on the terrain strip."""
    rng = b.rng
    u = u_range[0] + rng.uniform(0.0, 8.0)
    while u < u_range[1]:
        d = side * rng.uniform(SIDEWALK_OUTER + 0.6, SIDEWALK_OUTER + 1.6)
        leaves = b.jitter((0.22, 0.42, 0.14), 0.04)
        if rng.random() < 0.6:
            trunk = rng.uniform(1.8, 3.0)
            radii = np.array([rng.uniform(1.4, 2.4), rng.uniform(1.4, 2.4), rng.uniform(1.3, 2.3)])
            b.cylinder(u, d, (0.0, trunk + 0.5), rng.uniform(0.12, 0.25), VEGETATION,
                       b.jitter((0.35, 0.25, 0.15), 0.03))
            b.ellipsoid(u, d, trunk + 0.8 * radii[2], radii, VEGETATION, leaves)
        else:
            radii = np.array([rng.uniform(0.6, 1.3), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9)])
            b.ellipsoid(u, d, 0.25, radii, VEGETATION, leaves)
        u += rng.uniform(6.0, 20.0)


def build_scene(profile: MotionProfile, seed: int, u_range: tuple[float, float]) -> Scene:
    """The seeded street for stations ``u_range`` (m along the road axis): two rows of
    buildings per side, parked cars (at least one truck on the left), poles with signs
    and lights, trees and bushes."""
    b = _Builder(profile, rng_for(seed, "scene"))
    for side in (1, -1):
        _building_row(b, side, u_range, (10.5, 12.5), (8.0, 22.0), (5.0, 16.0), 0.35)
        _building_row(b, side, u_range, (26.0, 32.0), (15.0, 35.0), (10.0, 25.0), 0.1)
        _parked_vehicles(b, side, u_range,
                         truck_after=u_range[0] + 55.0 if side > 0 else math.inf)
        _poles(b, side, u_range)
        _vegetation(b, side, u_range)
    return b.build()
