"""Horizontal-flip augmentation: a flipped sample is the mirrored scene, so every loss term
(stereo and mono view synthesis, left-right consistency, smoothness, SIGL in both forms)
of the mirrored disparities on the flipped batch equals the original's; flips are a pure
function of (seed, step); configs written before the flag keep training unflipped."""

from __future__ import annotations

import json

import pytest
import torch

from geoprep.train.augment import flip_batch, flip_draw
from geoprep.train.objective import LossWeights, objective
from geoprep.train.sigl import SiglSpec
from geoprep.train.trainer import TrainConfig
from tests.train_batches import CONSTRUCTION, FLAT, one_thread, samples  # noqa: F401

H, W = 64, 128


def _disparities(batch_size: int, outputs: int, seed: int = 3) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [0.01 + 0.05 * torch.rand(batch_size, outputs, H // 2**s, W // 2**s, generator=g) for s in range(4)]


def _mirrored(disparities: list[torch.Tensor], flip: torch.Tensor) -> list[torch.Tensor]:
    return [torch.where(flip.view(-1, 1, 1, 1), d.flip(-1), d) for d in disparities]


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_view_synthesis_terms_are_the_same_on_the_mirrored_scene(mode):
    batch = {k: v for k, v in samples(4, H, W, seed=1).items() if k != "depth"}
    flip = torch.tensor([True, False, True, True])
    disparities = _disparities(4, 2 if mode == "stereo" else 1)
    before = objective(disparities, batch, LossWeights(photometric_at_scale=True), None)
    after = objective(_mirrored(disparities, flip), flip_batch(batch, flip), LossWeights(photometric_at_scale=True),
                      None)
    assert before.keys() == after.keys()
    for key in before:  # the auto-mask's share may flip a near-tie pixel or two in float32
        slack = 1e-4 if key == "automask" else 1e-8
        assert float(after[key]) == pytest.approx(float(before[key]), rel=1e-5, abs=slack), key


@pytest.mark.parametrize("region,tolerance", [("category", 1e-5), ("window", 1e-2)])
def test_sigl_is_the_same_on_the_mirrored_scene(region, tolerance):
    """At the input scale (coarser ones take the mask nearest, which picks other pixels of
    a mirrored mask). The window form labels an even window by a pixel right of its centre,
    which the mirror moves by one: equal within 1%, exact in the category form."""
    batch = {k: v for k, v in samples(4, H, W, seed=1).items() if k != "depth"}
    flip = torch.tensor([True, False, True, True])
    spec = SiglSpec(horizontal=(FLAT,), vertical=(CONSTRUCTION,), weights={}, min_pixels=16, region=region)
    disparities = _disparities(4, 2)[:1]
    before = objective(disparities, batch, LossWeights(), spec)
    after = objective(_mirrored(disparities, flip), flip_batch(batch, flip), LossWeights(), spec)
    for key in ("sigl", f"sigl/{FLAT}", f"sigl/{CONSTRUCTION}"):
        assert float(before[key]) > 0
        assert float(after[key]) == pytest.approx(float(before[key]), rel=tolerance), key


def test_flipping_twice_restores_the_batch():
    batch = samples(3, H, W, seed=2)
    flip = torch.tensor([True, False, True])
    once, twice = flip_batch(batch, flip), flip_batch(flip_batch(batch, flip), flip)
    assert not torch.equal(once["image"], batch["image"])
    assert torch.equal(once["image"][1], batch["image"][1])  # unflipped rows untouched
    assert once["stereo_side"].tolist() == [-1.0, 1.0, -1.0]
    for key in batch:
        assert torch.allclose(twice[key], batch[key]), key


def test_flips_are_a_pure_function_of_seed_and_step():
    assert torch.equal(flip_draw(0, 7, 64), flip_draw(0, 7, 64))
    assert not torch.equal(flip_draw(0, 7, 64), flip_draw(0, 8, 64))
    assert not torch.equal(flip_draw(0, 7, 64), flip_draw(1, 7, 64))
    assert 0.3 < flip_draw(0, 7, 256).float().mean() < 0.7


def test_a_config_written_before_the_flag_keeps_training_unflipped():
    saved = json.loads(TrainConfig().to_json())
    assert saved.pop("flip") is True  # today's default
    assert TrainConfig.from_json(json.dumps(saved)).flip is False
