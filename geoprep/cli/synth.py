"""``geoprep synth``."""

from __future__ import annotations

from enum import Enum

from pathlib import Path
from typing import Annotated

import typer

from geoprep.cli.common import (QuietOpt, app, handles_errors, parse_size, show_progress)

class LidarChoice(str, Enum):
    rolling = "rolling"
    instant = "instant"



@app.command()
@handles_errors
def synth(
    out: Annotated[Path, typer.Argument(
        help="Output raw root; the drive is written to `OUT/<date>/<date>_drive_<NNNN>_sync` "
             "and its truth to `OUT/truth/<drive>/`.", show_default=False)],
    frames: Annotated[int, typer.Option(min=1, help="Number of frames (10 Hz).")] = 20,
    size: Annotated[str | None, typer.Option(
        metavar="WxH",
        help="Rectified image size WIDTHxHEIGHT (the date's K scales with it). Default: the "
             "date's KITTI size (2011_09_26 1242x375, 2011_09_28 1224x370, 2011_09_29 "
             "1238x374, 2011_09_30 1226x370, 2011_10_03 1241x376; other dates 1242x375).",
        show_default=False)] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of scene, motion and calibration; "
                                                  "same seed, same bytes.")] = 0,
    date: Annotated[str, typer.Option(
        help="Date folder name, YYYY_MM_DD. A KITTI recording day (2011_09_26, 09_28, 09_29, "
             "09_30, 10_03) gives that day's image size and rectified intrinsics, so drives "
             "of several dates mix rigs as the standard splits do.")] = "2011_01_01",
    drive: Annotated[int, typer.Option(min=0, max=9999, help="Drive number.")] = 1,
    lidar: Annotated[LidarChoice, typer.Option(
        help="rolling: each beam captured at its own time while the car moves, like a real "
             "HDL-64 (clockwise spin, cameras triggered facing forward); instant: the whole "
             "scan at the trigger time (exact, for tests).")] = LidarChoice.rolling,
    quiet: QuietOpt = False,
) -> None:
    """A synthetic drive in exact KITTI raw layout, from an analytic scene with known truth.

    Writes the three calibration files, OXTS packets and timestamps, rectified stereo PNGs
    (`image_02`, `image_03`) and 64-beam Velodyne scans; beside them the truth: dense depth
    and Cityscapes train-id labels per frame and camera, per-point LiDAR labels, gravity in
    the camera frame and poses. The road is level, the car accelerates, brakes, rolls and
    pitches; `pykitti.raw` loads the result.
    """
    from geoprep.stages.synth import format_summary, run_synth

    summary = run_synth(out, frames=frames, size=parse_size(size) if size else None, seed=seed, date=date,
                        drive=drive, lidar=lidar.value, progress=show_progress(quiet))
    typer.echo(format_summary(summary))
