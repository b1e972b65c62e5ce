"""``geoprep gravity``."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

from geoprep.cli.common import (OnErrorChoice, QuietOpt, RawArg, SchedulerOpt, WorkdirOpt, app,
                                handles_errors, show_progress)

class MethodChoice(str, Enum):
    attitude = "attitude"
    accel = "accel"
    accel_minimal = "accel-minimal"



@app.command()
@handles_errors
def gravity(
    raw: RawArg = None,
    method: Annotated[MethodChoice, typer.Option(
        help="Which estimate is stored as gravity_cam. attitude: OXTS roll/pitch. accel: the "
             "zero-yaw rotation between body (ax,ay,az) and level (af,al,au) acceleration "
             "(exact when they are consistent). accel-minimal: the minimal rotation between "
             "them (the paper's published code). All are always computed and stored.")
    ] = MethodChoice.attitude,
    preview: Annotated[int, typer.Option(
        min=0, help="Draw the horizon implied by gravity (l = K^-T gamma) on N evenly spread "
                    "image_02 frames of each drive, into `<workdir>/previews/gravity/`.")] = 0,
    lidar_stride: Annotated[int, typer.Option(
        min=0, help="Fit the road plane in every K-th Velodyne scan and store its angle to "
                    "gravity as lidar_plane_deg; 0 turns the check off.")] = 1,
    on_error: Annotated[OnErrorChoice, typer.Option(
        help="fail: stop at the first bad packet, timestamp, scan or drive, writing nothing. "
             "skip: leave it out and record it in gravity.report.json and the summary.")
    ] = OnErrorChoice.fail,
    workers: Annotated[int, typer.Option(
        min=0, help="Processes for the LiDAR check (chunks of scans); 0 = one per CPU "
                    "core.")] = 0,
    scheduler: SchedulerOpt = None,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Gravity in the rectified camera frame for every OXTS packet.

    Writes `<workdir>/gravity.parquet` (one row per packet; schema `schemas/gravity.json`)
    and `<workdir>/gravity.report.json` (per drive: frames per sensor, attitude-vs-accel
    agreement, LiDAR road-plane check, skipped inputs), and records RAW in the workdir.
    """
    from geoprep.stages.gravity import GravityOptions, format_summary, run_gravity
    from geoprep.io.lock import workdir_lock
    from geoprep.workdir import resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    options = GravityOptions(method=method.value, lidar_stride=lidar_stride, preview=preview,
                             on_error=on_error.value, workers=workers, scheduler=scheduler)
    with workdir_lock(wd, "gravity"):
        summary = run_gravity(resolve_raw_root(raw, wd), wd, options, progress=show_progress(quiet))
    typer.echo(format_summary(summary))
