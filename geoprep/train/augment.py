"""Training-time augmentation: horizontal flips (monodepth2, Godard et al. 2017).

A flipped sample is the same scene seen in a mirror x -> -x of the camera frame: every
image of the sample is flipped left-right, and every geometric key follows the mirror
M = diag(-1, 1, 1), so the loss terms (view synthesis, left-right consistency, SIGL) mean
what they mean on an unflipped sample:

- ``stereo_side`` is negated: the right camera, mirrored, is to the left;
- ``K``: c_x -> W - 1 - c_x (pixel u -> W - 1 - u, pixel centres at integer u), skew negated;
- ``gravity_cam``: its x component negated;
- ``T_prev_cur`` / ``T_next_cur``: conjugated, M T M;
- ``mask`` flipped like the images. ``depth`` (validation truth) is never augmented.

The flips are drawn from a generator seeded by the run's seed and the global step, so a
resumed run draws the same flips as the uninterrupted one.
"""

from __future__ import annotations

import torch

FLIP_PROBABILITY = 0.5
_IMAGES = ("image", "image_stereo", "image_prev", "image_next", "mask")
_POSES = ("T_prev_cur", "T_next_cur")


def flip_draw(seed: int, step: int, count: int) -> torch.Tensor:
    """Which of ``count`` samples step ``step`` flips: (count,) bool, a pure function of
    (seed, step)."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.rand(count, generator=generator) < FLIP_PROBABILITY


def flip_batch(batch: dict[str, torch.Tensor], flip: torch.Tensor) -> dict[str, torch.Tensor]:
    """The batch with samples ``flip`` mirrored left-right (see the module docstring).

    Shape:
        batch: trainer keys (:mod:`geoprep.train.batch`), B samples of width W;
        flip: (B,) bool -> the same keys and shapes.
    """
    if not bool(flip.any()):
        return batch
    out = dict(batch)
    flip = flip.to(batch["image"].device)
    for key in _IMAGES:
        if key in batch:
            value = batch[key]
            shape = (-1,) + (1,) * (value.dim() - 1)
            out[key] = torch.where(flip.view(shape), value.flip(-1), value)
    sign = torch.where(flip, -1.0, 1.0).to(batch["image"].dtype)
    if "stereo_side" in batch:
        out["stereo_side"] = batch["stereo_side"] * sign
    if "gravity_cam" in batch:
        gravity = batch["gravity_cam"].clone()
        gravity[:, 0] = gravity[:, 0] * sign.to(gravity.dtype)
        out["gravity_cam"] = gravity
    if "K" in batch:
        K, width = batch["K"].clone(), batch["image"].shape[-1]
        K[:, 0, 2] = torch.where(flip, width - 1 - K[:, 0, 2], K[:, 0, 2])
        K[:, 0, 1] = K[:, 0, 1] * sign.to(K.dtype)
        out["K"] = K
    for key in _POSES:
        if key in batch:
            mirror = torch.ones(4, dtype=batch[key].dtype, device=batch[key].device)
            mirror[0] = -1.0
            conjugated = mirror[:, None] * batch[key] * mirror[None, :]
            out[key] = torch.where(flip.view(-1, 1, 1), conjugated, batch[key])
    return out
