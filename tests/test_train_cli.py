"""``geoprep train`` and ``geoprep evaluate`` on shards built from a synthetic drive."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.oracle import synth_workdir
from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)

runner = CliRunner()


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    raw, work = synth_workdir(tmp_path_factory.mktemp("train-cli"), frames=6, size=(160, 64))
    run_build_shards(raw, work, ShardOptions(resize=(128, 64), val_fraction=0.0, workers=1,
                                             samples_per_shard=4), progress=False)
    return work / "shards"


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def test_train_then_evaluate_writes_the_run_and_the_table(tmp_path, shards):
    run = tmp_path / "run"
    result = invoke("train", shards, "--height", 64, "--width", 128, "--batch-size", 2, "--max-steps", 3,
                    "--epochs", 2, "--out", run, "--quiet", "--min-region-pixels", 32)
    assert result.exit_code == 0, result.output
    assert "trained 3 steps" in result.output
    for name in ("config.json", "steps.jsonl", "checkpoints/last.pt", "loss_curve.png"):
        assert (run / name).is_file(), name
    result = invoke("train", shards, "--height", 64, "--width", 128, "--batch-size", 2, "--max-steps", 4,
                    "--epochs", 2, "--out", run, "--quiet", "--min-region-pixels", 32, "--resume")
    assert result.exit_code == 0, result.output
    assert "trained 4 steps" in result.output
    result = invoke("evaluate", run, shards, "--split", "train", "--cap", 80, "--cap", 50, "--quiet",
                    "--pictures", 2)
    assert result.exit_code == 0, result.output
    assert "Depth: cap 80m" in result.output and "Depth: cap 50m" in result.output
    assert "| flat" in result.output
    report = json.loads((run / "eval.json").read_text())
    assert report["caps"]["80"]["images"] == 8 and 0 < report["caps"]["80"]["metrics"]["abs_rel"]
    assert "flat" in report["caps"]["80"]["categories"]
    assert (run / "eval" / "train_001.png").is_file()


@pytest.mark.parametrize("flag, invariant", [("--sigl-scale-invariant", True),
                                            ("--sigl-metres", False)])
def test_sigl_units_flag_reaches_the_run_config(tmp_path, shards, flag, invariant):
    run = tmp_path / "run"
    result = invoke("train", shards, "--height", 64, "--width", 128, "--batch-size", 2,
                    "--max-steps", 1, "--out", run, "--quiet", flag)
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["sigl_scale_invariant"] is invariant


@pytest.mark.parametrize("region, weights", [("window", {"flat": 1.0, "vehicle": 0.5, "construction": 0.5}),
                                              ("category", {})])
def test_sigl_region_and_its_window_reach_the_run_config(tmp_path, shards, region, weights):
    run = tmp_path / "run"
    result = invoke("train", shards, "--height", 64, "--width", 128, "--batch-size", 2, "--max-steps", 1,
                    "--out", run, "--quiet", "--sigl-region", region, "--sigl-window", 6, "--sigl-stride", 3)
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert (config["sigl_region"], config["sigl_window"], config["sigl_stride"]) == (region, 6, 3)
    assert config["category_weights"] == weights
    steps = [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]
    assert "sigl" in steps[0]


def test_mono_training_on_the_same_shards(tmp_path, shards):
    result = invoke("train", shards, "--mode", "mono", "--no-sigl", "--height", 64, "--width", 128,
                    "--batch-size", 4, "--max-steps", 1, "--out", tmp_path / "mono", "--quiet")
    assert result.exit_code == 0, result.output


def test_bad_inputs_exit_1_with_a_clear_message(tmp_path, shards):
    result = invoke("train", shards, "--height", 64, "--width", 128, "--batch-size", 64, "--out",
                    tmp_path / "r", "--quiet")
    assert result.exit_code == 1 and "not one batch" in result.output
    bad = tmp_path / "bad.pt"
    torch.save([1, 2], bad)
    result = invoke("evaluate", bad, shards, "--split", "train", "--quiet")
    assert result.exit_code == 1 and "not a state dict" in result.output
    result = invoke("evaluate", bad, shards, "--split", "nope", "--quiet")
    assert result.exit_code == 1
    other = tmp_path / "other-shards"
    shutil.copytree(shards, other)
    for shard in (other / "train").glob("*.parquet"):  # as a future writer would stamp them
        table = pq.read_table(shard)
        meta = {**table.schema.metadata, b"geoprep.schema_version": b"99"}
        pq.write_table(table.replace_schema_metadata(meta), shard)
    result = invoke("train", other, "--height", 64, "--width", 128, "--batch-size", 2, "--out",
                    tmp_path / "t", "--quiet")
    assert result.exit_code == 1 and "version" in result.output, result.output


def test_a_run_made_before_flip_resumes_unflipped_and_refuses_a_flip_in_one_line(tmp_path, shards):
    from geoprep.train.checkpoint import load_checkpoint, save_checkpoint

    run = tmp_path / "run"
    base = ("train", shards, "--height", 64, "--width", 128, "--batch-size", 2, "--out", run, "--quiet")
    assert invoke(*base, "--max-steps", 1, "--no-flip").exit_code == 0
    assert json.loads((run / "config.json").read_text())["flip"] is False
    last = run / "checkpoints" / "last.pt"
    state = load_checkpoint(last)
    old = json.loads(state["config"])
    del old["flip"]  # as written before the flag existed
    save_checkpoint(last, {**state, "config": json.dumps(old)})
    refused = invoke(*base, "--max-steps", 2, "--resume")
    assert refused.exit_code == 1
    assert "cannot resume with a different flip (saved: flip=False)" in refused.output
    assert len(refused.output.strip().splitlines()) == 1
    resumed = invoke(*base, "--max-steps", 2, "--resume", "--no-flip")
    assert resumed.exit_code == 0, resumed.output
    assert load_checkpoint(last)["step"] == 2
