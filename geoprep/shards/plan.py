"""Which sample goes to which split and shard: split files or a deterministic validation
fraction, the test-drive leakage guard, drive interleaving and shard packing.

Pure functions of sample lists (no file I/O except reading split files).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.confine import plain_name
from geoprep.kitti.splits import Sample, read_split
from geoprep.splits import shipped_split

VAL_BLOCK = 10
"""Consecutive frames of a drive that the validation fraction keeps together, so that
near-identical neighbouring frames do not straddle train and val."""


@dataclass(frozen=True)
class SplitFile:
    """One split file given to ``--splits``: its name (``train`` for ``train_files.txt``)."""

    name: str
    path: Path
    samples: tuple[Sample, ...]

    def line_of(self, sample: Sample) -> int | None:
        """The 1-based line of ``sample`` in the file (for error messages)."""
        wanted = sample.line()
        for number, line in enumerate(self.path.read_text(encoding="utf-8").splitlines(), 1):
            if " ".join(line.split()) == wanted:
                return number
        return None


def split_name(path: Path) -> str:
    """``train_files.txt`` -> ``train``; ``my_val.txt`` -> ``my_val``."""
    stem = path.name.removesuffix(".txt")
    return stem.removesuffix("_files") or stem


def read_split_args(specs: Sequence[str]) -> list[SplitFile]:
    """Parse ``--splits`` values: a folder (every ``*_files.txt`` in it), a file, or
    ``NAME=FILE``; a path that does not exist may name a shipped split
    (:mod:`geoprep.splits`: ``eigen_zhou``, ``eigen/test_files.txt``). Sorted by name.

    Raises:
        GeoprepError: a missing path, a folder with no split file, a malformed file,
            a split name that is not a plain name (it names the shard folder and files,
            so ``../x`` or ``/tmp/x`` would write outside the workdir), or two files
            claiming the same split name.
    """
    out: dict[str, SplitFile] = {}
    for spec in specs:
        name, sep, rest = spec.partition("=")
        path = Path(rest if sep else spec).expanduser()
        if not path.exists():
            path = shipped_split(str(path)) or path
        if path.is_dir():
            files = sorted(path.glob("*_files.txt"))
            if not files:
                raise GeoprepError("no split file (*_files.txt) in this folder", path)
            pairs = [(split_name(f), f) for f in files]
        else:
            pairs = [(name if sep else split_name(path), path)]
        for split, file in pairs:
            plain_name(split, "split name", file)
            if split in out:
                raise GeoprepError(f"split {split!r} given twice ({out[split].path} and {file}); "
                                   "name one with NAME=FILE", file)
            out[split] = SplitFile(split, file, tuple(read_split(file)))
    return [out[k] for k in sorted(out)]


def is_test_split(name: str) -> bool:
    """Splits whose drives the standard protocol keeps out of training: ``test*``."""
    return name.startswith("test")


def leaked_samples(splits: dict[str, Sequence[Sample]]) -> dict[str, list[Sample]]:
    """Per non-test split, its samples whose drive is a drive of any test split."""
    test_drives = {s.drive for name, ss in splits.items() if is_test_split(name) for s in ss}
    return {name: leaked for name, ss in splits.items() if not is_test_split(name)
            if (leaked := [s for s in ss if s.drive in test_drives])}


def check_leakage(splits: dict[str, Sequence[Sample]], allow: bool) -> dict[str, int]:
    """The leakage guard: fail if a train/val sample comes from a test split's drive.

    Returns:
        Leaked sample counts per split (empty, or allowed by ``allow``).

    Raises:
        GeoprepError: leakage without ``allow``, naming the splits, a drive and the flag.
    """
    leaked = leaked_samples(splits)
    if leaked and not allow:
        parts = ", ".join(f"{len(v)} of {name!r} (e.g. {v[0].line()!r})"
                          for name, v in sorted(leaked.items()))
        raise GeoprepError(f"test-split leakage: samples from the drives of a test split would "
                           f"land in {parts}; the standard protocol keeps every test drive out "
                           "of training. Fix the split files, or pass --allow-test-leakage "
                           "(recorded in the manifest)")
    return {name: len(v) for name, v in sorted(leaked.items())}


def _unit_hash(text: str) -> float:
    """A deterministic number in [0, 1) from ``text`` (sha256, platform independent)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2.0 ** 64


