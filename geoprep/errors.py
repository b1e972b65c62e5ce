"""The one error type of geoprep's I/O layer: bad input, named by file and line."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

OnError = Literal["fail", "skip"]
"""The ``--on-error`` policy: stop at the first bad input, or skip it and record it."""


class GeoprepError(Exception):
    """Bad input or a failed stage. ``str()`` reads ``path:line: reason``.

    Args:
        reason: what is wrong, in words a user can act on.
        path: the file or folder concerned, if any: a local path (kept as a ``Path``) or
            a URI (a ``str`` holding ``://``, e.g. ``s3://bucket/shards``, kept as given:
            ``Path`` would fold it to ``s3:/bucket/shards``).
        line: the 1-based line number in ``path``, if any.
    """

    def __init__(self, reason: str, path: str | Path | None = None, line: int | None = None):
        self.reason = reason
        self.path: str | Path | None = (
            path if path is None or (isinstance(path, str) and "://" in path) else Path(path))
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.path is not None:
            where = f"{self.path}:{self.line}: " if self.line is not None else f"{self.path}: "
        return where + self.reason


@dataclass(frozen=True)
class Skipped:
    """One input left out under ``--on-error skip`` (or the error that stopped a task):
    where, why, and for build-shards the split and sample it belonged to."""

    path: str
    line: int | None
    reason: str
    split: str | None = None
    sample: str | None = None

    @classmethod
    def from_error(cls, error: GeoprepError, split: str | None = None,
                   sample: str | None = None) -> Skipped:
        return cls(path=str(error.path), line=error.line, reason=error.reason, split=split,
                   sample=sample)

    def to_json(self) -> dict:
        """As reports and the manifest hold it (``split``/``sample`` only where known)."""
        out = {"path": self.path, "line": self.line, "reason": self.reason}
        if self.sample is not None:
            out = {"split": self.split, "sample": self.sample, **out}
        return out


@dataclass
class Policy:
    """The ``--on-error`` policy applied where bad input is met: :meth:`reject` raises
    under ``fail`` and records the skip under ``skip``."""

    on_error: OnError
    skipped: list[Skipped] = field(default_factory=list)

    def reject(self, error: GeoprepError, split: str | None = None,
               sample: str | None = None, skip_reason: str | None = None) -> None:
        """Raise ``error`` (``fail``; prefixed with the sample if given) or record it
        (``skip``; with ``skip_reason`` for its reason if given)."""
        if self.on_error == "fail":
            if sample is None:
                raise error
            raise GeoprepError(f"sample {sample!r} ({split}): {error.reason}", error.path,
                               error.line)
        self.skipped.append(Skipped(str(error.path), error.line, skip_reason or error.reason,
                                    split, sample))
