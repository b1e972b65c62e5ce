"""Training runs in the workdir: ``<workdir>/runs/<name>``, where ``geoprep train`` writes by
default and where ``geoprep evaluate RUN`` looks a run up by name (torch-free)."""

from __future__ import annotations

from pathlib import Path

from geoprep.errors import GeoprepError
from geoprep.fix_commands import command

RUNS_DIR = "runs"


def run_name(mode: str, sigl: bool, seed: int) -> str:
    """The default name of a run: ``<mode>[-sigl]-seed<S>``, e.g. ``stereo-sigl-seed0``."""
    return f"{mode}{'-sigl' if sigl else ''}-seed{seed}"


def find_run(target: Path | None, workdir: Path) -> Path:
    """The run folder or checkpoint ``geoprep evaluate`` reads.

    ``target`` as given when it exists, else ``<workdir>/runs/<target>`` or
    ``<workdir>/<target>``; None: the run in
    ``<workdir>/runs`` whose ``checkpoints/last.pt`` is newest.

    Raises:
        GeoprepError: nothing found (names the command that trains one).
    """
    runs = workdir / RUNS_DIR
    if target is not None:
        for candidate in (Path(target), runs / target, workdir / target):
            if candidate.exists():
                return candidate
        raise GeoprepError(f"no run or checkpoint here, nor in {runs}: run "
                           f"`{command('train', workdir)}` first or name one", target)
    trained = sorted(runs.glob("*/checkpoints/last.pt"), key=lambda p: p.stat().st_mtime_ns)
    if not trained:
        raise GeoprepError(f"no trained run in this workdir: run `{command('train', workdir)}` "
                           "first, or give a run folder or checkpoint, or --predictions P.npy "
                           "with --ground-truth", runs)
    return trained[-1].parent.parent
