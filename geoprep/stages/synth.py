"""Stage ``synth``: write a synthetic KITTI raw drive with known truth.

Validates the arguments, shows a progress bar over frames and summarises the result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from geoprep.synth import SynthConfig, iter_generate, paths_for


@dataclass(frozen=True)
class SynthSummary:
    """Outcome of :func:`run_synth`.

    Attributes:
        root: the output root (pass it to pykitti / geoprep as the raw root).
        date_dir: ``root/<date>`` (calibration files).
        drive_dir: ``root/<date>/<date>_drive_<NNNN>_sync``.
        truth_dir: ``root/truth/<date>_drive_<NNNN>_sync``.
        frames, size, seed, lidar: as generated; size is (width, height).
        seconds: wall time of the whole run.
    """

    root: Path
    date_dir: Path
    drive_dir: Path
    truth_dir: Path
    frames: int
    size: tuple[int, int]
    seed: int
    lidar: str
    seconds: float


def run_synth(out: Path, *, frames: int = 20, size: tuple[int, int] | None = None,
              seed: int = 0, date: str = "2011_01_01", drive: int = 1,
              lidar: str = "rolling", progress: bool = True) -> SynthSummary:
    """Generate a synthetic drive under ``out`` (see :mod:`geoprep.synth`).

    ``size`` None: the date's KITTI image size (:mod:`geoprep.synth.rigs`).
    ``lidar``: ``"rolling"`` (each beam from the pose at its own capture time, as KITTI's
    raw scans) or ``"instant"`` (all beams from the pose at the trigger time). Same
    arguments give byte-identical files, also when re-run into the same ``out``.

    Raises:
        GeoprepError: frames < 1, size below 64x32, seed < 0, drive outside 0..9999,
            date not a real ``YYYY_MM_DD`` day from 1970 on, or another lidar value.
    """
    start = time.perf_counter()
    config = SynthConfig(frames=frames, size=size, seed=seed, date=date, drive=drive,
                         lidar=lidar)
    out = Path(out)
    for _ in tqdm(iter_generate(out, config), total=config.frames, unit="frame",
                  desc=f"synth {config.drive_name}", disable=not progress):
        pass
    paths = paths_for(out, config)
    return SynthSummary(root=out, date_dir=paths.date_dir, drive_dir=paths.drive_dir,
                        truth_dir=paths.truth_dir, frames=config.frames, size=config.size,
                        seed=config.seed, lidar=config.lidar,
                        seconds=time.perf_counter() - start)


def format_summary(summary: SynthSummary) -> str:
    """A short human summary of a synth run."""
    width, height = summary.size
    per_frame = summary.seconds / summary.frames
    return (f"synth: {summary.frames} frames {width}x{height} (seed {summary.seed}, "
            f"{summary.lidar} LiDAR) in {summary.seconds:.1f} s ({per_frame:.2f} s/frame)\n"
            f"  drive: {summary.drive_dir}\n"
            f"  truth: {summary.truth_dir}")
