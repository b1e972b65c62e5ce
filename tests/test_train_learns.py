"""The trainer on rendered shards (``geoprep synth`` -> build-shards): the conventions hold
against the dense depth truth, and a short run learns depth (the demo once collapsed to
``min_disp`` and never left it)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geoprep.io.atomic import atomic_write_text
from geoprep.stages.gravity import run_gravity
from geoprep.stages.oracle import write_truth_masks
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.synth import run_synth
from geoprep.train.camera import depth_to_disparity
from geoprep.train.checkpoint import load_checkpoint
from geoprep.train.inference import predict_depth
from geoprep.train.model import DepthNet
from geoprep.train.photometric import appearance_error
from geoprep.train.shard_batches import ShardBatches, training_batch
from geoprep.train.trainer import TrainConfig, build_model, train
from geoprep.train.warp import from_other_view
from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)

FRAMES = 8
WIDTH, HEIGHT = 256, 64
FAR_M = 1000.0
"""Depth given to sky pixels (truth 0) when making the true disparity."""


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """Stereo shards of one rendered drive (both sides of every frame) at 256 x 64."""
    out = tmp_path_factory.mktemp("learns")
    raw, work = out / "raw", out / "work"
    drive = run_synth(raw, frames=FRAMES, size=(416, 128), seed=101, drive=1, progress=False).drive_dir
    write_truth_masks(raw, work, drive.name, FRAMES)
    run_gravity(raw, work, progress=False)
    split = out / "train_files.txt"
    atomic_write_text(split, "".join(f"{drive.parent.name}/{drive.name} {f:010d} {s}\n"
                                     for f in range(FRAMES) for s in "lr"))
    run_build_shards(raw, work, ShardOptions(splits=(str(split),), mode="stereo", resize=(WIDTH, HEIGHT),
                                             workers=1), progress=False, command="test")
    return work / "shards"


def _batches(shards: Path) -> list[tuple[dict, dict[str, torch.Tensor]]]:
    """(decoded record batch, trainer batch) pairs, in stored order."""
    source = ShardBatches(shards, "train", batch_size=4, shuffle=False)
    return [(raw, training_batch(raw)) for raw in source.dataset.batches(0)]


def _true_depth(shards: Path, raw: dict) -> torch.Tensor:
    """(B, 1, H, W) truth camera-z depth (m, 0 = sky) of each record's own camera, resized
    (nearest) to the training size."""
    truth = shards.parents[1] / "raw" / "truth"
    maps = [np.load(truth / drive / f"depth_0{2 if side == 'l' else 3}" / f"{int(frame):010d}.npy")
            for drive, frame, side in zip(raw["drive"], raw["frame"], raw["side"])]
    return F.interpolate(torch.from_numpy(np.stack(maps))[:, None], size=(HEIGHT, WIDTH), mode="nearest")


def _photometric(batch: dict[str, torch.Tensor], disparity: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
    """(B,) mean appearance error of the input view synthesised from the stereo image."""
    warped = from_other_view(batch["image_stereo"], disparity, side)
    return appearance_error(warped, batch["image"]).mean((1, 2, 3))


def test_true_disparity_explains_the_stereo_pair_on_both_sides(shards):
    sides = set()
    for raw, batch in _batches(shards):
        depth = _true_depth(shards, raw)
        depth = torch.where(depth > 0, depth, torch.full_like(depth, FAR_M))
        true = depth_to_disparity(depth, batch["K"], batch["baseline_m"])
        side = batch["stereo_side"]
        at_truth = _photometric(batch, true, side)
        collapsed = _photometric(batch, torch.full_like(true, 0.001), side)
        sign_flipped = _photometric(batch, true, -side)
        assert (at_truth < 0.4 * collapsed).all() and (at_truth < 0.4 * sign_flipped).all()
        sides.update(raw["side"])
    assert sides == {"l", "r"}


def test_the_untrained_network_predicts_about_init_disp():
    torch.manual_seed(0)
    net = DepthNet(init_disp=0.01)
    disparity = net(torch.rand(2, 3, 64, 128))[0]
    assert 0.005 < disparity.median().item() < 0.02
    with pytest.raises(ValueError, match="init_disp"):
        DepthNet(min_disp=0.01, init_disp=0.005)


def _abs_rel(depth: torch.Tensor, gt: torch.Tensor) -> float:
    """Mean |Z - Z*| / Z* over truth pixels in (0, 80) m, per image then averaged."""
    valid = (gt > 0) & (gt < 80)
    return float(np.mean([((d - g).abs() / g)[v].mean().item() for d, g, v in zip(depth, gt, valid)]))


def test_a_short_run_learns_depth_better_than_a_constant(shards, tmp_path):
    config = replace(TrainConfig(), sigl=False, epochs=10**6, max_steps=60, batch_size=4, height=HEIGHT,
                     width=WIDTH, lr=1e-3)
    result = train(config, ShardBatches(shards, "train", batch_size=4), tmp_path / "run", progress=False)
    model = build_model(config)
    model.load_state_dict(load_checkpoint(result.checkpoint)["model"])
    learned, constant = [], []
    for raw, batch in _batches(shards):
        gt = _true_depth(shards, raw)
        learned.append(_abs_rel(predict_depth(model, batch["image"], batch["K"], batch["baseline_m"]), gt))
        medians = torch.stack([g[(g > 0) & (g < 80)].median() for g in gt])
        constant.append(_abs_rel(medians[:, None, None, None].expand_as(gt), gt))
    assert np.mean(learned) < 0.8 * np.mean(constant)
