"""The training loop on synthetic scenes: loss goes down, artefacts are written, resume is
exact, bad inputs fail clearly."""

from __future__ import annotations

import datetime
import json

import cv2
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.train.checkpoint import load_checkpoint
from geoprep.train.sources import MemoryBatches
from geoprep.train.trainer import TrainConfig, train
from tests.train_batches import one_thread, samples  # noqa: F401  (one_thread: autouse fixture)

H, W = 64, 128


@pytest.fixture(scope="module")
def data() -> dict[str, torch.Tensor]:
    return samples(8, H, W, seed=1)


def config(**kw) -> TrainConfig:
    base = dict(height=H, width=W, batch_size=2, lr=1e-3, min_region_pixels=64, checkpoint_every=1000)
    return TrainConfig(**{**base, **kw})


def test_short_stereo_sigl_run_lowers_the_loss_and_writes_every_artefact(tmp_path, data):
    out = tmp_path / "run"
    val = [dict(data)]
    result = train(config(epochs=3), MemoryBatches(data, 2, seed=0), out, val_batches=val, progress=False)
    assert result.steps == 12
    epochs = [json.loads(line) for line in (out / "epochs.jsonl").read_text().splitlines()]
    steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in epochs] == [0, 1, 2] and [s["step"] for s in steps] == list(range(1, 13))
    # the data term falls (from the untrained init_disp guess, 31 m here: 12 steps take ~9 %)
    assert epochs[-1]["photometric"] < 0.95 * epochs[0]["photometric"]
    assert {"photometric", "lr_consistency", "smoothness", "sigl", "sigl/flat", "sigl/construction", "samples_per_s"} <= set(steps[0])
    assert 0 < epochs[-1]["val/abs_rel"] and "val/a1" in epochs[-1]
    assert TrainConfig.from_json((out / "config.json").read_text()) == config(epochs=3)
    # the newest keep_checkpoints (2) epoch checkpoints stay, and last.pt
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "epoch_002.pt", "epoch_003.pt", "last.pt"]
    for name, step in (("last.pt", 12), ("epoch_002.pt", 8), ("epoch_003.pt", 12)):
        assert load_checkpoint(out / "checkpoints" / name)["step"] == step
    curve = cv2.imread(str(out / "loss_curve.png"))
    assert curve is not None and curve.shape[2] == 3
    panel = cv2.imread(str(out / "qualitative" / "epoch_003.png"))
    assert panel.shape == (4 * H, 4 * W, 3)


def test_resume_gives_the_weights_of_an_uninterrupted_run(tmp_path, data):
    source = MemoryBatches(data, 2, seed=3)
    # constant lr: the step and cosine schedules are planned over the call's total steps, so
    # stopping at --max-steps 5 and resuming to all epochs would re-plan them
    whole = train(config(mode="mono", epochs=2, sigl=True, lr_schedule="constant"), source, tmp_path / "whole",
                  progress=False)
    part = train(config(mode="mono", epochs=2, max_steps=5, lr_schedule="constant"), source, tmp_path / "part",
                 progress=False)
    assert part.steps == 5 and load_checkpoint(part.checkpoint)["batch"] == 1
    resumed = train(config(mode="mono", epochs=2, lr_schedule="constant"), source, tmp_path / "part", resume=True,
                    progress=False)
    assert resumed.steps == whole.steps == 8
    a, b = load_checkpoint(whole.checkpoint), load_checkpoint(resumed.checkpoint)
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert torch.equal(a["optimizer"]["state"][0]["exp_avg"], b["optimizer"]["state"][0]["exp_avg"])
    losses = lambda run: [json.loads(x)["total"] for x in (tmp_path / run / "steps.jsonl").read_text().splitlines()]
    assert losses("whole") == losses("part")


def test_bad_checkpoints_are_clear_errors(tmp_path):
    not_dict = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], not_dict)
    with pytest.raises(GeoprepError, match="not a state dict"):
        load_checkpoint(not_dict)
    with_object = tmp_path / "object.pt"
    torch.save({"model": {}, "when": datetime.timedelta(days=1)}, with_object)  # not weights-only
    with pytest.raises(GeoprepError, match="not a loadable state-dict checkpoint"):
        load_checkpoint(with_object)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(GeoprepError, match="not a loadable state-dict checkpoint"):
        load_checkpoint(garbage)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, other)
    with pytest.raises(GeoprepError, match="not a geoprep training checkpoint"):
        load_checkpoint(other)
    with pytest.raises(GeoprepError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_bad_runs_and_batches_are_clear_errors(tmp_path, data):
    source = MemoryBatches(data, 4)
    with pytest.raises(GeoprepError, match="not found"):
        train(config(), source, tmp_path / "new", resume=True, progress=False)
    train(config(max_steps=1, sigl=False), source, tmp_path / "run", progress=False)
    with pytest.raises(GeoprepError, match="already here"):
        train(config(max_steps=1, sigl=False), source, tmp_path / "run", progress=False)
    with pytest.raises(GeoprepError, match="different lr"):
        train(config(lr=0.5, sigl=False), source, tmp_path / "run", resume=True, progress=False)
    with pytest.raises(GeoprepError, match="no batches"):
        train(config(), MemoryBatches(data, 9), tmp_path / "empty", progress=False)
    no_mask = {k: v for k, v in data.items() if k != "mask"}
    with pytest.raises(GeoprepError, match="lacks mask"):
        train(config(), MemoryBatches(no_mask, 4), tmp_path / "nomask", progress=False)
    with pytest.raises(GeoprepError, match="has no category buildings"):
        train(config(vertical=("buildings",)), source, tmp_path / "cats", progress=False)
    with pytest.raises(GeoprepError, match="config says"):
        train(config(height=96), source, tmp_path / "size", progress=False)
