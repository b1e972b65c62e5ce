"""``geoprep train`` and ``geoprep evaluate``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from geoprep.cli.common import (QuietOpt, WorkdirOpt, app, handles_errors, require_torch,
                                show_progress)

ShardsArg = Annotated[Path | None, typer.Argument(
    help="Shards root (holding manifest.json). Default: `<workdir>/shards`.", show_default=False)]


class TrainMode(str, Enum):
    stereo = "stereo"
    mono = "mono"


class CropChoice(str, Enum):
    garg = "garg"
    eigen = "eigen"
    none = "none"


class SiglRegion(str, Enum):
    window = "window"
    category = "category"


class PrecisionChoice(str, Enum):
    fp32 = "fp32"
    bf16 = "bf16"
    fp16 = "fp16"


class PredKind(str, Enum):
    disparity = "disparity"
    depth = "depth"


class LoggerChoice(str, Enum):
    jsonl = "jsonl"
    tensorboard = "tensorboard"


class ScheduleChoice(str, Enum):
    constant = "constant"
    step = "step"
    cosine = "cosine"


class DeviceChoice(str, Enum):
    cpu = "cpu"
    cuda = "cuda"


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _weights(items: list[str] | None) -> dict[str, float]:
    out = {}
    for item in items or ():
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise typer.BadParameter(f"expected NAME=WEIGHT such as vehicle=0.5, got {item!r}") from None
    return out


def _shards(shards: Path | None, workdir: Path | None) -> Path:
    from geoprep.workdir import SHARDS_DIR
    from geoprep.workdir import workdir_path

    return shards if shards is not None else workdir_path(workdir) / SHARDS_DIR


@app.command()
@handles_errors
def train(
    shards: ShardsArg = None,
    mode: Annotated[TrainMode, typer.Option(
        help="stereo: left-right view synthesis (Eqs. 6-7; needs shards with image_stereo). "
             "mono: 3-frame view synthesis with the OXTS poses T_prev_cur, T_next_cur (Eq. 8), "
             "minimum reprojection and auto-masking.")] = TrainMode.stereo,
    sigl: Annotated[bool, typer.Option("--sigl/--no-sigl", help="Add the paper's SIGL losses.")] = True,
    sigl_region: Annotated[SiglRegion, typer.Option(
        help="category: the paper's Eqs. 3-4 literally, one variance per whole category "
             "region of an image. window: the authors' published code, std ratios of the "
             "points in --sigl-window windows (stride --sigl-stride) along gravity and 4 "
             "horizontal directions, averaged over each category's windows (scale-free; "
             "0.5^s per scale). Default category: the two tie in the ablations (3 seeds, "
             "held-out streets; neither is shown to beat --no-sigl) and category is the "
             "paper's text, lower on 6 of the 9 paired seeds of the three ablations. See "
             "docs/sigl.md and pipelines/ablation_results.md.")] = SiglRegion.category,
    sigl_window: Annotated[int, typer.Option(min=2, help="Window size (pixels) of --sigl-region window.")] = 8,
    sigl_stride: Annotated[int, typer.Option(min=1, help="Window stride (pixels) of --sigl-region window.")] = 4,
    categories: Annotated[str | None, typer.Option(
        help="Comma-separated categories SIGL regularises, names of the category map the masks "
             "were made with (the shards' manifest records it; cityscapes19: flat, human, vehicle, "
             "construction, object, nature, sky; ade20k: floor, ceiling, wall, window, door, "
             "building, chair, cabinet, desk, table). Default: the map's published set "
             "(cityscapes: flat, vehicle, construction; ade20k: all ten).",
        show_default=False)] = None,
    horizontal: Annotated[str | None, typer.Option(
        help="Which of --categories get L_HP (horizontal plane, Eq. 3); the rest get L_VP "
             "(vertical plane, Eq. 4). Default: the map's horizontal ones (cityscapes: flat; "
             "ade20k: floor, ceiling, table, desk).", show_default=False)] = None,
    category_weight: Annotated[list[str] | None, typer.Option(
        "--category-weight", metavar="NAME=W", help="Per-category SIGL weight, repeatable. "
        "Default: category form 1; window form the published flat=1, construction=0.5, "
        "vehicle=0.5 (others 1).", show_default=False)] = None,
    sigl_weight: Annotated[float, typer.Option(min=0.0, help="SIGL's overall weight.")] = 0.01,
    scale_invariant: Annotated[bool, typer.Option(
        "--sigl-scale-invariant/--sigl-metres",
        help="Divide each region's SIGL term by its mean squared depth (dimensionless; planes "
             "still give 0), or keep the paper's literal m^2 (whose gradients grow like "
             "depth^2 and held training back in our runs; see README).")] = True,
    photometric_at_scale: Annotated[bool, typer.Option(
        "--photometric-at-scale/--photometric-at-input",
        help="View synthesis at each output scale's own size, images area-downsampled "
             "(Godard et al. 2017: coarse scales see large disparity errors as small shifts), "
             "or every output upsampled to the input (monodepth2).")] = True,
    min_region_pixels: Annotated[int, typer.Option(
        min=1, help="Smallest category region SIGL uses, in input pixels (1/4 per scale).")] = 256,
    epochs: Annotated[int, typer.Option(min=1)] = 1,
    max_steps: Annotated[int | None, typer.Option(
        min=1, help="Stop after this many steps in all (a budget).", show_default=False)] = None,
    batch_size: Annotated[int, typer.Option(min=1)] = 4,
    height: Annotated[int, typer.Option(min=64, help="Input height. Shards stored at another size (native, or mixed KITTI "
                     "dates) are resized to it on the fly in the DataLoader workers.")] = 192,
    width: Annotated[int, typer.Option(min=64, help="Input width (see --height).")] = 640,
    lr: Annotated[float, typer.Option(min=0.0, help="Adam learning rate.")] = 1e-4,
    lr_schedule: Annotated[ScheduleChoice, typer.Option(
        help="step: --lr for the first 3/4 of the run's steps (--max-steps, else all "
             "epochs), --lr x 0.1 for the last quarter (monodepth2's decay; a constant lr "
             "leaves the held-out error swinging from step to step, see "
             "pipelines/ablation_results.md). constant: --lr throughout. cosine: from --lr "
             "to 0. A run resumed with another --max-steps re-plans step and cosine.")] = ScheduleChoice.step,
    flip: Annotated[bool, typer.Option(
        "--flip/--no-flip",
        help="Mirror half the training samples left-right, each drawn from --seed and the "
             "step (monodepth2's augmentation; the stereo pair swaps sides, K's c_x and "
             "gravity's x follow the mirror). Runs made before this flag resume unflipped "
             "with --no-flip.")] = True,
    device: Annotated[DeviceChoice, typer.Option(
        help="cpu, or cuda (cuda:LOCAL_RANK under torchrun: `torchrun --no-python "
             "--nproc_per_node N geoprep train ...` trains with DistributedDataParallel, --batch-size per GPU).")
    ] = DeviceChoice.cpu,
    precision: Annotated[PrecisionChoice, typer.Option(
        help="fp32; bf16 or fp16 run the network under autocast (losses stay fp32; fp16 "
             "with loss scaling).")] = PrecisionChoice.fp32,
    workers: Annotated[int, typer.Option(min=0, help="DataLoader worker processes.")] = 0,
    out: Annotated[Path | None, typer.Option(
        help="Run folder. Default: `<workdir>/runs/<mode>[-sigl]-seed<S>`, which "
             "`geoprep evaluate <mode>[-sigl]-seed<S>` finds by name.", show_default=False)] = None,
    keep_checkpoints: Annotated[int, typer.Option(
        min=0, help="Epoch checkpoints (`epoch_NNN.pt`) to keep, the newest; `last.pt` is "
                    "always kept.")] = 2,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its last checkpoint.")] = False,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    logger: Annotated[LoggerChoice, typer.Option(
        help="jsonl: the run folder's steps.jsonl / epochs.jsonl (always written). "
             "tensorboard: also TensorBoard event files in <run>/tensorboard/ (every loss term, "
             "SIGL per category as sigl/<name>, learning rate, val/ metrics, the Fig. 3 panels, "
             "the config as hparams; needs the tensorboard package): `tensorboard --logdir "
             "runs`.")] = LoggerChoice.jsonl,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train the self-supervised depth network on the shards' train split (validating on
    val each epoch when there is one).

    Writes the run folder: config.json, steps.jsonl and epochs.jsonl, checkpoints/ (state
    dicts: last.pt, the newest --keep-checkpoints epoch_NNN.pt), loss_curve.png and
    qualitative/ (Fig. 3 style). A run resumed with --resume continues exactly where its
    last checkpoint left it. Records
    stored at another size than --width x --height (native shards, mixed recording days)
    are resized as they are read (images INTER_AREA, masks nearest, K scaled; depth stays
    native for validation); shards built with `--resize WxH` at the input size skip that
    work (the fast path).

    Examples:

        geoprep train --mode stereo --epochs 10 --out runs/stereo-sigl --keep-checkpoints 5

        geoprep train --mode mono --no-sigl --max-steps 200 --height 96 --width 320
    """
    require_torch("train")
    import os
    from contextlib import nullcontext

    from geoprep.io.lock import workdir_lock
    from geoprep.segment.categories import category_map
    from geoprep.stages.runs import RUNS_DIR, run_name
    from geoprep.stages.train import masks_map, run_train
    from geoprep.train.trainer import TrainConfig
    from geoprep.workdir import workdir_path

    root = _shards(shards, workdir)
    names = masks_map(root)
    chosen = _names(categories) if categories is not None else None
    flat = _names(horizontal) if horizontal is not None else category_map(names).horizontal
    config = TrainConfig(
        mode=mode.value, sigl=sigl, category_map=names,
        horizontal=None if chosen is None else tuple(c for c in chosen if c in flat),
        vertical=None if chosen is None else tuple(c for c in chosen if c not in flat),
        category_weights=_weights(category_weight) if category_weight else None,
        sigl_region=sigl_region.value, sigl_window=sigl_window, sigl_stride=sigl_stride,
        sigl_weight=sigl_weight, sigl_scale_invariant=scale_invariant,
        min_region_pixels=min_region_pixels, photometric_at_scale=photometric_at_scale, epochs=epochs, max_steps=max_steps,
        batch_size=batch_size, height=height, width=width, lr=lr, lr_schedule=lr_schedule.value, flip=flip, seed=seed,
        device=device.value,
        precision=precision.value, keep_checkpoints=keep_checkpoints)
    run = out or workdir_path(workdir) / RUNS_DIR / run_name(mode.value, sigl, seed)
    writer = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 writes the run folder
    with workdir_lock(run, "train") if writer else nullcontext():  # one trainer per run folder
        summary = run_train(root, config, run, resume=resume, workers=workers,
                            progress=show_progress(quiet), logger=logger.value)
    typer.echo("\n".join(summary.lines()))


