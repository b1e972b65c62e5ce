"""Training batches from geoprep shards: a :class:`~geoprep.shards.dataset.ShardDataset`
adapted to the trainer's batch keys (:mod:`geoprep.train.batch`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from geoprep.errors import GeoprepError
from geoprep.shards.dataset import ShardDataset

IMAGE_KEYS = ("image", "image_stereo", "image_prev", "image_next")
SIDE_SIGN = {"l": 1.0, "r": -1.0}
"""Where the stereo image's camera is, seen from the sample's: image_02 (l) has image_03 to
its right (+1); image_03 (r) has image_02 to its left (-1)."""
PASSED = ("K", "gravity_cam", "T_prev_cur", "T_next_cur", "mask", "depth", "depth_size",
          "baseline_m")


def training_batch(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
    """A decoded shard batch -> trainer keys: uint8 images to float [0, 1], ``side`` to
    ``stereo_side``; ``depth`` (B, Hd, Wd) native-size ground truth (padded to the
    batch's largest, ``depth_size`` (B, 2) each sample's (width, height)) passes through."""
    out = {k: batch[k].float() / 255.0 for k in IMAGE_KEYS if k in batch}
    out.update({k: batch[k] for k in PASSED if k in batch})
    out["stereo_side"] = torch.tensor([SIDE_SIGN[s] for s in batch["side"]], dtype=torch.float32,
                                      device=out["image"].device)
    return out


class ShardBatches:
    """A :class:`~geoprep.train.sources.BatchSource` over one split of a shards root.

    Args:
        root: ``<workdir>/shards`` (or any location :class:`ShardDataset` takes).
        split: manifest split, e.g. ``train``.
        batch_size, seed, num_workers, shuffle: as :class:`ShardDataset` (drop_last on, so
            every step has ``batch_size`` samples).
        views: ``stereo`` or ``mono``: decode only the images that training mode uses
            (None: all the shards hold).
        size: (width, height) the model takes: records stored at another size (native
            shards) are resized to it in the DataLoader workers; shards built with
            ``--resize`` at that size are the fast path (nothing to resize).
        device: where the batches go. For CUDA the loader pins its (uint8) batches and
            they are copied non-blocking, then converted to float on the device (a quarter
            of the bytes of float images cross the bus).

    Raises:
        GeoprepError: as :class:`ShardDataset` (no manifest, wrong schema version, unknown
            split), or a split with no full batch.
    """

    def __init__(self, root: str | Path, split: str, batch_size: int, seed: int = 0, num_workers: int = 0,
                 shuffle: bool = True, drop_last: bool = True, views: str | None = None,
                 size: tuple[int, int] | None = None, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.dataset = ShardDataset(root, split, batch_size=batch_size, num_workers=num_workers,
                                    shuffle=shuffle, seed=seed, depth="dense", views=views,
                                    resize_to=size, drop_last=drop_last)
        if len(self.dataset) == 0:
            raise GeoprepError(f"split {split!r} has {sum(self.dataset.counts)} samples: not one batch of "
                               f"{batch_size}", root)

    @property
    def mode(self) -> str:
        """The shards' mode: stereo, mono or both."""
        return self.dataset.mode

    def __len__(self) -> int:
        return len(self.dataset)

    def batches(self, epoch: int, start: int = 0) -> Iterator[dict[str, torch.Tensor]]:
        if self.device.type == "cpu":
            for batch in self.dataset.batches(epoch, start):
                yield training_batch(batch)
            return
        for batch in self.dataset.batches(epoch, start, pin_memory=True):
            yield training_batch({k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v
                                  for k, v in batch.items()})
