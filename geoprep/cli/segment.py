"""``geoprep segment``."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

from geoprep.cli.common import (CameraChoice, OnErrorChoice, QuietOpt, RawArg, SchedulerOpt,
                                WorkdirOpt, app, cameras_of, handles_errors, show_progress)

class FixedModeChoice(str, Enum):
    slide = "slide"
    resize = "resize"


class IoOverlapChoice(str, Enum):
    auto = "auto"
    on = "on"
    off = "off"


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
    raw: RawArg = None,
    model: Annotated[str, typer.Option(
        metavar="ONNX|demo",
        help="Segmentation model, ONNX: one float32 input (N, 3, H, W) with fixed or "
             "dynamic H, W; output (N, C, h, w) logits or probabilities, h <= H, w <= W. "
             "`pipelines/export_pspnet.py` exports PSPNet. `demo` = the bundled demo "
             "segmenter (trained on synthetic drives only).", show_default=False)] = ...,
    camera: Annotated[CameraChoice, typer.Option(
        help="Which images: 2 (image_02), 3 (image_03) or both (what `build-shards` needs "
             "for its default --mode both).")] = CameraChoice.both,
    batch: Annotated[int, typer.Option(
        min=1, help="Frames of one size per session.run, where the model's batch dimension "
                    "is dynamic (a fixed-batch model runs its own batch size).")] = 4,
    threads: Annotated[int, typer.Option(
        min=0, help="CPU: the cores the model uses in all, split over --concurrent-runs "
                    "(each run gets threads / runs onnxruntime intra-op threads); 0 = all "
                    "usable cores. GPU providers: each run's intra-op threads (0 = "
                    "onnxruntime's default).")] = 0,
    concurrent_runs: Annotated[int, typer.Option(
        min=0, help="session.run calls at once, on one session, each on a batch of its "
                    "own. 0 = on CPU one per thread up to 4 (a run on one thread is not "
                    "held up at every op when the decode and write threads take a core: "
                    "docs/benchmarks.md), on GPU 1.")] = 0,
    providers: Annotated[str | None, typer.Option(
        help="Comma-separated onnxruntime execution providers, e.g. "
             "`CUDAExecutionProvider,CPUExecutionProvider`. Default: TensorRT, CUDA, CPU, "
             "those available.", show_default=False)] = None,
    io_binding: Annotated[bool, typer.Option(
        help="Run dynamic-size models with onnxruntime I/O binding: input and class-id "
             "buffers preallocated per frame size and reused (on CUDA/TensorRT the ids "
             "stay on the GPU until copied). Other providers, and sessions that refuse "
             "it, use session.run; masks are identical either way.")] = True,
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
        min=1, help="Threads decoding images (two batches ahead where --io-overlap runs "
                    "them beside the model), and as many encoding and writing masks; they "
                    "run at a lower priority than the model.")
    ] = 2,
    io_overlap: Annotated[IoOverlapChoice, typer.Option(
        help="on: decode images and write masks beside session.run (the next two "
             "batches decoded ahead), so that the model never waits; off: between runs, "
             "on every core, one run at a time on all --threads, for I/O heavier than "
             "the model's time hides (each batch then waits for its decodes and the "
             "last batch's writes). auto: on (the "
             "faster on 2 cores with the demo segmenter: docs/benchmarks.md). Masks are "
             "identical either way.")] = IoOverlapChoice.auto,
    workers: Annotated[int, typer.Option(
        min=0, help="Processes segmenting in parallel (tasks of up to 32 frames of one drive "
                    "and camera), each opening the model once; 1 = in this process; 0 = "
                    "one per CPU core (then set --threads so that workers x threads fit "
                    "the cores).")] = 1,
    scheduler: SchedulerOpt = None,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Semantic category masks for every image, with an ONNX model and onnxruntime.

    Writes `<workdir>/masks/<drive>/image_0X/<frame>.png`: uint8 category ids in the
    category map's order (cityscapes19: 0 flat, 1 human, 2 vehicle, 3 construction,
    4 object, 5 nature, 6 sky), 255 = void. Preprocessing is read from the model's
    metadata (written by geoprep's exporters); explicit flags override it.
    """
    from geoprep.models import model_path
    from geoprep.stages.segment import SegmentOptions, format_summary, run_segment
    from geoprep.io.lock import workdir_lock
    from geoprep.workdir import record_raw_root, resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    root = resolve_raw_root(raw, wd)
    overrides = {"category_map": category_map,
                 "color_order": color_order.value if color_order else None, "scale": scale,
                 "mean": parse_triple(mean, "--mean"), "std": parse_triple(std, "--std"),
                 "pad_multiple": pad_multiple}
    options = SegmentOptions(
        model=model_path(model), cameras=cameras_of(camera),
        batch=batch, threads=threads, runs=concurrent_runs,
        providers=tuple(p.strip() for p in providers.split(",")) if providers else None,
        io_binding=io_binding, overrides=overrides, fixed_mode=fixed_mode.value,
        save_classes=save_classes, preview=preview, force=force, on_error=on_error.value,
        io_workers=io_workers, io_overlap=io_overlap.value, workers=workers,
        scheduler=scheduler)
    with workdir_lock(wd, "segment"):
        summary = run_segment(root, wd, options, progress=show_progress(quiet))
        record_raw_root(wd, root)
    typer.echo(format_summary(summary))
