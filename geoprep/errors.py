"""The one error type of geoprep's I/O layer: bad input, named by file and line."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

OnError = Literal["fail", "skip"]
"""The ``--on-error`` policy: stop at the first bad input, or skip it and record it."""


class GeoprepError(Exception):
    """Bad input or a failed stage. ``str()`` reads ``path:line: reason``.

    Args:
        reason: what is wrong, in words a user can act on.
        path: the file or folder concerned, if any.
        line: the 1-based line number in ``path``, if any.
    """

    def __init__(self, reason: str, path: str | Path | None = None, line: int | None = None):
        self.reason = reason
        self.path = Path(path) if path is not None else None
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.path is not None:
            where = f"{self.path}:{self.line}: " if self.line is not None else f"{self.path}: "
        return where + self.reason


@dataclass(frozen=True)
class Skipped:
    """One input left out under ``--on-error skip``: where, and why."""

    path: str
    line: int | None
    reason: str

    @classmethod
    def from_error(cls, error: GeoprepError) -> Skipped:
        return cls(path=str(error.path), line=error.line, reason=error.reason)
