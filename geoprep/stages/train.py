"""Stage ``geoprep train``: the self-supervised depth trainer over the shards' train split,
with per-epoch validation on the val split (when the shards have one)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from geoprep.errors import GeoprepError
from geoprep.segment.categories import category_map
from geoprep.shards.source import filesystem, read_manifest_at, shards_category_map
from geoprep.train.distributed import placement
from geoprep.train.checkpoint import last_checkpoint, load_checkpoint
from geoprep.train.shard_batches import ShardBatches
from geoprep.train.trainer import TrainConfig, train

VAL_BATCHES = 2
"""Validation batches per epoch (metrics and the qualitative pictures)."""


@dataclass(frozen=True)
class TrainSummary:
    """run: the run folder; steps: global steps done; last_loss: mean total loss of the
    last epoch; seconds: wall time of this call; samples_per_s: training samples per
    second over this call; validated: whether a val split was found."""

    run: Path
    steps: int
    last_loss: float
    seconds: float
    samples_per_s: float
    validated: bool
    tensorboard: bool = False

    def lines(self) -> list[str]:
        return [f"trained {self.steps} steps, last epoch loss {self.last_loss:.4f}, "
                f"{self.samples_per_s:.1f} samples/s, {self.seconds:.1f} s",
                f"run: {self.run} (config.json, steps.jsonl, epochs.jsonl, checkpoints/, "
                f"loss_curve.png{', qualitative/' if self.validated else ''}"
                f"{', tensorboard/' if self.tensorboard else ''})"]


def masks_map(root: Path, default: str = "cityscapes19") -> str:
    """The shards' category map, ``default`` where the manifest records none or cannot be
    read (training then reports the manifest's own error)."""
    try:
        return shards_category_map(root) or default
    except GeoprepError:
        return default


def check_category_map(root: Path, config: TrainConfig) -> None:
    """Refuse a SIGL config whose category map is not the one the shards' masks were made with."""
    made_with = shards_category_map(root)
    if config.sigl and made_with is not None and made_with != config.category_map:
        raise GeoprepError(f"the masks were made with category map {made_with} (manifest.json), the "
                           f"run names {config.category_map}; name categories of {made_with}: "
                           f"{', '.join(category_map(made_with).categories)}", root / "manifest.json")


def validation_batches(root: Path, batch_size: int, split: str = "val",
                       size: tuple[int, int] | None = None, views: str | None = None
                       ) -> list[dict] | None:
    """The first :data:`VAL_BATCHES` batches of ``split`` in stored order (images at
    ``size`` (W, H), depth native), or None when the shards have no such split."""
    if split not in read_manifest_at(*filesystem(root))["splits"]:
        return None
    source = ShardBatches(root, split, batch_size, shuffle=False, drop_last=False, views=views,
                          size=size)
    out = []
    for batch in source.batches(0):
        out.append(batch)
        if len(out) == VAL_BATCHES:
            break
    return out


def run_train(shards: Path, config: TrainConfig, out: Path, resume: bool = False, workers: int = 0,
              progress: bool = True, logger: str = "jsonl") -> TrainSummary:
    """Train ``config`` on ``shards`` (a shards root) into run folder ``out``.

    Raises:
        GeoprepError: shards of another schema version or without the mode's images,
            masks of another category map than the config's, a train split without a full batch, or as :func:`geoprep.train.trainer.train`.
    """
    started = time.perf_counter()
    check_category_map(shards, config)
    placement(config.device)  # under torchrun: the process group first, so the data splits by rank
    size = (config.width, config.height)  # native shards are resized in the workers
    # only the views this mode trains on (refused where the shards lack them)
    source = ShardBatches(shards, "train", config.batch_size, seed=config.seed, num_workers=workers,
                          views=config.mode, size=size, device=config.device)
    val = validation_batches(shards, config.batch_size, size=size, views=config.mode)
    before = _steps_done(out) if resume else 0
    result = train(config, source, out, resume=resume, val_batches=val, progress=progress,
                   logger=logger)
    seconds = time.perf_counter() - started
    rate = (result.steps - before) * config.batch_size / seconds if seconds > 0 else 0.0
    return TrainSummary(run=out, steps=result.steps, last_loss=result.last_loss, seconds=seconds,
                        samples_per_s=rate, validated=val is not None, tensorboard=logger == "tensorboard")


def _steps_done(out: Path) -> int:
    return int(load_checkpoint(last_checkpoint(out))["step"])
