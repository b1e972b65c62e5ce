"""``geoprep demo``: the main job on the embedded default."""

from __future__ import annotations

from typing import Annotated

import typer

from geoprep.cli.common import (QuietOpt, WorkdirOpt, app, handles_errors, parse_size,
                                require_torch, show_progress)
from geoprep.errors import GeoprepError
from geoprep.stages.demo_options import DemoOptions

DEFAULTS = DemoOptions()


@app.command()
@handles_errors
def demo(
    drives: Annotated[int, typer.Option(
        min=1, help="Training drives, each its own street (one more drive is the test drive). "
                    "One drive is memorised rather than learnt.")] = DEFAULTS.drives,
    frames: Annotated[int, typer.Option(min=2, help="Frames of each synthetic drive.")] = DEFAULTS.frames,
    size: Annotated[str, typer.Option(help="Synthetic image size WIDTHxHEIGHT.")] = "{}x{}".format(*DEFAULTS.size),
    seed: Annotated[int, typer.Option(
        min=0, help="Seed of the training drive; the test drive's is SEED+100.")] = DEFAULTS.seed,
    resize: Annotated[str, typer.Option(
        help="Training image size WIDTHxHEIGHT (multiples of 32), passed to "
             "`build-shards --resize`.")] = "{}x{}".format(*DEFAULTS.resize),
    steps: Annotated[int, typer.Option(min=1, help="Training steps (the budget).")] = DEFAULTS.steps,
    batch_size: Annotated[int, typer.Option(min=1, help="Training batch size.")] = DEFAULTS.batch_size,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """The whole chain on the embedded default: no KITTI download needed.

    Synthesises --drives + 1 drives (rolling LiDAR) into `<workdir>/synthetic`: drives
    1..N to train on (the last frame of each for validation) and drive N + 1 held out for
    the test. Then runs
    `geoprep gravity`, `geoprep depth`, `geoprep segment` (with the committed demo
    segmenter, `geoprep/models/demo_segmenter.onnx`, both cameras), `geoprep build-shards`
    (stereo, `--resize`, split files in `<workdir>/splits/demo/`), `geoprep train`
    (stereo + SIGL on flat, vehicle and construction, `--steps` steps, into
    `<workdir>/runs/demo`) and `geoprep evaluate` on the test drive. It prints every
    stage's summary, the metrics table (Garg crop, cap 80 m) and the paths of the
    pictures. A re-run resumes the training run.

    Checks against the synthetic truth; exits 1 if gravity is off by more than 1e-6 deg,
    fewer than 97% of the depth pixels agree with the analytic depth, or (at 1242x375, the
    segmenter's training size) fewer than 95% of the labelled pixels get their true
    category. The depth metrics are printed, not bounded: they depend on the budget and
    on the number of training drives (one drive is memorised: more steps then make the
    test drive worse; see pipelines/ablation_results.md for training on several streets).
    """
    require_torch("demo")
    from geoprep.stages.demo import format_summary, run_demo
    from geoprep.io.lock import workdir_lock
    from geoprep.workdir import workdir_path

    options = DemoOptions(drives=drives, frames=frames, size=parse_size(size), seed=seed,
                          resize=parse_size(resize), steps=steps, batch_size=batch_size,
                          lr=DEFAULTS.lr)
    wd = workdir_path(workdir)
    with workdir_lock(wd, "demo"):
        summary = run_demo(wd, options, progress=show_progress(quiet))
    typer.echo(format_summary(summary))
    if not summary.passed:
        raise GeoprepError("the outputs do not match the synthetic truth (see above)")
