"""Velodyne scan -> sparse depth map of image_02, per scan, against a plain reference.

Prints milliseconds per scan over the real sample's scans for:
  read              ``np.fromfile(..., dtype=np.float32)`` of the ``.bin``, nothing else
  plain             read + a plain vectorised projection written here: float64 homogeneous
                    points through ``P_rect_02 R_rect_00 T_cam0_velo``, camera z >= 0.1,
                    inside the image, round half up, z-buffer by ``np.minimum.at``
  monodepth2-style  read + the algorithm of monodepth2's ``generate_depth_map`` (written
                    from its description): LiDAR x >= 0, 1-based rounding, fancy
                    assignment, then a Python loop over the duplicated pixels
  geoprep           read + ``scan_depth(points, camera, None)`` (no compensation)
  geoprep+deskew    read + ``scan_depth`` with the frame's OXTS motion (deskew)
and the ratios geoprep/plain, geoprep/read, (geoprep+deskew)/plain, monodepth2/geoprep.
Before timing, the plain reference is checked to give geoprep's map (same valid pixels,
depths within 1e-3 m). Usage:
  python benchmarks/bench_depth.py [RAW_ROOT] [--repeat N]
RAW_ROOT defaults to ../shared/kitti_sample.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

import numpy as np

from geoprep.geometry.scan_depth import ScanMotion, scan_depth
from geoprep.kitti.calib import Calibration, load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.scan_motion import drive_motion
from geoprep.kitti.velodyne import load_velodyne

from bench_gravity import timings  # the script's folder is on sys.path

REPO = Path(__file__).resolve().parents[1]
CAMERA = 2
MIN_DEPTH = 0.1
GOAL_MS = {"geoprep": 1.5, "geoprep+deskew": 3.0}
"""Goals in ms/scan."""


def velo_to_image(calib: Calibration, camera: int = CAMERA) -> np.ndarray:
    """(3, 4) ``P_rect_0N @ R_rect_00 (4x4) @ T_cam0unrect_velo``: Velodyne -> pixels * z."""
    R_rect = np.eye(4)
    R_rect[:3, :3] = calib.R_rect_00
    return calib.camera(camera).P_rect @ R_rect @ calib.T_cam0unrect_velo


def read_scan(path: Path) -> np.ndarray:
    """(N, 4) float32 points: the plain read, no checks."""
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def homogeneous_pixels(points: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``(u z, v z, z)``: homogeneous (N, 4) points, reflectance -> 1."""
    h = points.astype(np.float64)
    h[:, 3] = 1.0
    return h @ P.T


