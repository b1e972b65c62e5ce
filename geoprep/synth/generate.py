"""Write a whole synthetic drive: plan it, write the per-drive files, then each frame."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from geoprep.synth.drive import SynthConfig, plan_drive, render_frame
from geoprep.synth.writer import (DrivePaths, drive_paths, remove_stale_frames,
                                  write_drive_files, write_frame)


def iter_generate(out: Path, config: SynthConfig) -> Iterator[int]:
    """Generate ``config``'s drive under ``out``, yielding each frame index once written.

    Same arguments give byte-identical files; files of frames beyond ``config.frames``
    left by an earlier run into the same folders are removed first.
    """
    drive = plan_drive(config)
    paths = paths_for(out, config)
    remove_stale_frames(paths, config.frames)
    write_drive_files(paths, drive)
    for frame in range(config.frames):
        write_frame(paths, frame, render_frame(drive, frame))
        yield frame


def paths_for(out: Path, config: SynthConfig) -> DrivePaths:
    """Where ``config``'s drive goes under ``out``."""
    return drive_paths(out, config.date, config.drive_name)


def generate(out: Path, config: SynthConfig) -> DrivePaths:
    """Generate the whole drive (see :func:`iter_generate`); return its folders."""
    for _ in iter_generate(out, config):
        pass
    return paths_for(out, config)
