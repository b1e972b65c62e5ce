"""Staged rebuilds of a folder: the new version is built beside the published one and
swapped in whole, so a reader sees the old complete version or the new complete one,
and a failed or killed build leaves the old one untouched.

``<parent>/.<name>.staging`` holds the build in progress; it is seeded with hard links
of the published files (free, and a finished file of the same name and bytes is reused
by resume logic) and survives a failure, so a re-run resumes in it. :func:`publish`
swaps it in with one ``renameat2(RENAME_EXCHANGE)`` on Linux, else two renames whose
interruption :func:`recover` repairs on the next run.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from geoprep.errors import GeoprepError


def staging_path(folder: Path) -> Path:
    """``<parent>/.<name>.staging``: where the next version of ``folder`` is built."""
    return folder.parent / f".{folder.name}.staging"


def _old_path(folder: Path) -> Path:
    return folder.parent / f".{folder.name}.old"


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def recover(folder: Path) -> None:
    """Finish a publish that was interrupted between its two renames (fallback path)."""
    old = _old_path(folder)
    if old.exists():
        if folder.exists():
            shutil.rmtree(old)
        else:
            os.rename(old, folder)


def _link_or_copy(source: str, dest: str) -> None:
    try:
        os.link(source, dest)
    except OSError:  # a filesystem without hard links
        shutil.copy2(source, dest)


def open_staging(folder: Path, keep: Callable[[Path], bool]) -> Path:
    """The staging folder of ``folder``: the one a failed run left (resumed as it is), or
    a new one seeded with hard links of the published files that ``keep`` accepts."""
    recover(folder)
    stage = staging_path(folder)
    if stage.is_dir():
        return stage
    seeding = folder.parent / f".{folder.name}.seeding"
    if seeding.exists():
        shutil.rmtree(seeding)
    if folder.is_dir():
        shutil.copytree(folder, seeding, copy_function=_link_or_copy,
                        ignore=lambda d, names: [n for n in names
                                                 if (Path(d) / n).is_file()
                                                 and not keep(Path(d) / n)])
    else:
        seeding.mkdir(parents=True)
    os.rename(seeding, stage)
    return stage


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where unsupported."""
    if sys.platform != "linux":
        return False
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(code, os.strerror(code), str(b))


def publish(folder: Path, stage: Path) -> None:
    """Put the complete ``stage`` in ``folder``'s place in one step; delete the old one.

    Raises:
        GeoprepError: the swap failed (the published folder is then unchanged).
    """
    try:
        if not folder.exists():
            os.rename(stage, folder)
        elif _exchange(stage, folder):
            shutil.rmtree(stage)  # it now holds the old version
        else:
            old = _old_path(folder)
            os.rename(folder, old)
            os.rename(stage, folder)
            shutil.rmtree(old)
        _fsync_dir(folder.parent)
    except OSError as exc:
        raise GeoprepError(f"cannot publish the new build: {exc.strerror}", folder) from None
