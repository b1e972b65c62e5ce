"""``geoprep evaluate RUN --ground-truth``: a run scored against an evaluation npz or a
KITTI annotated tree instead of the shards' depth, each sample's map found by name."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.io.depth_png import depth_to_uint16
from geoprep.kitti.discovery import find_drives
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards
from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)


def invoke(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(raw root, shards, run folder, split file of the shards' train split)."""
    root = tmp_path_factory.mktemp("gt")
    raw, work = synth_workdir(root, frames=5, size=(160, 64))
    (drive,) = find_drives(raw)
    split = root / "train_files.txt"
    split.write_text("".join(f"{drive.date}/{drive.name} {f:010d} {s}\n" for f in range(1, 4)
                             for s in "lr"))
    run_build_shards(raw, work, ShardOptions(splits=(str(split),), resize=(128, 64), workers=1,
                                             mode="stereo"), progress=False)
    run = root / "run"
    result = invoke("train", work / "shards", "--height", 64, "--width", 128, "--batch-size", 2,
                    "--max-steps", 1, "--out", run, "--quiet")
    assert result.exit_code == 0, result.output
    return raw, work / "shards", run, split


def _evaluate(run, shards, out, *extra):
    result = invoke("evaluate", run, shards, "--split", "train", "--crop", "none", "--quiet",
                    "--pictures", 0, "--out", out, *extra)
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text())["caps"]["80"]


def test_npz_and_annotated_tree_give_the_shards_numbers(trained, tmp_path):
    raw, shards, run, split = trained
    npz = tmp_path / "gt.npz"
    result = invoke("depth", raw, "-w", tmp_path / "w", "-q", "--export-eval", split, npz)
    assert result.exit_code == 0, result.output
    tree = tmp_path / "data_depth_annotated"
    with np.load(npz, allow_pickle=False) as data:
        for i, line in enumerate(data["samples"]):
            folder, frame, side = line.split()
            target = (tree / "train" / folder.split("/")[1] / "proj_depth" / "groundtruth"
                      / f"image_0{2 if side == 'l' else 3}")
            target.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(target / f"{frame}.png"), depth_to_uint16(data[f"depth_{i:05d}"]))
    baseline = _evaluate(run, shards, tmp_path / "a.json")
    by_npz = _evaluate(run, shards, tmp_path / "b.json", "--ground-truth", npz)
    by_tree = _evaluate(run, shards, tmp_path / "c.json", "--ground-truth", tree)
    assert baseline["images"] == by_npz["images"] == by_tree["images"] == 6
    # the shards and the PNG tree hold depth * 256 in uint16, the npz unquantised float32
    assert by_tree["metrics"] == pytest.approx(baseline["metrics"], rel=1e-9)
    assert by_npz["metrics"] == pytest.approx(baseline["metrics"], rel=1e-4)
    legacy = tmp_path / "legacy.npz"
    assert invoke("depth", raw, "-w", tmp_path / "w", "-q", "--legacy-eigen", "--export-eval",
                  split, legacy).exit_code == 0
    shifted = _evaluate(run, shards, tmp_path / "d.json", "--ground-truth", legacy)
    assert shifted["metrics"]["abs_rel"] != pytest.approx(baseline["metrics"]["abs_rel"], rel=1e-6)
    assert json.loads((tmp_path / "d.json").read_text())["ground_truth"] == str(legacy)


def test_a_sample_without_ground_truth_is_a_one_line_error(trained, tmp_path):
    raw, shards, run, split = trained
    short = tmp_path / "short.txt"
    short.write_text(split.read_text().splitlines()[0] + "\n")
    npz = tmp_path / "gt.npz"
    assert invoke("depth", raw, "-w", tmp_path / "w", "-q", "--export-eval", short, npz).exit_code == 0
    result = invoke("evaluate", run, shards, "--split", "train", "--quiet", "--ground-truth", npz,
                    "--out", tmp_path / "e.json")
    assert result.exit_code == 1
    assert "no ground truth for" in result.output and "0000000001 r" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "e.json").exists()
