"""Stage ``demo``: the main job on the embedded default, checked against known truth.

Synthesises a KITTI raw drive (rolling LiDAR) into ``<workdir>/synthetic``, runs the
gravity, depth and segment (with the committed demo segmenter) stages on it, and
compares their outputs with the synthetic truth. Later stages extend this chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
from scipy.ndimage import maximum_filter, minimum_filter

from geoprep.geometry.rotations import angle_between_deg
from geoprep.io.depth_png import read_depth_png
from geoprep.models import DEMO_SEGMENTER
from geoprep.segment.categories import VOID, category_map
from geoprep.stages.depth import DepthOptions, DepthSummary, depth_png_path, run_depth
from geoprep.stages.gravity import GravityOptions, GravitySummary, run_gravity
from geoprep.stages.segment import SegmentOptions, SegmentSummary, mask_path, run_segment
from geoprep.stages.synth import SynthSummary, run_synth

SYNTH_DIR = "synthetic"
GRAVITY_TOLERANCE_DEG = 1e-6
DEPTH_AGREEMENT = 0.97
MASK_AGREEMENT = 0.95
SEGMENTER_SIZE = (1242, 375)
"""The frame size the demo segmenter was trained at; the mask bound applies at it only."""


@dataclass(frozen=True)
class DemoSummary:
    """The stages' summaries and the truth checks."""

    synth: SynthSummary
    gravity: GravitySummary
    depth: DepthSummary
    segment: SegmentSummary
    max_error_deg: dict[str, float]
    depth_agreement: float
    depth_median_error_m: float
    mask_agreement: float

    @property
    def mask_bounded(self) -> bool:
        """Whether the mask bound applies: frames of the segmenter's training size."""
        return self.synth.size == SEGMENTER_SIZE

    @property
    def passed(self) -> bool:
        return (max(self.max_error_deg.values()) <= GRAVITY_TOLERANCE_DEG
                and self.depth_agreement >= DEPTH_AGREEMENT
                and (not self.mask_bounded or self.mask_agreement >= MASK_AGREEMENT))


def gravity_errors_deg(gravity_file: Path, truth_dir: Path) -> dict[str, float]:
    """Largest angle (deg) between each stored estimate and the truth, over all packets."""
    table = pq.read_table(gravity_file).sort_by("frame")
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


def mask_agreement(workdir: Path, drive: str, truth_dir: Path, frames: int) -> float:
    """Share of the labelled camera-2 pixels whose mask category is the truth's."""
    categories = category_map("cityscapes19")
    right = labelled = 0
    for frame in range(frames):
        name = f"{frame:010d}.png"
        ours = cv2.imread(str(mask_path(workdir, drive, 2, frame)), cv2.IMREAD_UNCHANGED)
        truth = categories.to_categories(
            cv2.imread(str(truth_dir / "labels_02" / name), cv2.IMREAD_UNCHANGED))
        valid = truth != VOID
        right += int(np.count_nonzero(ours[valid] == truth[valid]))
        labelled += int(np.count_nonzero(valid))
    return right / labelled


def run_demo(workdir: Path, frames: int = 10, size: tuple[int, int] = (1242, 375),
             seed: int = 0, progress: bool = True) -> DemoSummary:
    """Synthesise a drive in the workdir, run gravity, depth and segment, compare with
    the truth."""
    synth = run_synth(workdir / SYNTH_DIR, frames=frames, size=size, seed=seed,
                      progress=progress)
    gravity = run_gravity(synth.root, workdir, GravityOptions(preview=2), progress=progress)
    depth = run_depth(synth.root, workdir, DepthOptions(preview=2, force=True),
                      progress=progress)
    segment = run_segment(synth.root, workdir,
                          SegmentOptions(model=DEMO_SEGMENTER, preview=2, force=True),
                          progress=progress)
    within, errors = [], []
    for frame in range(frames):
        ours = read_depth_png(depth_png_path(workdir, synth.drive_dir.name, 2, frame))
        truth = np.load(synth.truth_dir / "depth_02" / f"{frame:010d}.npy", allow_pickle=False)
        ok, error = depth_agreement(ours, truth)
        within.append(ok)
        errors.append(error[ok])
    return DemoSummary(synth=synth, gravity=gravity, depth=depth, segment=segment,
                       max_error_deg=gravity_errors_deg(gravity.output, synth.truth_dir),
                       depth_agreement=float(np.concatenate(within).mean()),
                       depth_median_error_m=float(np.median(np.concatenate(errors))),
                       mask_agreement=mask_agreement(workdir, synth.drive_dir.name,
                                                     synth.truth_dir, frames))


def format_summary(summary: DemoSummary) -> str:
    """The stage summaries and the truth checks."""
    from geoprep.stages import depth, gravity, segment, synth

    errors = ", ".join(f"{m} {e:.2e} deg" for m, e in summary.max_error_deg.items())
    return "\n".join([
        synth.format_summary(summary.synth), gravity.format_summary(summary.gravity),
        depth.format_summary(summary.depth), segment.format_summary(summary.segment),
        "truth check:",
        f"  gravity: largest error vs the synthetic truth: {errors} "
        f"(bound {GRAVITY_TOLERANCE_DEG:g} deg)",
        f"  depth: {100 * summary.depth_agreement:.2f}% of LiDAR pixels within the analytic "
        f"depth's 3x3 range (bound {100 * DEPTH_AGREEMENT:.0f}%; the rest are points the "
        f"camera cannot see), median error {1000 * summary.depth_median_error_m:.1f} mm",
        f"  masks: {100 * summary.mask_agreement:.2f}% of labelled image_02 pixels in the "
        f"true category " + (f"(bound {100 * MASK_AGREEMENT:.0f}%)" if summary.mask_bounded
                             else "(not bounded: the demo segmenter was trained at "
                                  f"{SEGMENTER_SIZE[0]}x{SEGMENTER_SIZE[1]})"),
        f"  {'PASS' if summary.passed else 'FAIL'}"])
