"""Disparity regularisers: edge-aware smoothness and left-right consistency."""

from __future__ import annotations

import torch

from geoprep.train.checks import check_map
from geoprep.train.warp import from_other_view


def edge_aware_smoothness(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Mean |grad d*| e^{-|grad I|} over both axes, with d* = d / mean(d) per image
    (monodepth2's mean-normalised disparity, so the term cannot shrink by shrinking d).

    Shape:
        disparity: (B, 1, H, W) > 0; image: (B, C, H, W) in [0, 1] -> ().
    """
    check_map(disparity, "disparity", channels=1)
    check_map(image, "image")
    if image.shape[2:] != disparity.shape[2:]:
        raise ValueError(f"image {tuple(image.shape)} and disparity {tuple(disparity.shape)} differ in size")
    d = disparity / (disparity.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def left_right_consistency(disparity: torch.Tensor, disparity_other: torch.Tensor,
                           other_side: torch.Tensor) -> torch.Tensor:
    """The paper's Eq. 7 and its counterpart for the other view: mean |d - d^o warped to
    this view| + mean |d^o - d warped to the other view|.

    Shape:
        disparity, disparity_other: (B, 1, H, W); other_side: (B,) +1 where the other
        camera is to the right, -1 where to the left (see :func:`from_other_view`) -> ().
    """
    other_seen_here = from_other_view(disparity_other, disparity, other_side)
    here_seen_other = from_other_view(disparity, disparity_other, -other_side)
    return ((disparity - other_seen_here).abs().mean()
            + (disparity_other - here_seen_other).abs().mean())