def fraction_splits(samples: Sequence[Sample], val_fraction: float,
                    exclude_drives: frozenset[str] = frozenset()) -> dict[str, list[Sample]]:
    """``train`` and ``val`` from all samples: blocks of :data:`VAL_BLOCK` consecutive
    frames of a drive go to val when the hash of (drive, block) is below the fraction.

    Samples of ``exclude_drives`` (the test drives) are left out of both. A small build
    keeps both splits where it can: a positive fraction that draws no block from two or
    more gives val the block of lowest hash, and one that draws every block gives train
    back the block of highest hash. A single block is always train (``evaluate`` then
    falls back on train).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise GeoprepError(f"--val-fraction must be in [0, 1), got {val_fraction}")
    kept = [s for s in sorted(samples) if s.drive not in exclude_drives]
    rank = {b: _unit_hash(b) for b in {f"{s.drive}/{s.frame // VAL_BLOCK}" for s in kept}}
    val_blocks = {b for b, h in rank.items() if h < val_fraction}
    if len(rank) < 2:
        val_blocks = set()
    elif val_fraction > 0 and not val_blocks:
        val_blocks = {min(rank, key=rank.__getitem__)}
    elif val_blocks == set(rank):
        val_blocks.discard(max(rank, key=rank.__getitem__))
    out: dict[str, list[Sample]] = {"train": [], "val": []}
    for s in kept:
        out["val" if f"{s.drive}/{s.frame // VAL_BLOCK}" in val_blocks else "train"].append(s)
    return {k: v for k, v in out.items() if v}


def interleave(samples: Sequence[Sample]) -> list[Sample]:
    """Spread each drive evenly over the sequence: sample i of a drive with n samples
    sorts at (i + 0.5) / n, so any run of consecutive samples (a shard) mixes the drives
    in proportion to their sizes. Deterministic; ties broken by drive, frame, side."""
    by_drive: dict[str, list[Sample]] = {}
    for s in sorted(set(samples)):
        by_drive.setdefault(s.drive, []).append(s)
    keyed = [((i + 0.5) / len(ss), s.drive, s.frame, s.side, s)
             for ss in by_drive.values() for i, s in enumerate(ss)]
    return [k[-1] for k in sorted(keyed, key=lambda k: k[:4])]


def pack_shards(sizes: np.ndarray, samples_per_shard: int | None, shard_bytes: int | None
                ) -> list[range]:
    """Consecutive index ranges, one per shard: at most ``samples_per_shard`` samples, or
    as many as fit in ``shard_bytes`` by the (estimated) ``sizes`` (at least one each).

    Shape: (S,) int64 bytes per sample -> list of ranges covering 0..S-1.
    """
    n = int(sizes.size)
    if samples_per_shard is not None:
        if samples_per_shard < 1:
            raise GeoprepError(f"--samples-per-shard must be >= 1, got {samples_per_shard}")
        return [range(i, min(i + samples_per_shard, n)) for i in range(0, n, samples_per_shard)]
    if shard_bytes is None or shard_bytes <= 0:
        raise GeoprepError("give --samples-per-shard N or a positive --shard-mb M")
    ranges, start = [], 0
    ends = np.cumsum(sizes)
    while start < n:
        base = ends[start - 1] if start else 0
        stop = int(np.searchsorted(ends, base + shard_bytes, side="right"))
        stop = max(stop, start + 1)
        ranges.append(range(start, stop))
        start = stop
    return ranges
