"""KITTI OXTS packets (``oxts/data/<frame>.txt``), parsed for a whole drive at once.

Each packet is one line of 30 whitespace-separated numbers in the order of
``schemas/kitti_oxts.json`` (KITTI's ``dataformat.txt``). All files are read, joined
and converted by one vectorised call; per-file checks run only to locate an error.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError, OnError, Policy, Skipped
from geoprep.kitti.files import list_frame_files, read_files
from geoprep.kitti.timestamps import MISSING, align_lines, read_timestamps
from geoprep.schemas import load_schema

OXTS_FIELDS: tuple[str, ...] = tuple(f["name"] for f in load_schema("kitti_oxts")["fields"])
N_FIELDS = len(OXTS_FIELDS)
_RANGES = np.array([f["range"] for f in load_schema("kitti_oxts")["fields"]], dtype=np.float64)
"""(30, 2) plausible [min, max] of each field (``range`` in the schema)."""
_INDEX = {name: i for i, name in enumerate(OXTS_FIELDS)}


@dataclass(frozen=True)
class OxtsTable:
    """The OXTS packets of one drive.

    Attributes:
        drive_dir: the drive folder.
        frames: (F,) int32 frame indices (file stems), ascending.
        values: (F, 30) float64 packet fields in ``OXTS_FIELDS`` order.
        timestamps_ns: (F,) int64 timestamps from ``oxts/timestamps.txt``.
        skipped: packets left out under the ``skip`` policy.
        lost: frame -> the skip record of each packet left out (a bad packet or its
            timestamp line).
    """

    drive_dir: Path
    frames: np.ndarray
    values: np.ndarray
    timestamps_ns: np.ndarray
    skipped: tuple[Skipped, ...] = field(default=())
    lost: dict[int, Skipped] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frames.size)

    def column(self, name: str) -> np.ndarray:
        """(F,) values of the field ``name`` (e.g. ``"roll"``)."""
        return self.values[:, _INDEX[name]]

    def columns(self, *names: str) -> np.ndarray:
        """(F, len(names)) values of several fields, e.g. ``columns("ax", "ay", "az")``."""
        return self.values[:, [_INDEX[n] for n in names]]


def _check_packet(content: bytes, path: str) -> np.ndarray:
    """Parse one packet strictly; raise naming the file and line on any defect."""
    tokens = content.decode("ascii", errors="replace").split()
    if len(tokens) != N_FIELDS:
        raise GeoprepError(f"expected {N_FIELDS} fields, found {len(tokens)}", path, 1)
    values = np.empty(N_FIELDS)
    for i, tok in enumerate(tokens):
        try:
            values[i] = float(tok)
        except ValueError:
            raise GeoprepError(f"field {i + 1} ({OXTS_FIELDS[i]}) is not a number: {tok[:30]!r}",
                               path, 1) from None
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise GeoprepError(f"field {bad[0] + 1} ({OXTS_FIELDS[bad[0]]}) is not finite", path, 1)
    bad = np.flatnonzero(~_plausible(values))
    if bad.size:
        lo, hi = _RANGES[bad[0]]
        raise GeoprepError(f"field {bad[0] + 1} ({OXTS_FIELDS[bad[0]]}) = {values[bad[0]]:.6g} "
                           f"is outside its plausible range [{lo:g}, {hi:g}]", path, 1)
    return values


def _plausible(values: np.ndarray) -> np.ndarray:
    """(..., 30) bool: each field inside its schema ``range``."""
    return (values >= _RANGES[:, 0]) & (values <= _RANGES[:, 1])


_SENTINEL = -7.0e300
"""A value no OXTS field can hold, parsed between packets to check their field counts."""


def parse_packets(contents: list[bytes], paths: list[str]) -> np.ndarray:
    """(F, 30) float64 from the raw bytes of F packet files.

    Fast path: one ``np.fromstring`` over all files joined by a sentinel number; each
    packet has exactly 30 fields iff the sentinels land every 31 values. If a count or
    a value is off, each file is parsed strictly to name the first bad one.

    Raises:
        GeoprepError: a packet has the wrong field count, non-numeric text, NaN/inf or
            a value outside its plausible range (``range`` in the schema).
    """
    count = len(contents)
    if not count:
        return np.zeros((0, N_FIELDS))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            flat = np.fromstring(f" {_SENTINEL!r} ".encode().join(contents), sep=" ")
        except (ValueError, DeprecationWarning):
            flat = np.zeros(0)
    if flat.size == (N_FIELDS + 1) * count - 1:
        rows = np.append(flat, _SENTINEL).reshape(count, N_FIELDS + 1)
        values = rows[:, :N_FIELDS]
        if (rows[:, N_FIELDS] == _SENTINEL).all() and _plausible(values).all():
            return np.ascontiguousarray(values)
    return np.stack([_check_packet(c, p) for c, p in zip(contents, paths)])


def read_oxts(drive_dir: str | Path, on_error: OnError = "fail") -> OxtsTable:
    """Read every OXTS packet of a drive with its timestamp.

    Line ``f`` of ``oxts/timestamps.txt`` holds the time of packet ``f``. A file with
    fewer lines than packets is laid on them by :func:`align_lines`: lines missing at
    gaps in the times are a bad timestamp of those packets (the later packets keep
    their true times); a short file whose missing lines cannot be placed is refused
    under either policy, since no packet's time could be trusted.

    Args:
        drive_dir: a KITTI drive folder (holding ``oxts/``).
        on_error: ``fail`` raises on the first bad packet or timestamp; ``skip`` leaves
            it out and records it in :attr:`OxtsTable.skipped`.

    Raises:
        GeoprepError: no OXTS data, a short timestamps file that cannot be aligned, or
            (``fail``) a bad packet or timestamp.
    """
    drive_dir = Path(drive_dir)
    folder = drive_dir / "oxts" / "data"
    frames, names = list_frame_files(folder, ".txt")
    if not names:
        raise GeoprepError("drive has no OXTS packets (oxts/data/*.txt missing or empty)", folder)
    stamps_path = drive_dir / "oxts" / "timestamps.txt"
    stamps = align_lines(read_timestamps(stamps_path), int(frames[-1]) + 1)
    if not stamps.located:
        raise stamps.error
    policy = Policy(on_error)
    lost: dict[int, Skipped] = {}
    contents = read_files(folder, names)
    paths = [f"{folder}/{name}" for name in names]
    try:
        values = parse_packets(contents, paths)
        keep = np.ones(len(paths), dtype=bool)
    except GeoprepError:
        values, keep = _parse_skipping(contents, paths, frames, policy, lost)

    ts = stamps.ns[frames]
    untimed = set(stamps.missing.tolist())
    for i in np.flatnonzero(keep & (ts == MISSING)):
        frame = int(frames[i])
        if frame in untimed:
            policy.reject(stamps.error, skip_reason=f"no timestamp line for frame {frame}: "
                                                    f"{stamps.error.reason}")
        else:
            policy.reject(GeoprepError(f"blank timestamp for frame {frame}", stamps_path,
                                       int(stamps.line_of[frame])))
        keep[i] = False
        lost[frame] = policy.skipped[-1]
    return OxtsTable(drive_dir=drive_dir, frames=frames[keep], values=values[keep],
                     timestamps_ns=ts[keep], skipped=tuple(lost[f] for f in sorted(lost)),
                     lost=lost)


def _parse_skipping(contents: list[bytes], paths: list[str], frames: np.ndarray,
                    policy: Policy, lost: dict[int, Skipped]) -> tuple[np.ndarray, np.ndarray]:
    """Values and kept mask of every packet, each bad one rejected by ``policy`` (the
    first raises under ``fail``) and its record put in ``lost`` under its frame."""
    values = np.full((len(paths), N_FIELDS), np.nan)
    keep = np.zeros(len(paths), dtype=bool)
    for i, (content, path) in enumerate(zip(contents, paths)):
        try:
            values[i] = _check_packet(content, path)
            keep[i] = True
        except GeoprepError as error:
            policy.reject(error)
            lost[int(frames[i])] = policy.skipped[-1]
    return values, keep
