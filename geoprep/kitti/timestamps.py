"""KITTI ``timestamps.txt`` files, parsed exactly to int64 nanoseconds.

KITTI writes ``YYYY-MM-DD HH:MM:SS.fffffffff`` (9 fractional digits, UTC as recorded)
one line per frame. Real drives contain blank lines for frames without a timestamp,
and some files lack the final newline; both are handled without losing digits.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError

_LINE = re.compile(r"^(\d{4}-\d{2}-\d{2}) (\d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?$")
MISSING = np.iinfo(np.int64).min
"""Sentinel in :attr:`Timestamps.ns` for a blank line."""


@dataclass(frozen=True)
class Timestamps:
    """Per-frame timestamps of one sensor.

    Attributes:
        path: the file they were read from.
        ns: (F,) int64 nanoseconds since the Unix epoch; ``MISSING`` where the line is blank.
    """

    path: Path
    ns: np.ndarray

    def __len__(self) -> int:
        return int(self.ns.size)

    def blank_frames(self) -> np.ndarray:
        """(B,) frame indices whose line is blank."""
        return np.flatnonzero(self.ns == MISSING)

    def at(self, frame: int) -> int:
        """Timestamp of ``frame`` in ns; raises if absent or blank (names file and line)."""
        if not 0 <= frame < self.ns.size:
            raise GeoprepError(f"no timestamp for frame {frame} (file has {self.ns.size} lines)",
                               self.path)
        value = int(self.ns[frame])
        if value == MISSING:
            raise GeoprepError(f"blank timestamp for frame {frame}", self.path, frame + 1)
        return value


def parse_timestamp_lines(lines: list[str], path: Path) -> np.ndarray:
    """Parse timestamp lines to (F,) int64 ns; blank lines become ``MISSING``.

    Fast path: every line is a full 9-digit KITTI timestamp, parsed by numpy in one call;
    otherwise each line is checked against the format.

    Raises:
        GeoprepError: a non-blank line is not a KITTI timestamp (names file and line).
    """
    if all(len(line) == 29 and line[10] == " " and line[19] == "." for line in lines):
        try:
            return np.array([line[:10] + "T" + line[11:] for line in lines],
                            dtype="datetime64[ns]").astype(np.int64)
        except ValueError:
            pass
    iso = []
    blank = np.zeros(len(lines), dtype=bool)
    for number, line in enumerate(lines):
        text = line.strip()
        if not text:
            blank[number] = True
            iso.append("1970-01-01T00:00:00")
            continue
        match = _LINE.match(text)
        if match is None:
            raise GeoprepError(f"not a timestamp 'YYYY-MM-DD HH:MM:SS.fffffffff': {text[:40]!r}",
                               path, number + 1)
        day, clock, frac = match.groups()
        iso.append(f"{day}T{clock}.{(frac or '').ljust(9, '0')}")
    try:
        ns = np.array(iso, dtype="datetime64[ns]").astype(np.int64)
    except ValueError as exc:
        raise GeoprepError(f"invalid date or time: {exc}", path) from None
    ns[blank] = MISSING
    return ns


def check_increasing(ns: np.ndarray, path: Path) -> None:
    """Refuse (F,) timestamps that repeat or go back in time (blank lines ignored).

    Raises:
        GeoprepError: naming the file and the line of the first offending timestamp.
    """
    lines = np.flatnonzero(ns != MISSING)
    if lines.size < 2:
        return
    values = ns[lines]
    bad = np.flatnonzero(values[1:] <= values[:-1])
    if bad.size:
        i = int(bad[0])
        what = "repeats" if values[i + 1] == values[i] else "goes back in time from"
        raise GeoprepError(f"timestamp {what} the one on line {int(lines[i]) + 1} "
                           "(timestamps must increase strictly)", path, int(lines[i + 1]) + 1)


def read_timestamps(path: str | Path) -> Timestamps:
    """Read one ``timestamps.txt``; a single trailing newline adds no frame.

    Raises:
        GeoprepError: missing or not text, a malformed line, or timestamps that do not
            increase strictly (names file and line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise GeoprepError("timestamps file missing", path) from None
    except UnicodeDecodeError:
        raise GeoprepError("timestamps file is not ASCII text", path) from None
    except OSError as exc:
        raise GeoprepError(f"timestamps file unreadable: {exc.strerror}", path) from None
    lines = text.split("\n")
    if lines and lines[-1].strip() == "":
        lines.pop()
    ns = parse_timestamp_lines(lines, path)
    check_increasing(ns, path)
    return Timestamps(path=path, ns=ns)


def format_timestamp(ns: int) -> str:
    """KITTI text for ``ns`` nanoseconds since the epoch (inverse of parsing)."""
    text = str(np.datetime64(int(ns), "ns"))
    day, clock = text.split("T")
    return f"{day} {clock}"
