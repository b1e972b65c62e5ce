"""Trainer options added for learning within a CPU budget: the cosine learning-rate
schedule and view synthesis at each output's own scale (Godard et al. 2017)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from geoprep.errors import GeoprepError
from geoprep.train.camera import depth_to_disparity
from geoprep.train.checkpoint import load_checkpoint
from geoprep.train.objective import LossWeights, objective
from geoprep.train.sources import MemoryBatches
from geoprep.train.trainer import TrainConfig, learning_rate, train
from tests.train_batches import one_thread, samples  # noqa: F401  (one_thread: autouse fixture)

H, W = 64, 128


def test_step_schedule_is_the_default_and_drops_tenfold_for_the_last_quarter(tmp_path):
    config = TrainConfig(lr=1e-3, height=H, width=W, batch_size=2, max_steps=4, epochs=3,
                         checkpoint_every=1000, sigl=False)
    assert config.lr_schedule == "step"
    assert [learning_rate(config, s, 8) for s in range(8)] == pytest.approx([1e-3] * 6 + [1e-4] * 2)
    result = train(config, MemoryBatches(samples(4, H, W), 2), tmp_path / "run", progress=False)
    group = load_checkpoint(result.checkpoint)["optimizer"]["param_groups"][0]
    assert result.steps == 4 and group["lr"] == pytest.approx(1e-4)  # step 3 of 4 is in the last quarter


def test_cosine_schedule_runs_from_lr_to_zero_and_the_trainer_applies_it(tmp_path):
    config = TrainConfig(lr=2e-3, lr_schedule="cosine", height=H, width=W, batch_size=2, max_steps=5,
                         epochs=3, checkpoint_every=1000, sigl=False)
    assert learning_rate(config, 0, 10) == pytest.approx(2e-3)
    assert learning_rate(config, 5, 10) == pytest.approx(1e-3)
    assert learning_rate(config, 10, 10) == pytest.approx(0.0, abs=1e-15)
    assert learning_rate(replace(config, lr_schedule="constant"), 9, 10) == 2e-3
    with pytest.raises(GeoprepError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    result = train(config, MemoryBatches(samples(4, H, W), 2), tmp_path / "run", progress=False)
    group = load_checkpoint(result.checkpoint)["optimizer"]["param_groups"][0]
    assert result.steps == 5 and group["lr"] == pytest.approx(learning_rate(config, 4, 5))
    assert group["lr"] == pytest.approx(2e-3 * 0.5 * (1 + math.cos(math.pi * 4 / 5)))


@pytest.mark.parametrize("at_scale", [False, True])
def test_view_synthesis_at_each_scale_is_lowest_at_the_true_depth(at_scale):
    batch = samples(2, H, W, seed=4)
    true = depth_to_disparity(batch["depth"][:, None], batch["K"], batch["baseline_m"])

    def photometric(factor: float) -> float:
        disparities = [F.interpolate(true / factor, scale_factor=0.5**s, mode="area") for s in range(4)]
        terms = objective(disparities, batch, LossWeights(photometric_at_scale=at_scale), None)
        return terms["photometric"].item()

    right = photometric(1.0)
    assert right < 0.8 * photometric(1.4) and right < 0.8 * photometric(0.7)