@app.command()
@handles_errors
def evaluate(
    target: Annotated[Path | None, typer.Argument(
        metavar="[RUN]", help="A run folder (its checkpoints/last.pt), a checkpoint file, or the "
                              "name of a run in `<workdir>/runs` (as `geoprep train` prints it). "
                              "Default: the run there trained last; omit with --predictions.",
        show_default=False)] = None,
    shards: ShardsArg = None,
    split: Annotated[str | None, typer.Option(
        help="Manifest split to evaluate. Default: test if the shards have one, else val, else train "
             "(with a warning that the scores are not held out).",
        show_default=False)] = None,
    cap: Annotated[list[float] | None, typer.Option(
        help="Depth cap (m), repeatable: --cap 80 --cap 50. Default 80.", show_default=False)] = None,
    crop: Annotated[CropChoice, typer.Option(help="Garg et al.'s crop, Eigen et al.'s, or none.")] = CropChoice.garg,
    median_scaling: Annotated[bool | None, typer.Option(
        "--median-scaling/--no-median-scaling",
        help="Scale each prediction by median(GT) / median(prediction). Default: on for "
             "mono-trained runs, off for stereo (metric through the baseline).", show_default=False)] = None,
    out: Annotated[Path | None, typer.Option(help="Where to write eval.json. Default: in the run folder.",
                                             show_default=False)] = None,
    batch_size: Annotated[int, typer.Option(min=1)] = 4,
    pictures: Annotated[int, typer.Option(min=0, help="Qualitative pictures to write.")] = 4,
    device: Annotated[DeviceChoice, typer.Option()] = DeviceChoice.cpu,
    predictions: Annotated[Path | None, typer.Option(
        help="Score predictions made elsewhere instead of a run: an (N, h, w) .npy in split "
             "order, as monodepth2's --save_pred_disps writes it (needs --ground-truth).",
        show_default=False)] = None,
    ground_truth: Annotated[Path | None, typer.Option(
        help="Score against this ground truth instead of the shards' depth: a KITTI "
             "data_depth_annotated tree (<train|val>/<drive>/proj_depth/groundtruth/image_0X/"
             "<frame>.png) or geoprep's npz (`geoprep depth --export-eval`, with "
             "--legacy-eigen for monodepth2's Eigen ground truth). A run's samples are found "
             "in it by drive, frame and side; --predictions follow --split-file (or the npz's "
             "own lines). monodepth2's pickled gt_depths.npz is not loaded.",
        show_default=False)] = None,
    split_file: Annotated[Path | None, typer.Option(
        help="The split file whose lines --predictions follows: a path, or a split geoprep "
             "ships (eigen, eigen_benchmark).", show_default=False)] = None,
    pred_kind: Annotated[PredKind, typer.Option(
        help="What --predictions holds: disparity (monodepth2's; depth = 1 / disparity after "
             "resizing) or depth.")] = PredKind.disparity,
    pred_scale: Annotated[float | None, typer.Option(
        help="Multiply predicted depth by S (monodepth2's stereo models: 5.4); turns median "
             "scaling off unless --median-scaling is given.", show_default=False)] = None,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Evaluate a trained run on a split's LiDAR ground truth, with the metrics of the
    paper's Table 1 (AbsRel, SqRel, RMSE, RMSE log, log10, delta < 1.25, 1.25^2, 1.25^3),
    overall and per semantic category; print the table and write eval.json.

    Ground truth is masked to (1e-3, cap) and cropped; predictions are resized to the
    ground truth's native size, scaled (mono), clipped to [1e-3, cap]; metrics are
    averaged per image.

    Examples:

        geoprep evaluate stereo-sigl-seed0 --cap 80 --cap 50

        geoprep evaluate mono-seed0 --split val --crop none

        geoprep evaluate runs/stereo-sigl/checkpoints/epoch_010.pt

        geoprep evaluate --predictions disps_eigen_benchmark_split.npy --ground-truth
        data_depth_annotated --split-file eigen_benchmark/test_files.txt --crop none

    With --predictions, each map is resized (bilinear) to its ground truth, a disparity
    inverted, multiplied by --pred-scale, then scored as above; median scaling is on
    unless --pred-scale is given (monodepth2's mono / stereo evaluations). eval.json
    goes to `<workdir>/evaluate/<predictions name>/` unless --out says otherwise.
    """
    if predictions is not None:
        _evaluate_predictions(predictions, ground_truth, split_file, pred_kind.value, pred_scale,
                              median_scaling, tuple(cap or (80.0,)), crop.value, out, workdir, quiet)
        return
    if split_file is not None or pred_scale is not None:
        raise typer.BadParameter("goes with --predictions (a run is scored on its shards' split)",
                                 param_hint="--split-file" if split_file is not None else "--pred-scale")
    require_torch("evaluate")
    from geoprep.stages.evaluate import run_evaluate
    from geoprep.stages.runs import find_run
    from geoprep.workdir import workdir_path

    summary = run_evaluate(find_run(target, workdir_path(workdir)), _shards(shards, workdir), split=split, caps=tuple(cap or (80.0,)),
                           crop=crop.value, median_scaling=median_scaling, out=out, batch_size=batch_size,
                           pictures=pictures, device=device.value, progress=show_progress(quiet),
                           ground_truth=ground_truth)
    typer.echo("\n".join(summary.lines()))


def _evaluate_predictions(predictions: Path, ground_truth: Path | None, split_file: Path | None,
                          kind: str, pred_scale: float | None, median_scaling: bool | None,
                          caps: tuple[float, ...], crop: str, out: Path | None,
                          workdir: Path | None, quiet: bool) -> None:
    from geoprep.splits import split_file as shipped_split_file
    from geoprep.stages.evaluate_predictions import run_evaluate_predictions
    from geoprep.workdir import workdir_path

    if ground_truth is None:
        raise typer.BadParameter("--predictions needs --ground-truth (an annotated tree or an "
                                 "npz from `geoprep depth --export-eval`)", param_hint="--ground-truth")
    if pred_scale is not None and not pred_scale > 0:
        raise typer.BadParameter(f"must be positive, got {pred_scale:g}", param_hint="--pred-scale")
    out = out or workdir_path(workdir) / "evaluate" / predictions.stem / "eval.json"
    split_file = shipped_split_file(split_file) if split_file is not None else None
    summary = run_evaluate_predictions(predictions, ground_truth, out, split_file, kind, pred_scale,
                                       median_scaling, caps, crop, progress=show_progress(quiet))
    typer.echo("\n".join(summary.lines()))
