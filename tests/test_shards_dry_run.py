"""``geoprep build-shards --dry-run``: the standard splits planned at full scale on a
stand-in raw tree (real drive names and frame counts, tiny hard-linked files)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.kitti.splits import read_split
from geoprep.shards.manifest import read_manifest
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.shards_dry_run import format_dry_run, frame_ranges, run_dry_run
from tests.standin_tree import standin_tree

FULL = ("eigen_zhou", "eigen/test_files.txt")
FILES = {"train": "eigen_zhou/train_files.txt", "val": "eigen_zhou/val_files.txt",
         "test": "eigen/test_files.txt"}


@pytest.fixture(scope="module")
def standin(tmp_path_factory, shared_splits) -> Path:
    """A stand-in tree for the field's split files (the shipped copies are planned by name)."""
    root = tmp_path_factory.mktemp("standin") / "raw"
    standin_tree(root, [shared_splits / f for f in FILES.values()])
    return root


def test_full_eigen_zhou_and_eigen_test_plan_has_the_split_files_counts(standin, shared_splits,
                                                                        tmp_path):
    work = tmp_path / "work"
    report = run_dry_run(standin, work, ShardOptions(splits=FULL, mode="stereo"))
    lines = {split: set(read_split(shared_splits / f)) for split, f in FILES.items()}
    assert {k: s.samples for k, s in report.splits.items()} == {k: len(v) for k, v in lines.items()}
    assert report.samples == 39810 + 4424 + 697
    assert {k: s.drives for k, s in report.splits.items()} == \
        {k: len({x.drive for x in v}) for k, v in lines.items()}
    assert report.drives == len({x.drive for v in lines.values() for x in v})
    assert not report.missing and not report.absent and report.leaked == {}
    assert all(s.shards >= 1 and s.bytes > 0 for s in report.splits.values())
    assert report.splits["train"].shards > report.splits["test"].shards
    assert not work.exists()  # nothing written
    text = format_dry_run(report)
    assert "39810 samples" in text and "nothing written" in text and "geoprep gravity" in text
    # mode both needs frame - 1: the test split's frame-0 samples, one line for all drives
    both = run_dry_run(standin, work, ShardOptions(splits=FULL, mode="both"))
    frame0 = [s for s in lines["test"] if s.frame == 0]
    assert both.splits["test"].samples == len(lines["test"]) - len(frame0)
    assert [(g.split, g.frames, g.samples) for g in both.missing] == [("test", "0", len(frame0))]
    assert len(both.missing[0].drives) == len({s.drive for s in frame0})


def _small_tree(root: Path) -> tuple[Path, Path]:
    """Two drives of a hand-made split, the stand-in tree for it, and its split folder."""
    splits = root / "splits"
    splits.mkdir()
    train = [f"2011_09_28/2011_09_28_drive_0001_sync {f:010d} l" for f in range(1, 30)]
    test = [f"2011_09_26/2011_09_26_drive_0002_sync {f:010d} r" for f in range(1, 6)]
    (splits / "train_files.txt").write_text("\n".join(train) + "\n")
    (splits / "test_files.txt").write_text("\n".join(test) + "\n")
    raw = root / "raw"
    standin_tree(raw, sorted(splits.glob("*.txt")))
    return raw, splits


def test_missing_drives_and_frames_are_listed_per_drive_as_ranges(tmp_path):
    raw, splits = _small_tree(tmp_path)
    drive = raw / "2011_09_28" / "2011_09_28_drive_0001_sync"
    for frame in (*range(10, 15), 20):
        (drive / "velodyne_points" / "data" / f"{frame:010d}.bin").unlink()
    shutil.rmtree(raw / "2011_09_26" / "2011_09_26_drive_0002_sync")
    report = run_dry_run(raw, tmp_path / "work", ShardOptions(splits=(str(splits),),
                                                              mode="stereo"))
    assert report.absent == {"test": {"2011_09_26_drive_0002_sync": 5}}
    assert [(g.split, g.frames, g.drives, g.samples) for g in report.missing] == \
        [("train", "10-14, 20", ("2011_09_28_drive_0001_sync",), 6)]
    assert report.splits["train"].samples == 29 - 6 and "test" in report.splits
    text = format_dry_run(report)
    assert "2011_09_26 drive 0002" in text and "frames 10-14, 20 of 2011_09_28 drive 0001" in text


def test_the_leakage_guard_runs(tmp_path):
    raw, splits = _small_tree(tmp_path)
    with (splits / "train_files.txt").open("a") as f:
        f.write("2011_09_26/2011_09_26_drive_0002_sync 0000000003 l\n")
    options = ShardOptions(splits=(str(splits),), mode="stereo")
    with pytest.raises(GeoprepError, match="test-split leakage"):
        run_dry_run(raw, tmp_path / "work", options)
    report = run_dry_run(raw, tmp_path / "work", ShardOptions(splits=(str(splits),), mode="stereo",
                                                              allow_test_leakage=True))
    assert report.leaked == {"train": 1}


@pytest.mark.parametrize("flag", ["--dry-run", "--plan-only"])
def test_command_line_dry_run_writes_nothing(tmp_path, flag):
    raw, splits = _small_tree(tmp_path)
    work = tmp_path / "work"
    result = CliRunner().invoke(app, ["build-shards", str(raw), "-w", str(work), "--splits",
                                      str(splits), "--mode", "stereo", flag])
    assert result.exit_code == 0, result.output
    assert "34 sample(s) in 2 split(s) from 2 drive(s)" in result.output
    assert "train: 29 samples" in result.output and "test: 5 samples" in result.output
    assert not work.exists()


def test_frame_ranges():
    assert frame_ranges([5, 0, 1, 2, 7, 8, 2]) == "0-2, 5, 7-8"
    assert frame_ranges(range(0, 40, 2), limit=3) == "0, 2, 4, ... (17 more ranges)"


@pytest.mark.parametrize("resize", [None, (64, 32)])
def test_dry_run_plans_what_the_build_writes(tmp_path, resize):
    """On a real (synthetic) workdir, the dry run's samples and shards per split are the
    build's, its byte estimate near the bytes written, and the build's stage outputs are
    found (nothing left to run)."""
    raw, work = synth_workdir(tmp_path, frames=5, drives=(1, 2), size=(160, 64))
    options = ShardOptions(resize=resize, shard_mb=0.15, val_fraction=0.4, workers=1)
    report = run_dry_run(raw, work, options)
    assert not (work / "shards").exists() and report.needs == []
    run_build_shards(raw, work, options, progress=False)
    manifest = read_manifest(work / "shards")
    assert {k: (s.samples, s.shards) for k, s in report.splits.items()} == \
        {k: (v["samples"], len(v["shards"])) for k, v in manifest["splits"].items()}
    for name, split in report.splits.items():
        assert 0.5 < split.bytes / manifest["splits"][name]["bytes"] < 2.0
