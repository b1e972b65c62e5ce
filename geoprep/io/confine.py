"""Confinement of paths that come from data (split names, split-file lines, manifest
entries): each names a place inside its root, or is refused with a one-line error.

Two checks: :func:`plain_name` for one path component (a split or drive name) and
:func:`inside` for a relative path under a root, which also follows symlinks.
"""

from __future__ import annotations

import os
import posixpath
import re
from pathlib import Path

from geoprep.errors import GeoprepError

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
"""A plain name: letters, digits, ``_ . + -``; no separator, not ``.``/``..``, no leading
dot (no hidden or temporary names)."""


def plain_name(name: str, what: str, path: str | Path | None = None,
               line: int | None = None) -> str:
    """``name`` if it is one plain path component, else raise.

    Raises:
        GeoprepError: naming ``path`` (and ``line``): ``what`` is empty, holds a
            separator or ``..``, starts with a dot, or uses other characters.
    """
    if not _NAME.fullmatch(name) or ".." in name:
        raise GeoprepError(f"{what} {name!r} is not a plain name (letters, digits, '_', '.', "
                           "'+', '-'; no '/', '..' or leading dot)", path, line)
    return name


def relative_parts(relative: str, what: str, path: str | Path | None = None) -> list[str]:
    """The components of a ``/``-separated relative path, each a :func:`plain_name`.

    Raises:
        GeoprepError: an absolute path, an empty one, or a component that is not plain.
    """
    if not relative or relative.startswith("/") or "\\" in relative \
            or posixpath.isabs(relative) or os.path.isabs(relative):
        raise GeoprepError(f"{what} {relative!r} must be a relative path inside its folder",
                           path)
    return [plain_name(part, what, path) for part in relative.split("/")]


def inside(root: str | Path, relative: str, what: str, path: str | Path | None = None) -> Path:
    """``root / relative``, checked to stay inside ``root`` after symlinks resolve.

    Raises:
        GeoprepError: as :func:`relative_parts`, or the target resolves outside ``root``.
    """
    parts = relative_parts(relative, what, path)
    target = Path(root).joinpath(*parts)
    real_root = Path(root).resolve()
    if not target.resolve().is_relative_to(real_root):
        raise GeoprepError(f"{what} {relative!r} resolves outside {real_root} (a symlink "
                           "leaving the folder)", path)
    return target