def plain_depth(points: np.ndarray, P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The straightforward vectorised reference: (height, width) float32, 0 = no point."""
    width, height = size
    q = homogeneous_pixels(points, P)
    q = q[q[:, 2] >= MIN_DEPTH]
    z = q[:, 2]
    u = np.floor(q[:, 0] / z + 0.5).astype(np.int64)
    v = np.floor(q[:, 1] / z + 0.5).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, v[inside] * width + u[inside], z[inside])
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)


def monodepth2_style_depth(points: np.ndarray, P: np.ndarray, size: tuple[int, int]
                           ) -> np.ndarray:
    """monodepth2's ``generate_depth_map`` algorithm (camera z, its 1-based rounding).

    Duplicated pixels are found with ``np.unique`` (monodepth2 counts them with a
    ``Counter``, which is slower), then resolved one by one in Python.
    """
    width, height = size
    q = homogeneous_pixels(points[points[:, 0] >= 0], P)
    q[:, :2] /= q[:, 2:3]
    u = np.round(q[:, 0]).astype(np.int64) - 1
    v = np.round(q[:, 1]).astype(np.int64) - 1
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, z = u[inside], v[inside], q[inside, 2]
    depth = np.zeros((height, width))
    depth[v, u] = z
    flat = v * width + u
    pixels, counts = np.unique(flat, return_counts=True)
    for pixel in pixels[counts > 1]:
        hits = np.flatnonzero(flat == pixel)
        depth[v[hits[0]], u[hits[0]]] = z[hits].min()
    depth[depth < 0] = 0
    return depth


TIE_PX = 1e-3
"""Pixels: points whose exact u or v lies this close to a rounding boundary k + 1/2 may
round either way in geoprep's float32 projection (its error is ~1e-4 px)."""


def rounding_ties(points: np.ndarray, P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: points in front, at most a pixel outside the image, whose float64 u or
    v is within TIE_PX of k + 1/2."""
    q = homogeneous_pixels(points, P)
    front = q[:, 2] >= MIN_DEPTH
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = q[:, :2] / q[:, 2:3]
    near_image = ((uv >= -1) & (uv <= np.array(size))).all(axis=1)
    tie = (np.abs(uv - np.floor(uv) - 0.5) < TIE_PX).any(axis=1)
    return front & near_image & tie


def differing_pixels(a: np.ndarray, b: np.ndarray) -> int:
    """How many pixels are valid in only one of two depth maps."""
    return int(np.count_nonzero((a > 0) != (b > 0)))


def check_plain_matches_geoprep(paths: list[Path], P: np.ndarray, calib: Calibration
                                ) -> tuple[int, int]:
    """Assert that the reference and geoprep give the same valid pixels and depths.

    Exact float64 rounding and geoprep's float32 rounding may disagree for points at a
    rounding tie (within TIE_PX of k + 1/2); the maps are compared strictly with those
    points left out of both, and the full maps may differ only in the at most two pixels
    per tie point. Returns (tie points, pixels differing in the full maps) over all scans.
    """
    camera = calib.camera(CAMERA)
    ties = differ = 0
    for path in paths:
        points = load_velodyne(path)
        tie = rounding_ties(points, P, camera.S_rect)
        clean = points[~tie]
        ours, ref = scan_depth(clean, camera, None, MIN_DEPTH), plain_depth(clean, P, camera.S_rect)
        assert differing_pixels(ours, ref) == 0, f"{path.name}: valid pixels differ"
        error = float(np.abs(ours - ref).max())
        assert error <= 1e-3, f"{path.name}: depths differ by up to {error:.2e} m"
        full = differing_pixels(scan_depth(points, camera, None, MIN_DEPTH),
                                plain_depth(points, P, camera.S_rect))
        assert full <= 2 * np.count_nonzero(tie), f"{path.name}: {full} pixels differ"
        ties, differ = ties + int(np.count_nonzero(tie)), differ + full
    return ties, differ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("raw", nargs="?", type=Path, default=REPO.parent / "shared/kitti_sample")
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()

    drive = find_drives(args.raw)[0]
    calib = load_calibration(drive.date_dir)
    camera = calib.camera(CAMERA)
    frames = drive.frames("velodyne_points").tolist()
    paths = [drive.sensor_file("velodyne_points", f) for f in frames]
    motion = drive_motion(drive, True)
    motions: list[ScanMotion | None] = [motion.motion(f, calib) for f in frames]
    assert all(m is not None for m in motions), "a scan has no OXTS packet"
    P = velo_to_image(calib)
    ties, differ = check_plain_matches_geoprep(paths, P, calib)

    def each(fn: Callable[[int, Path], object]) -> Callable[[], None]:
        """A run of ``fn(index, path)`` over every scan."""
        def run() -> None:
            for i, path in enumerate(paths):
                fn(i, path)
        return run

    cases = {
        "read": each(lambda i, p: np.fromfile(p, dtype=np.float32)),
        "plain": each(lambda i, p: plain_depth(read_scan(p), P, camera.S_rect)),
        "monodepth2-style": each(
            lambda i, p: monodepth2_style_depth(read_scan(p), P, camera.S_rect)),
        "geoprep": each(lambda i, p: scan_depth(load_velodyne(p), camera, None)),
        "geoprep+deskew": each(lambda i, p: scan_depth(load_velodyne(p), camera, motions[i])),
    }
    n = len(paths)
    print(f"drive {drive.name}: {n} scans, image_0{CAMERA} {camera.S_rect[0]}x"
          f"{camera.S_rect[1]}, {args.repeat} runs of all scans each (best / median)")
    print(f"  check plain == geoprep: ok without the {ties} points within {TIE_PX:g} px of a "
          f"rounding tie\n    (same valid pixels, depths within 1e-3 m); full maps differ in "
          f"{differ} pixel(s) (float32 rounding)")
    best: dict[str, float] = {}
    for name, fn in cases.items():
        low, median = timings(fn, args.repeat)
        best[name] = low
        goal = f"   (goal <= {GOAL_MS[name]} ms)" if name in GOAL_MS else ""
        print(f"  {name:17s} {1e3 * low / n:7.3f} / {1e3 * median / n:7.3f} ms/scan{goal}")
    for label, top, bottom in (("geoprep / plain", "geoprep", "plain"),
                               ("geoprep / read", "geoprep", "read"),
                               ("(geoprep+deskew) / plain", "geoprep+deskew", "plain"),
                               ("monodepth2 / geoprep", "monodepth2-style", "geoprep")):
        print(f"  {label + ':':26s}{best[top] / best[bottom]:7.2f}x")


if __name__ == "__main__":
    main()
