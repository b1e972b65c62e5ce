"""The ``geoprep`` command line: parse options, call a stage, map errors to exit codes.

Exit codes: 0 ok, 1 failed (bad input or a failed stage), 2 bad usage.
"""

from __future__ import annotations

import functools
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Callable, TypeVar

import typer

from geoprep.errors import GeoprepError

app = typer.Typer(
    name="geoprep",
    help="Data preparation for geo-supervised depth prediction on KITTI: gravity in the "
         "camera frame from OXTS, synthetic KITTI drives with known truth, and (in later "
         "stages) depth ground truth, semantic masks and training shards.",
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)

F = TypeVar("F", bound=Callable[..., None])

WorkdirOpt = Annotated[Path | None, typer.Option(
    "--workdir", "-w", envvar="GEOPREP_WORKDIR", show_default="./geoprep-work",
    help="Folder holding every stage's outputs (gravity.parquet, depth/, masks/, shards/) "
         "and geoprep.json, which records the raw root for later stages.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]


class OnErrorChoice(str, Enum):
    fail = "fail"
    skip = "skip"


class CameraChoice(str, Enum):
    left = "2"
    right = "3"
    both = "both"


class LidarChoice(str, Enum):
    rolling = "rolling"
    instant = "instant"


class MethodChoice(str, Enum):
    attitude = "attitude"
    accel = "accel"
    accel_minimal = "accel-minimal"


@app.callback()
def _group() -> None:
    """Staged CLIs over a shared --workdir; run `geoprep COMMAND --help` for each."""


def handles_errors(command: F) -> F:
    """Print a GeoprepError as one line on stderr and exit with status 1."""
    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except GeoprepError as error:
            typer.echo(f"error: {error}", err=True)
            raise typer.Exit(1) from None
    return wrapper  # type: ignore[return-value]


def parse_size(text: str) -> tuple[int, int]:
    """``"1242x375"`` -> (1242, 375); raises typer.BadParameter otherwise."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 1242x375, got {text!r}") from None
    return width, height


@app.command()
@handles_errors
def gravity(
    raw: Annotated[Path | None, typer.Argument(
        help="KITTI raw root: a folder of date folders (2011_09_26/), one date folder, or "
             "one drive folder. Default: the root recorded in the workdir.",
        show_default=False)] = None,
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
    workers: Annotated[int, typer.Option(min=1, help="Threads for the LiDAR check.")] = 2,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Gravity in the rectified camera frame for every OXTS packet.

    Writes `<workdir>/gravity.parquet` (one row per packet; schema `schemas/gravity.json`)
    and `<workdir>/gravity.report.json` (per drive: frames per sensor, attitude-vs-accel
    agreement, LiDAR road-plane check, skipped inputs), and records RAW in the workdir.
    """
    from geoprep.stages.gravity import GravityOptions, format_summary, run_gravity
    from geoprep.workdir import resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    options = GravityOptions(method=method.value, lidar_stride=lidar_stride, preview=preview,
                             on_error=on_error.value, workers=workers)
    summary = run_gravity(resolve_raw_root(raw, wd), wd, options, progress=not quiet)
    typer.echo(format_summary(summary))


@app.command()
@handles_errors
def depth(
    raw: Annotated[Path | None, typer.Argument(
        help="KITTI raw root (as for `geoprep gravity`). Default: the root recorded in the "
             "workdir.", show_default=False)] = None,
    camera: Annotated[CameraChoice, typer.Option(
        help="Rectified camera(s) to project into: 2 (left colour, image_02), 3 (right, "
             "image_03) or both.")] = CameraChoice.left,
    split: Annotated[Path | None, typer.Option(
        help="Only the samples of a split file (`2011_09_26/2011_09_26_drive_0002_sync "
             "0000000069 l` lines; l = image_02, r = image_03); --camera is then ignored "
             "in favour of each sample's side.", show_default=False)] = None,
    frames: Annotated[str | None, typer.Option(
        help="Only these frame numbers of every drive, e.g. `0-99,120`.",
        show_default=False)] = None,
    legacy_eigen: Annotated[bool, typer.Option(
        "--legacy-eigen",
        help="Reproduce the historical Eigen-split ground truth behind published numbers: "
             "depth = the point's LiDAR x (monodepth2's vel_depth=True), no motion "
             "compensation. Written to `proj_depth/velodyne_raw_legacy_eigen/`. Default: "
             "camera-z depth, as KITTI's own projected depth.")] = False,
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
        min=0, help="Processes projecting frames in parallel; 0 = one per CPU core.")] = 0,
    force: Annotated[bool, typer.Option(
        "--force", help="Rewrite frames already written (default: resume, skipping "
                        "them).")] = False,
    on_error: Annotated[OnErrorChoice, typer.Option(
        help="fail: stop at the first bad scan (maps already written stay; a re-run "
             "resumes). skip: leave the frame out and record it in `depth/report.json` and "
             "the summary.")] = OnErrorChoice.fail,
    export_eval: Annotated[tuple[Path, Path] | None, typer.Option(
        metavar="SPLIT_FILE OUT",
        help="Instead of PNGs, write the evaluation ground truth of a split file as one "
             "compressed .npz at OUT (keys `samples` and `depth_00000`..., float32 maps at "
             "native size, loadable with allow_pickle=False).", show_default=False)] = None,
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
    from geoprep.stages.depth import DepthOptions, export_eval as export, format_summary
    from geoprep.stages.depth import parse_frames, run_depth
    from geoprep.workdir import record_raw_root, resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    root = resolve_raw_root(raw, wd)
    cameras = (2, 3) if camera is CameraChoice.both else (int(camera.value),)
    if split is not None or export_eval is not None:
        cameras = (2, 3)
    options = DepthOptions(cameras=cameras, deskew=deskew, legacy_eigen=legacy_eigen,
                           min_depth=min_depth, preview=preview, workers=workers,
                           force=force, on_error=on_error.value)
    if export_eval is not None:
        split_file, out = export_eval
        count, skipped = export(read_split(split_file), out, root, options,
                                progress=not quiet)
        typer.echo(f"export-eval: {count} sample(s) of {split_file} -> {out}"
                   + (f"; skipped {len(skipped)}" if skipped else ""))
        for s in skipped[:10]:
            typer.echo(f"  skipped {s.path}: {s.reason}")
        return
    try:
        chosen = parse_frames(frames) if frames else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--frames") from None
    summary = run_depth(root, wd, options, frames=chosen,
                        samples=read_split(split) if split else None, progress=not quiet)
    record_raw_root(wd, root)
    typer.echo(format_summary(summary))


class FixedModeChoice(str, Enum):
    slide = "slide"
    resize = "resize"


class ColorOrderChoice(str, Enum):
    RGB = "RGB"
    BGR = "BGR"


def parse_triple(text: str | None, name: str) -> tuple[float, float, float] | None:
    """``"0.485,0.456,0.406"`` -> three floats; raises typer.BadParameter otherwise."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise typer.BadParameter(f"expected three comma-separated numbers, got {text!r}",
                                 param_hint=name)
    return values  # type: ignore[return-value]


@app.command()
@handles_errors
def segment(
    raw: Annotated[Path | None, typer.Argument(
        help="KITTI raw root (as for `geoprep gravity`). Default: the root recorded in the "
             "workdir.", show_default=False)] = None,
    model: Annotated[Path, typer.Option(
        help="Segmentation model, ONNX: one float32 input (N, 3, H, W) with fixed or "
             "dynamic H, W; output (N, C, h, w) logits or probabilities, h <= H, w <= W. "
             "`pipelines/export_pspnet.py` exports PSPNet.", show_default=False)] = ...,
    camera: Annotated[CameraChoice, typer.Option(
        help="Which images: 2 (image_02), 3 (image_03) or both.")] = CameraChoice.left,
    batch: Annotated[int, typer.Option(min=1, help="Frames per session.run.")] = 4,
    threads: Annotated[int, typer.Option(
        min=0, help="onnxruntime intra-op threads; 0 = all cores.")] = 0,
    providers: Annotated[str | None, typer.Option(
        help="Comma-separated onnxruntime execution providers, e.g. "
             "`CUDAExecutionProvider,CPUExecutionProvider`. Default: TensorRT, CUDA, CPU, "
             "those available.", show_default=False)] = None,
    category_map: Annotated[str | None, typer.Option(
        help="How classes group into categories (`schemas/category_maps.json`): "
             "cityscapes19 (7 outdoor categories), cityscapes20 (20th output = void), "
             "ade20k (the paper's indoor set). Default: the model's metadata, else "
             "cityscapes19.", show_default=False)] = None,
    color_order: Annotated[ColorOrderChoice | None, typer.Option(
        help="Channel order the model expects. Default: model metadata, else RGB (PSPNet).",
        show_default=False)] = None,
    scale: Annotated[float | None, typer.Option(
        help="Pixels are multiplied by this before mean/std. Default: metadata, else 1/255.",
        show_default=False)] = None,
    mean: Annotated[str | None, typer.Option(
        help="Per-channel mean, in the model's channel order, e.g. 0.485,0.456,0.406 "
             "(default: metadata, else ImageNet's).", show_default=False)] = None,
    std: Annotated[str | None, typer.Option(
        help="Per-channel std, e.g. 0.229,0.224,0.225 (default: metadata, else ImageNet's).",
        show_default=False)] = None,
    pad_multiple: Annotated[int | None, typer.Option(
        min=1, help="Dynamic-size models: pad H, W up to a multiple of this. Default: "
                    "metadata, else 8.", show_default=False)] = None,
    fixed_mode: Annotated[FixedModeChoice, typer.Option(
        help="Fixed-size models: slide = crops of the model size with 1/3 overlap, logits "
             "averaged (PSPNet's evaluation); resize = resize the frame to the model size "
             "and the logits back.")] = FixedModeChoice.slide,
    save_classes: Annotated[bool, typer.Option(
        "--save-classes", help="Also keep the raw class ids in `image_0X_classes/`.")] = False,
    preview: Annotated[int, typer.Option(
        min=0, help="Write N colour overlays per drive and camera to "
                    "`<workdir>/previews/segment/`.")] = 0,
    force: Annotated[bool, typer.Option(
        "--force", help="Rewrite masks already written (default: resume).")] = False,
    on_error: Annotated[OnErrorChoice, typer.Option(
        help="fail: stop at the first unreadable image (masks written stay). skip: leave it "
             "out and record it in `masks/report.json` and the summary.")
    ] = OnErrorChoice.fail,
    io_workers: Annotated[int, typer.Option(
        min=1, help="Threads decoding images and encoding masks beside the model.")] = 2,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Semantic category masks for every image, with an ONNX model and onnxruntime.

    Writes `<workdir>/masks/<drive>/image_0X/<frame>.png`: uint8 category ids in the
    category map's order (cityscapes19: 0 flat, 1 human, 2 vehicle, 3 construction,
    4 object, 5 nature, 6 sky), 255 = void. Preprocessing is read from the model's
    metadata (written by geoprep's exporters); explicit flags override it.
    """
    from geoprep.stages.segment import SegmentOptions, format_summary, run_segment
    from geoprep.workdir import record_raw_root, resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    root = resolve_raw_root(raw, wd)
    overrides = {"category_map": category_map,
                 "color_order": color_order.value if color_order else None, "scale": scale,
                 "mean": parse_triple(mean, "--mean"), "std": parse_triple(std, "--std"),
                 "pad_multiple": pad_multiple}
    options = SegmentOptions(
        model=model, cameras=(2, 3) if camera is CameraChoice.both else (int(camera.value),),
        batch=batch, threads=threads,
        providers=tuple(p.strip() for p in providers.split(",")) if providers else None,
        overrides=overrides, fixed_mode=fixed_mode.value, save_classes=save_classes,
        preview=preview, force=force, on_error=on_error.value, io_workers=io_workers)
    summary = run_segment(root, wd, options, progress=not quiet)
    record_raw_root(wd, root)
    typer.echo(format_summary(summary))


@app.command()
@handles_errors
def synth(
    out: Annotated[Path, typer.Argument(
        help="Output raw root; the drive is written to `OUT/<date>/<date>_drive_<NNNN>_sync` "
             "and its truth to `OUT/truth/<drive>/`.", show_default=False)],
    frames: Annotated[int, typer.Option(min=1, help="Number of frames (10 Hz).")] = 20,
    size: Annotated[str, typer.Option(
        help="Rectified image size WIDTHxHEIGHT (K scales with it).")] = "1242x375",
    seed: Annotated[int, typer.Option(min=0, help="Seed of scene, motion and calibration; "
                                                  "same seed, same bytes.")] = 0,
    date: Annotated[str, typer.Option(help="Date folder name, YYYY_MM_DD.")] = "2011_01_01",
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

    summary = run_synth(out, frames=frames, size=parse_size(size), seed=seed, date=date,
                        drive=drive, lidar=lidar.value, progress=not quiet)
    typer.echo(format_summary(summary))


@app.command()
@handles_errors
def demo(
    frames: Annotated[int, typer.Option(min=1, help="Frames of the synthetic drive.")] = 10,
    size: Annotated[str, typer.Option(help="Image size WIDTHxHEIGHT.")] = "1242x375",
    seed: Annotated[int, typer.Option(min=0, help="Seed of the synthetic drive.")] = 0,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """The main job on the embedded default: no KITTI download needed.

    Synthesises a drive (rolling LiDAR) into `<workdir>/synthetic`, runs `geoprep gravity`
    and `geoprep depth` on it (with previews) and checks both against the synthetic
    truth; exits 1 if gravity is off by more than 1e-6 deg or fewer than 97% of the depth
    pixels agree with the analytic depth.
    """
    from geoprep.stages.demo import format_summary, run_demo
    from geoprep.workdir import workdir_path

    summary = run_demo(workdir_path(workdir), frames=frames, size=parse_size(size), seed=seed,
                       progress=not quiet)
    typer.echo(format_summary(summary))
    if not summary.passed:
        raise GeoprepError("the outputs do not match the synthetic truth (see above)")


def main() -> None:
    """Console-script entry point."""
    app(prog_name="geoprep")


if __name__ == "__main__":
    sys.exit(main())
