"""Shards for the reader tests, built once per session by ``geoprep build-shards`` on
small synthetic drives (two drives, so shards interleave them)."""

from __future__ import annotations

from pathlib import Path

import pytest

from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.oracle import synth_workdir

FRAMES = 6
SAMPLES = 2 * (FRAMES - 2) * 2
"""Mode both: frames 1..4 of 2 drives, 2 sides."""
_BUILT: dict[tuple, Path] = {}
_RAW: dict[str, tuple[Path, Path]] = {}


def _workdir(factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    if "raw" not in _RAW:
        _RAW["raw"] = synth_workdir(factory.mktemp("reader-raw"), frames=FRAMES, drives=(1, 2))
    return _RAW["raw"]


def built_shards(factory: pytest.TempPathFactory, *, resize: tuple[int, int] | None = None,
                 codec: str | None = None, samples_per_shard: int = 3,
                 val_fraction: float = 0.0, formats: tuple[str, ...] = ("parquet", "hdf5")
                 ) -> Path:
    """``<workdir>/shards`` of a build with these options; cached."""
    key = (resize, codec, samples_per_shard, val_fraction, formats)
    if key not in _BUILT:
        raw, work = _workdir(factory)
        out = factory.mktemp("reader-work")
        options = ShardOptions(formats=formats, samples_per_shard=samples_per_shard,
                               workers=1, val_fraction=val_fraction, resize=resize, codec=codec)
        # masks and gravity come from the shared workdir; shards go to their own
        for item in work.iterdir():
            (out / item.name).symlink_to(item)
        run_build_shards(raw, out, options, progress=False, command="test")
        _BUILT[key] = out / "shards"
    return _BUILT[key]
