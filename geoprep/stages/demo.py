"""Stage ``demo``: the main job on the embedded default, checked against known truth.

Synthesises a KITTI raw drive (rolling LiDAR) into ``<workdir>/synthetic``, runs the
gravity and depth stages on it, and compares their outputs with the synthetic truth.
Later stages extend this chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.ndimage import maximum_filter, minimum_filter

from geoprep.geometry.rotations import angle_between_deg
from geoprep.io.depth_png import read_depth_png
from geoprep.stages.depth import DepthOptions, DepthSummary, depth_png_path, run_depth
from geoprep.stages.gravity import GravityOptions, GravitySummary, run_gravity
from geoprep.stages.synth import SynthSummary, run_synth

SYNTH_DIR = "synthetic"
GRAVITY_TOLERANCE_DEG = 1e-6
DEPTH_AGREEMENT = 0.97


@dataclass(frozen=True)
class DemoSummary:
    """The stages' summaries and the truth checks."""

    synth: SynthSummary
    gravity: GravitySummary
    depth: DepthSummary
    max_error_deg: dict[str, float]
    depth_agreement: float
    depth_median_error_m: float

    @property
    def passed(self) -> bool:
        return (max(self.max_error_deg.values()) <= GRAVITY_TOLERANCE_DEG
                and self.depth_agreement >= DEPTH_AGREEMENT)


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


def run_demo(workdir: Path, frames: int = 10, size: tuple[int, int] = (1242, 375),
             seed: int = 0, progress: bool = True) -> DemoSummary:
    """Synthesise a drive in the workdir, run gravity and depth, compare with the truth."""
    synth = run_synth(workdir / SYNTH_DIR, frames=frames, size=size, seed=seed,
                      progress=progress)
    gravity = run_gravity(synth.root, workdir, GravityOptions(preview=2), progress=progress)
    depth = run_depth(synth.root, workdir, DepthOptions(preview=2, force=True),
                      progress=progress)
    within, errors = [], []
    for frame in range(frames):
        ours = read_depth_png(depth_png_path(workdir, synth.drive_dir.name, 2, frame))
        truth = np.load(synth.truth_dir / "depth_02" / f"{frame:010d}.npy", allow_pickle=False)
        ok, error = depth_agreement(ours, truth)
        within.append(ok)
        errors.append(error[ok])
    return DemoSummary(synth=synth, gravity=gravity, depth=depth,
                       max_error_deg=gravity_errors_deg(gravity.output, synth.truth_dir),
                       depth_agreement=float(np.concatenate(within).mean()),
                       depth_median_error_m=float(np.median(np.concatenate(errors))))


def format_summary(summary: DemoSummary) -> str:
    """The stage summaries and the truth checks."""
    from geoprep.stages import depth, gravity, synth

    errors = ", ".join(f"{m} {e:.2e} deg" for m, e in summary.max_error_deg.items())
    return "\n".join([
        synth.format_summary(summary.synth), gravity.format_summary(summary.gravity),
        depth.format_summary(summary.depth),
        "truth check:",
        f"  gravity: largest error vs the synthetic truth: {errors} "
        f"(bound {GRAVITY_TOLERANCE_DEG:g} deg)",
        f"  depth: {100 * summary.depth_agreement:.2f}% of LiDAR pixels within the analytic "
        f"depth's 3x3 range (bound {100 * DEPTH_AGREEMENT:.0f}%; the rest are points the "
        f"camera cannot see), median error {1000 * summary.depth_median_error_m:.1f} mm",
        f"  {'PASS' if summary.passed else 'FAIL'}"])
