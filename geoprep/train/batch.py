"""The training batch: a dict of tensors, whatever produced it (shards reader, memory).

Keys (B samples at the model's input size H x W):
- ``image`` (B, 3, H, W) float RGB in [0, 1]: the view the network sees.
- ``K`` (B, 3, 3) float intrinsics for (H, W); ``baseline_m`` (B,) float stereo baseline (m).
- stereo: ``image_stereo`` (B, 3, H, W), the other camera of the rectified pair, and
  ``stereo_side`` (B,) float, +1 where that camera is to the right (side ``l`` records),
  -1 where it is to the left (side ``r``).
- mono: ``image_prev``, ``image_next`` (B, 3, H, W) and ``T_prev_cur``, ``T_next_cur``
  (B, 4, 4) float, mapping points of this camera into the neighbour's camera frame.
- SIGL: ``gravity_cam`` (B, 3) float and ``mask`` (B, H, W) uint8 category ids (255 void).
- evaluation, optional: ``depth`` (B, Hd, Wd) float ground-truth depth (m, 0 = none) at
  its native size (the shards' LiDAR maps are never resized) and ``depth_size`` (B, 2)
  int64 (width, height) of each sample's map: a batch mixing KITTI's recording days (five
  native sizes) is zero-padded to its largest, and ``depth[i, :h_i, :w_i]`` is sample i's
  map (:func:`geoprep.evaluate.native.native_ground_truth`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from geoprep.errors import GeoprepError

_SHAPES: dict[str, tuple[str, ...]] = {
    "image": ("B", 3, "H", "W"), "image_stereo": ("B", 3, "H", "W"), "image_prev": ("B", 3, "H", "W"),
    "image_next": ("B", 3, "H", "W"), "K": ("B", 3, 3), "baseline_m": ("B",), "stereo_side": ("B",),
    "T_prev_cur": ("B", 4, 4), "T_next_cur": ("B", 4, 4), "gravity_cam": ("B", 3), "mask": ("B", "H", "W"),
}
MODE_KEYS = {"stereo": ("image_stereo", "stereo_side"),
             "mono": ("image_prev", "image_next", "T_prev_cur", "T_next_cur")}
SIGL_KEYS = ("gravity_cam", "mask")


def required_keys(mode: str, sigl: bool) -> tuple[str, ...]:
    """The keys a batch must hold for ``mode`` (``stereo`` or ``mono``) and SIGL on/off."""
    if mode not in MODE_KEYS:
        raise GeoprepError(f"mode must be stereo or mono, got {mode!r}")
    return ("image", "K", "baseline_m") + MODE_KEYS[mode] + (SIGL_KEYS if sigl else ())


def check_batch(batch: Mapping[str, torch.Tensor], mode: str, sigl: bool) -> None:
    """Raise GeoprepError naming the first missing or mis-shaped key."""
    missing = [k for k in required_keys(mode, sigl) if k not in batch]
    if missing:
        raise GeoprepError(f"batch lacks {', '.join(missing)} (needed for {mode}"
                           f"{' with SIGL' if sigl else ''})")
    b, _, h, w = batch["image"].shape
    sizes = {"B": b, "H": h, "W": w}
    for key, spec in _SHAPES.items():
        if key in batch:
            want = tuple(sizes[d] if isinstance(d, str) else d for d in spec)
            if tuple(batch[key].shape) != want:
                raise GeoprepError(f"batch[{key!r}] has shape {tuple(batch[key].shape)}, expected {want}")
    if "mask" in batch and batch["mask"].dtype != torch.uint8:
        raise GeoprepError(f"batch['mask'] must be uint8 category ids, got {batch['mask'].dtype}")


def to_device(batch: Mapping[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """The batch's tensors on ``device`` (non-blocking where pinned)."""
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}
