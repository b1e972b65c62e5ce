"""``geoprep depth``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from geoprep.cli.common import (CameraChoice, OnErrorChoice, QuietOpt, RawArg, SchedulerOpt,
                                WorkdirOpt, app, cameras_of, handles_errors, show_progress)


class EvalFormat(str, Enum):
    geoprep = "geoprep"
    monodepth2 = "monodepth2"


@app.command()
@handles_errors
def depth(
    raw: RawArg = None,
    camera: Annotated[CameraChoice, typer.Option(
        help="Rectified camera(s) to project into: 2 (left colour, image_02), 3 (right, "
             "image_03) or both (as `segment` and `build-shards --mode both`).")
    ] = CameraChoice.both,
    split: Annotated[Path | None, typer.Option(
        help="Only the samples of a split file (`2011_09_26/2011_09_26_drive_0002_sync "
             "0000000069 l` lines; l = image_02, r = image_03); --camera is then ignored "
             "in favour of each sample's side.", show_default=False)] = None,
    frames: Annotated[str | None, typer.Option(
        help="Only these frame numbers of every drive, e.g. `0-99,120`.",
        show_default=False)] = None,
    legacy_eigen: Annotated[bool, typer.Option(
        "--legacy-eigen",
        help="Reproduce the historical Eigen-split ground truth behind published numbers, "
             "pixel for pixel as monodepth2's export_gt_depth.py (generate_depth_map(..., "
             "vel_depth=True)): depth = the point's LiDAR x, points with x >= 0, pixel "
             "(round(u) - 1, round(v) - 1), its duplicate rule, no motion compensation, "
             "--min-depth ignored. Written to `proj_depth/velodyne_raw_legacy_eigen/`. "
             "Default: camera-z depth at (round(u), round(v)), as KITTI's own "
             "velodyne_raw.")] = False,
    deskew: Annotated[bool, typer.Option(
        "--deskew/--no-deskew",
        help="Motion-compensate each rolling scan to the camera trigger time with the "
             "frame's OXTS velocity and angular rate (on by default; drives without OXTS "
             "fall back to none, with a warning).")] = True,
    min_depth: Annotated[float, typer.Option(
        min=0.0, help="Drop points closer than this camera z (m).")] = 0.1,
    preview: Annotated[int, typer.Option(
        min=0, help="Write N colour-mapped depth-over-image previews per drive and camera "
                    "to `<workdir>/previews/depth/`.")] = 0,
    workers: Annotated[int, typer.Option(
        min=0, help="Processes projecting frames in parallel (tasks of up to 16 frames of "
                    "one drive); 0 = one per CPU core; 1 = in this process.")] = 0,
    scheduler: SchedulerOpt = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Rewrite frames already written (default: resume, skipping "
                        "them).")] = False,
    on_error: Annotated[OnErrorChoice, typer.Option(
        help="fail: stop at the first bad scan (maps already written stay; a re-run "
             "resumes). skip: leave the frame out and record it in `depth/report.json` and "
             "the summary.")] = OnErrorChoice.fail,
    export_eval: Annotated[tuple[Path, Path] | None, typer.Option(
        metavar="SPLIT_FILE OUT",
        help="Instead of PNGs, write the evaluation ground truth of a split file (a path, or "
             "a split geoprep ships: eigen, eigen_benchmark) as one compressed .npz at OUT, "
             "float32 maps at native size in split order (see --eval-format).",
        show_default=False)] = None,
    eval_format: Annotated[EvalFormat, typer.Option(
        help="Format of --export-eval. geoprep: keys `samples` (the split lines) and "
             "`depth_00000`..., loadable with allow_pickle=False (what `geoprep evaluate "
             "--ground-truth` reads). monodepth2: what its export_gt_depth.py writes, key "
             "`data`, an object array of the maps (pickled: opt-in; every split line must "
             "be exported, so --on-error skip is refused). Use with --legacy-eigen for "
             "monodepth2's eigen gt_depths.npz.")] = EvalFormat.geoprep,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Velodyne scans -> sparse depth ground truth, in KITTI's own layout and convention.

    Writes `<workdir>/depth/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png`: uint16,
    depth * 256, 0 = no measurement, at the camera's native S_rect size. A point lands at
    (round(u), round(v)) of `P_rect_0X R_rect_00 T_cam0_velo X`; points with camera z
    below --min-depth are dropped; the nearest point wins a pixel.
    """
    from geoprep.kitti.splits import read_split
    from geoprep.splits import split_file as shipped_split_file
    from geoprep.stages.depth import DepthOptions, export_eval as export, format_summary
    from geoprep.stages.depth import parse_frames, run_depth
    from geoprep.io.lock import workdir_lock
    from geoprep.workdir import record_raw_root, resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    root = resolve_raw_root(raw, wd)
    cameras = cameras_of(camera)
    if split is not None or export_eval is not None:
        cameras = (2, 3)
    options = DepthOptions(cameras=cameras, deskew=deskew, legacy_eigen=legacy_eigen,
                           min_depth=min_depth, preview=preview, workers=workers, scheduler=scheduler,
                           force=force, on_error=on_error.value)
    if export_eval is not None:
        split_file, out = export_eval
        split_file = shipped_split_file(split_file)
        count, skipped = export(read_split(split_file), out, root, options,
                                fmt=eval_format.value, progress=show_progress(quiet))
        typer.echo(f"export-eval: {count} sample(s) of {split_file} -> {out}"
                   + (f"; skipped {len(skipped)}" if skipped else ""))
        for s in skipped[:10]:
            typer.echo(f"  skipped {s.path}: {s.reason}")
        return
    try:
        chosen = parse_frames(frames) if frames else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--frames") from None
    with workdir_lock(wd, "depth"):
        summary = run_depth(root, wd, options, frames=chosen,
                            samples=read_split(split) if split else None, progress=show_progress(quiet))
        record_raw_root(wd, root)
    typer.echo(format_summary(summary))
