"""``geoprep demo``: the main job on the embedded default."""

from __future__ import annotations

from typing import Annotated

import typer

from geoprep.cli.common import QuietOpt, WorkdirOpt, app, handles_errors, parse_size
from geoprep.errors import GeoprepError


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

    Synthesises a drive (rolling LiDAR) into `<workdir>/synthetic`, runs `geoprep gravity`,
    `geoprep depth` and `geoprep segment` (with the committed demo segmenter,
    `geoprep/models/demo_segmenter.onnx`) on it, with previews, and checks them against
    the synthetic truth; exits 1 if gravity is off by more than 1e-6 deg, fewer than 97%
    of the depth pixels agree with the analytic depth, or (at 1242x375, the segmenter's
    training size) fewer than 95% of the labelled pixels get their true category.
    """
    from geoprep.stages.demo import format_summary, run_demo
    from geoprep.workdir import workdir_path

    summary = run_demo(workdir_path(workdir), frames=frames, size=parse_size(size), seed=seed,
                       progress=not quiet)
    typer.echo(format_summary(summary))
    if not summary.passed:
        raise GeoprepError("the outputs do not match the synthetic truth (see above)")
