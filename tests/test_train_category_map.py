"""The category map travels: masks made with ADE20K's map are trained and evaluated under
its names (the manifest records the map), and a category the map lacks is refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.shards.source import shards_category_map
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.train import run_train
from geoprep.train.trainer import TrainConfig
from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)

runner = CliRunner()
SIZE = ["--height", "64", "--width", "128", "--batch-size", "2", "--max-steps", "1", "--quiet"]


def build(root: Path, made_with: str | None) -> Path:
    raw, work = synth_workdir(root, frames=4, size=(160, 64))
    options = work / "masks" / "oracle.json"
    if made_with is None:
        options.unlink()
    else:
        record = json.loads(options.read_text())
        options.write_text(json.dumps({**record, "category_map": made_with}))
    run_build_shards(raw, work, ShardOptions(resize=(128, 64), val_fraction=0.0, workers=1), progress=False)
    return work / "shards"


@pytest.fixture(scope="module")
def ade_shards(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("ade"), "ade20k")


def test_oracle_masks_record_their_map_in_the_manifest(tmp_path):
    assert shards_category_map(build(tmp_path / "a", "cityscapes19")) == "cityscapes19"
    assert shards_category_map(build(tmp_path / "b", None)) is None


def test_ade20k_masks_train_and_evaluate_under_ade20k_names(tmp_path, ade_shards):
    run = tmp_path / "run"
    result = runner.invoke(app, ["train", str(ade_shards), *SIZE, "--out", str(run), "--sigl-region", "window"])
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["category_map"] == "ade20k"  # and the window form's published VISMA weights:
    assert config["horizontal"] == ["floor", "ceiling", "table", "desk"]
    assert config["vertical"] == ["wall", "window", "door", "building", "cabinet", "chair"]
    assert config["category_weights"] == {"cabinet": 0.5, "chair": 0.5, "table": 0.1, "desk": 0.1}
    step = json.loads((run / "steps.jsonl").read_text().splitlines()[0])
    assert {"sigl/floor", "sigl/wall", "sigl/chair"} <= set(step) and "sigl/flat" not in step
    result = runner.invoke(app, ["evaluate", str(run), str(ade_shards), "--split", "train", "--quiet",
                                 "--pictures", "0"])
    assert result.exit_code == 0, result.output
    report = json.loads((run / "eval.json").read_text())
    assert report["category_map"] == "ade20k"
    categories = set(report["caps"]["80"]["categories"])
    assert categories and categories <= {"floor", "ceiling", "wall", "window", "door", "building", "chair"}


def test_a_category_the_masks_map_lacks_is_refused(tmp_path, ade_shards):
    result = runner.invoke(app, ["train", str(ade_shards), *SIZE, "--out", str(tmp_path / "r"),
                                 "--categories", "flat,wall", "--horizontal", "flat"])
    assert result.exit_code == 1
    assert "ade20k" in result.output and "flat" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "r" / "checkpoints").exists()
    with pytest.raises(GeoprepError, match="made with category map ade20k"):
        run_train(ade_shards, TrainConfig(height=64, width=128, batch_size=2, max_steps=1), tmp_path / "s",
                  progress=False)
    result = runner.invoke(app, ["train", str(ade_shards), *SIZE, "--out", str(tmp_path / "t"),
                                 "--categories", "floor,wall", "--horizontal", "floor"])
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "t" / "config.json").read_text())
    assert (config["horizontal"], config["vertical"]) == (["floor"], ["wall"])
