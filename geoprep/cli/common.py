"""Shared pieces of the command line: the Typer app, common options, error mapping.

Exit codes: 0 ok, 1 failed (bad input or a failed stage), 2 bad usage.
"""

from __future__ import annotations

import functools
import os
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Callable, TypeVar

import typer

from geoprep import __version__
from geoprep.errors import GeoprepError
from geoprep.io.atomic import storage_errno
from geoprep.log import setup_logging

app = typer.Typer(
    name="geoprep",
    help="Data preparation for geo-supervised depth prediction on KITTI: gravity in the "
         "camera frame from OXTS, LiDAR depth ground truth, semantic masks, sharded "
         "training records, SIGL training and Eigen evaluation; synthetic KITTI drives "
         "with known truth for all of it. `geoprep demo` runs the whole chain.",
    add_completion=True, no_args_is_help=True, pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)

F = TypeVar("F", bound=Callable[..., None])

WorkdirOpt = Annotated[Path | None, typer.Option(
    "--workdir", "-w", envvar="GEOPREP_WORKDIR", show_default="./geoprep-work",
    help="Folder holding every stage's outputs (gravity.parquet, depth/, masks/, shards/) "
         "and geoprep.json, which records the raw root for later stages.")]
RawArg = Annotated[Path | None, typer.Argument(
    help="KITTI raw root: a folder of date folders (2011_09_26/), one date folder, or one "
         "drive folder. Default: the root recorded in the workdir.", show_default=False)]
QuietOpt = Annotated[bool, typer.Option(
    "--quiet", "-q", help="No progress bars (they are shown on a terminal only).")]
SchedulerOpt = Annotated[str | None, typer.Option(
    metavar="ADDRESS", help="Run the stage's tasks on a Dask distributed cluster, e.g. "
                            "tcp://host:8786 (pip install 'geoprep[dask]'; recipe in "
                            "docs/scale-out.md). Workers must see the raw root and the "
                            "workdir at the same paths (a shared file system).",
    show_default=False)]


class OnErrorChoice(str, Enum):
    fail = "fail"
    skip = "skip"


class CameraChoice(str, Enum):
    left = "2"
    right = "3"
    both = "both"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"geoprep {__version__}")
        raise typer.Exit()


@app.callback()
def _group(
    verbose: Annotated[int, typer.Option(
        "--verbose", "-v", count=True, help="More log lines on stderr: -v info, -vv debug.")] = 0,
    version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Staged CLIs over a shared --workdir; run `geoprep COMMAND --help` for each."""
    setup_logging(verbose)


def require_torch(command: str) -> None:
    """Raise a one-line GeoprepError if torch is not installed (a data-only install)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise GeoprepError(f"`geoprep {command}` needs torch, which this install lacks: pip "
                           "install 'geoprep[train]' (keeps a torch you installed first, e.g. "
                           "a CUDA build)") from None


def show_progress(quiet: bool) -> bool:
    """Progress bars unless --quiet, and only on a terminal: a log file or CI gets the
    summaries without thousands of bar updates."""
    return not quiet and sys.stderr.isatty()


def one_line(error: GeoprepError) -> str:
    """``str(error)`` on one line: for an error re-raised by torch's DataLoader from a
    worker process (its text is the worker's traceback, ending in the error itself), that
    last line; a library's multi-line message quoted in a reason, joined by spaces."""
    text = str(error)
    if "\nOriginal Traceback" in text:
        last = text.rstrip().splitlines()[-1]
        text = last.removeprefix(f"{GeoprepError.__module__}.{GeoprepError.__qualname__}: ")
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def handles_errors(command: F) -> F:
    """Print a GeoprepError, or a storage failure (disk full, quota, read-only), as one
    line on stderr and exit with status 1."""
    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except GeoprepError as error:
            typer.echo(f"error: {one_line(error)}", err=True)
            raise typer.Exit(1) from None
        except OSError as exc:
            code = storage_errno(exc)
            if code is None:
                raise
            where = f"{exc.filename}: " if exc.filename else ""
            typer.echo(f"error: {where}cannot write: {os.strerror(code).lower()}", err=True)
            raise typer.Exit(1) from None
    return wrapper  # type: ignore[return-value]


def parse_size(text: str) -> tuple[int, int]:
    """``"1242x375"`` -> (1242, 375); raises typer.BadParameter otherwise."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 1242x375, got {text!r}") from None
    return width, height


def cameras_of(choice: CameraChoice) -> tuple[int, ...]:
    """``--camera`` -> camera numbers: (2,), (3,) or (2, 3)."""
    return (2, 3) if choice is CameraChoice.both else (int(choice.value),)
