"""Stage outputs against the truth of a synthetic drive (``<synth_root>/truth/<drive>/``):
the checks that ``geoprep demo`` prints and bounds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
from scipy.ndimage import maximum_filter, minimum_filter

from geoprep.geometry.rotations import angle_between_deg
from geoprep.io.depth_png import read_depth_png
from geoprep.segment.categories import VOID, category_map
from geoprep.workdir import depth_png_path
from geoprep.workdir import mask_path


def gravity_errors_deg(gravity_file: Path, drive: str, truth_dir: Path) -> dict[str, float]:
    """Largest angle (deg) between each stored estimate and the truth, over the packets
    of ``drive``."""
    table = pq.read_table(gravity_file, filters=[("drive", "=", drive)]).sort_by("frame")
    truth = np.load(truth_dir / "gravity_cam_oxts.npy", allow_pickle=False)
    frames = table.column("frame").to_numpy()
    errors = {}
    for method, column in (("attitude", "gravity_cam_attitude"), ("accel", "gravity_cam_accel")):
        ours = np.asarray(table.column(column).to_pylist(), dtype=np.float64)
        errors[method] = float(angle_between_deg(ours, truth[frames]).max())
    return errors


def depth_agreement(depth: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per valid inner pixel: is the LiDAR depth within the dense truth's 3x3 range
    (+-0.2%; a point lands within half a pixel of the centre), and its error (m).

    Shape: (H, W) sparse depth, (H, W) dense truth -> (M,) bool, (M,) float.
    """
    rows, cols = np.nonzero(depth[1:-1, 1:-1])
    rows, cols = rows + 1, cols + 1
    z = depth[rows, cols]
    lo = minimum_filter(truth, size=3)[rows, cols]
    hi = maximum_filter(truth, size=3)[rows, cols]
    tol = 2e-3 * hi + 1e-3
    return (z >= lo - tol) & (z <= hi + tol), np.abs(z - truth[rows, cols])


def depth_check(workdir: Path, drive: str, truth_dir: Path, frames: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`depth_agreement` of every camera-2 depth map of ``drive``, concatenated:
    (M,) bool within the truth's range, (M,) error (m) of those within."""
    within, errors = [], []
    for frame in range(frames):
        ours = read_depth_png(depth_png_path(workdir, drive, 2, frame))
        truth = np.load(truth_dir / "depth_02" / f"{frame:010d}.npy", allow_pickle=False)
        ok, error = depth_agreement(ours, truth)
        within.append(ok)
        errors.append(error[ok])
    return np.concatenate(within), np.concatenate(errors)


def mask_counts(workdir: Path, drive: str, truth_dir: Path, frames: int) -> tuple[int, int]:
    """Labelled camera-2 pixels of ``drive`` whose mask category is the truth's, and all
    labelled pixels."""
    categories = category_map("cityscapes19")
    right = labelled = 0
    for frame in range(frames):
        ours = cv2.imread(str(mask_path(workdir, drive, 2, frame)), cv2.IMREAD_UNCHANGED)
        truth = categories.to_categories(cv2.imread(
            str(truth_dir / "labels_02" / f"{frame:010d}.png"), cv2.IMREAD_UNCHANGED))
        valid = truth != VOID
        right += int(np.count_nonzero(ours[valid] == truth[valid]))
        labelled += int(np.count_nonzero(valid))
    return right, labelled
