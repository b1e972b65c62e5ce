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


GAP_FACTOR = 1.5
"""A step of at least this many periods between two timestamp lines is a gap."""


@dataclass(frozen=True)
class Alignment:
    """A timestamps file laid against its sensor's frames (line ``f`` holds frame ``f``).

    Attributes:
        ns: (max(count, L),) int64 ns per frame; ``MISSING`` where no time is known.
        line_of: (max(count, L),) int64 1-based line of each frame's time (0: missing).
        missing: (M,) int64 frames whose line is missing at a gap in the times.
        error: why lines are missing, naming the file (and the line after the first
            gap); None when the file has a line for every frame.
        located: whether the missing lines were placed at gaps (False: the file is
            short with no gap to place them, so ``ns`` is the file as read).
    """

    ns: np.ndarray
    line_of: np.ndarray
    missing: np.ndarray
    error: GeoprepError | None
    located: bool


def align_lines(stamps: Timestamps, count: int) -> Alignment:
    """Place the lines of ``stamps`` on ``count`` frames when the file is short.

    The rule: a file with L >= ``count`` lines is taken as it is (a dropped packet leaves
    a gap in the times with as many lines as packets). A shorter file lost lines; they
    are located at the gaps of >= ``GAP_FACTOR`` periods (the lower median step between
    non-blank lines), each holding round(step / period) - 1 missing lines. If the gaps
    hold exactly ``count - L`` lines, the alignment is unambiguous: every line after a
    gap moves to its true frame and ``missing`` lists the frames at the gaps. With no
    gap, lines lost at the start or the end cannot be told apart (``located`` False).

    Raises:
        GeoprepError: the gaps hold another number of lines than are missing: no
            frame's time can be trusted (names the file and the line after the first gap).
    """
    lines = stamps.ns.size
    short = count - lines
    none = np.zeros(0, dtype=np.int64)
    as_read = np.arange(1, lines + 1)
    if short <= 0:
        return Alignment(stamps.ns, as_read, none, None, True)
    valid = np.flatnonzero(stamps.ns != MISSING)
    steps = np.diff(stamps.ns[valid]).astype(np.float64)
    spans = np.diff(valid)
    extra = np.zeros(steps.size, dtype=np.int64)
    period = 0.0
    if steps.size >= 2:
        rates = np.sort(steps / spans)
        period = float(rates[(rates.size - 1) // 2])
        extra = np.floor(steps / period - spans + (2 - GAP_FACTOR)).clip(0).astype(np.int64)
    gaps = np.flatnonzero(extra)
    summary = f"{short} timestamp line(s) missing ({lines} lines for {count} frames)"
    if not gaps.size:
        return Alignment(stamps.ns, as_read, none, GeoprepError(
            f"{summary} and no gap in the times to place them: lines lost at the start "
            "cannot be told from lines lost at the end", stamps.path), located=False)
    first = int(gaps[0])
    after = int(valid[first]) + 1  # 1-based line before the first gap
    where = f"gap of {steps[first] / 1e6:.0f} ms after line {after}" + (
        f", and {gaps.size - 1} more gap(s)" if gaps.size > 1 else "")
    if int(extra.sum()) != short:
        raise GeoprepError(
            f"{summary}, but the gaps of >= {GAP_FACTOR}x the period ({period / 1e6:.0f} ms) "
            f"hold {int(extra.sum())} ({where}): no frame's time can be trusted",
            stamps.path, int(valid[first + 1]) + 1)
    shift = np.zeros(lines, dtype=np.int64)
    shift[valid[gaps + 1]] = extra[gaps]
    frame_of_line = np.arange(lines) + np.cumsum(shift)
    ns = np.full(count, MISSING, dtype=np.int64)
    ns[frame_of_line] = stamps.ns
    line_of = np.zeros(count, dtype=np.int64)
    line_of[frame_of_line] = as_read
    error = GeoprepError(f"{short} timestamp line(s) missing ({where})", stamps.path,
                         int(valid[first + 1]) + 1)
    return Alignment(ns, line_of, np.flatnonzero(line_of == 0), error, True)
