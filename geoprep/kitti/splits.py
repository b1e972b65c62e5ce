"""Split files of the field: one sample a line, ``2011_09_26/2011_09_26_drive_0002_sync
0000000069 l`` (``l`` = image_02, ``r`` = image_03), as in monodepth2's ``splits/``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geoprep.errors import GeoprepError
from geoprep.io.confine import plain_name
from geoprep.splits import shipped_names

SIDES = {"l": 2, "r": 3}
"""Split side letter -> camera number."""


@dataclass(frozen=True, order=True)
class Sample:
    """One (drive, frame, side) sample; ``camera`` is 2 for ``l``, 3 for ``r``."""

    date: str
    drive: str
    frame: int
    side: str

    @property
    def camera(self) -> int:
        return SIDES[self.side]

    def line(self) -> str:
        """The split-file line of this sample."""
        return f"{self.date}/{self.drive} {self.frame:010d} {self.side}"


def read_split(path: str | Path) -> list[Sample]:
    """Parse a split file; blank lines are ignored.

    Raises:
        GeoprepError: missing file, a malformed line, or a date or drive that is not a
            plain folder name (``..``, ``/``: it would leave the raw root; names file and
            line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise GeoprepError("split file missing (geoprep ships these splits by name: "
                           + ", ".join(shipped_names()) + ")", path) from None
    except UnicodeDecodeError:
        raise GeoprepError("split file is not UTF-8 text", path) from None
    except OSError as exc:
        raise GeoprepError(f"split file unreadable: {exc.strerror}", path) from None
    samples = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3 or fields[0].count("/") != 1 or not fields[1].isdigit() \
                or fields[2] not in SIDES:
            raise GeoprepError("expected 'DATE/DRIVE FRAME l|r', e.g. "
                               f"'2011_09_26/2011_09_26_drive_0002_sync 0000000069 l', got "
                               f"{line.strip()[:80]!r}", path, number)
        date, drive = (plain_name(n, what, path, number)
                       for n, what in zip(fields[0].split("/"), ("date folder", "drive")))
        samples.append(Sample(date=date, drive=drive, frame=int(fields[1]), side=fields[2]))
    if not samples:
        raise GeoprepError("split file has no samples", path)
    return samples
