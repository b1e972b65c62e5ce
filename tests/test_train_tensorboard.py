"""``geoprep train --logger tensorboard``: event files read back with TensorBoard's own
reader; SIGL terms named by category in the events and the JSONL logs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.evaluate.metrics import METRICS
from geoprep.kitti.discovery import find_drives
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.train.runlog import read_jsonl
from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
plugin_data_pb2 = pytest.importorskip("tensorboard.plugins.hparams.plugin_data_pb2")


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """Frames 1-4 train, 5-6 val (both sides), of one synthetic drive."""
    root = tmp_path_factory.mktemp("tb")
    raw, work = synth_workdir(root, frames=8, size=(160, 64))
    (drive,) = find_drives(raw)
    splits = []
    for name, frames in (("train", range(1, 5)), ("val", range(5, 7))):
        splits.append(root / f"{name}_files.txt")
        splits[-1].write_text("".join(f"{drive.date}/{drive.name} {f:010d} {s}\n"
                                      for f in frames for s in "lr"))
    run_build_shards(raw, work, ShardOptions(splits=tuple(map(str, splits)), resize=(128, 64),
                                             workers=1, samples_per_shard=4), progress=False)
    return work / "shards"


def _train(shards, run, *extra):
    result = CliRunner().invoke(app, [str(a) for a in (
        "train", shards, "--height", 64, "--width", 128, "--batch-size", 2, "--out", run, "--quiet",
        "--min-region-pixels", 32, "--categories", "flat,vehicle", "--logger", "tensorboard", *extra)])
    assert result.exit_code == 0, result.output
    return result.output


def _events(run):
    acc = event_accumulator.EventAccumulator(str(run / "tensorboard"), size_guidance={
        event_accumulator.IMAGES: 0, event_accumulator.SCALARS: 0, event_accumulator.TENSORS: 0})
    acc.Reload()
    return acc


def test_event_file_holds_every_term_metrics_panels_and_config(shards, tmp_path):
    run = tmp_path / "run"
    output = _train(shards, run, "--epochs", "2", "--lr", "3e-4")
    assert "tensorboard/" in output
    acc = _events(run)
    tags = acc.Tags()
    steps = read_jsonl(run / "steps.jsonl")
    assert {"sigl/flat", "sigl/vehicle"} <= steps[0].keys()
    assert not any(k.split("/")[-1].isdigit() for k in steps[0])  # no sigl/0 left
    expected = {"loss/total", "loss/photometric", "loss/smoothness", "loss/lr_consistency",
                "loss/sigl", "sigl/flat", "sigl/vehicle", "train/lr", "train/samples_per_s",
                "epoch/total", "epoch/sigl/flat", *(f"val/{m}" for m in METRICS)}
    assert expected <= set(tags["scalars"]), sorted(tags["scalars"])
    total = acc.Scalars("loss/total")
    assert [e.step for e in total] == [r["step"] for r in steps]
    assert [e.value for e in total] == pytest.approx([r["total"] for r in steps], rel=1e-6)
    flat = acc.Scalars("sigl/flat")
    assert [e.value for e in flat] == pytest.approx([r["sigl/flat"] for r in steps], rel=1e-6)
    assert acc.Scalars("train/lr")[0].value == pytest.approx(3e-4)
    epochs = read_jsonl(run / "epochs.jsonl")
    assert [e.value for e in acc.Scalars("val/abs_rel")] == pytest.approx(
        [r["val/abs_rel"] for r in epochs], rel=1e-6)
    images = acc.Images("qualitative")
    assert len(images) == 2 and images[0].width == 128 * 4 and images[0].height > 64
    start = acc.SummaryMetadata("_hparams_/session_start_info").plugin_data.content
    hparams = plugin_data_pb2.HParamsPluginData.FromString(start).session_start_info.hparams
    config = json.loads((run / "config.json").read_text())
    assert hparams["mode"].string_value == config["mode"] == "stereo"
    assert hparams["lr"].number_value == pytest.approx(3e-4)
    assert hparams["vertical"].string_value == "vehicle"


def test_a_resumed_run_logs_each_step_once(shards, tmp_path):
    """A run stopped after step 6 whose last checkpoint is step 4 (epoch 1's end): the
    resumed run purges the events of steps 5-6 and logs them again, once."""
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "6", "--epochs", "2")
    shutil.copy(run / "checkpoints" / "epoch_001.pt", run / "checkpoints" / "last.pt")
    _train(shards, run, "--epochs", "2", "--resume")
    steps = [e.step for e in _events(run).Scalars("loss/total")]
    assert steps == list(range(1, 9))
    assert [r["step"] for r in read_jsonl(run / "steps.jsonl")] == steps
