"""Stage ``demo``: the main job on the embedded default, checked against known truth.

Synthesises a KITTI raw drive into ``<workdir>/synthetic``, runs the gravity stage on it,
and compares the stored gravity with the synthetic truth (``gravity_cam_oxts.npy``).
Later stages extend this chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from geoprep.geometry.rotations import angle_between_deg
from geoprep.stages.gravity import GravityOptions, GravitySummary, run_gravity
from geoprep.stages.synth import SynthSummary, run_synth

SYNTH_DIR = "synthetic"


@dataclass(frozen=True)
class DemoSummary:
    """Both stages' summaries and the largest gravity error per method (deg)."""

    synth: SynthSummary
    gravity: GravitySummary
    max_error_deg: dict[str, float]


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


def run_demo(workdir: Path, frames: int = 10, size: tuple[int, int] = (1242, 375),
             seed: int = 0, progress: bool = True) -> DemoSummary:
    """Synthesise a drive in the workdir, compute its gravity, compare with the truth."""
    synth = run_synth(workdir / SYNTH_DIR, frames=frames, size=size, seed=seed,
                      progress=progress)
    gravity = run_gravity(synth.root, workdir, GravityOptions(preview=2), progress=progress)
    return DemoSummary(synth=synth, gravity=gravity,
                       max_error_deg=gravity_errors_deg(gravity.output, synth.truth_dir))


def format_summary(summary: DemoSummary) -> str:
    """The two stage summaries and the truth check."""
    from geoprep.stages import gravity, synth

    errors = ", ".join(f"{m} {e:.2e} deg" for m, e in summary.max_error_deg.items())
    return "\n".join([synth.format_summary(summary.synth),
                      gravity.format_summary(summary.gravity),
                      f"truth check: largest gravity error vs the synthetic truth: {errors}"])
