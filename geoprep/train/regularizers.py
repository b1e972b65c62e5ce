"""Disparity regularisers: edge-aware smoothness and left-right consistency."""

from __future__ import annotations

import torch

from geoprep.train.checks import check_map
from geoprep.train.warp import left_to_right, right_to_left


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


def left_right_consistency(disparity_left: torch.Tensor, disparity_right: torch.Tensor) -> torch.Tensor:
    """The paper's Eq. 7 and its right counterpart: mean |d^L - d^R warped to the left| +
    mean |d^R - d^L warped to the right|.

    Shape:
        disparity_left, disparity_right: (B, 1, H, W) -> ().
    """
    right_seen_left = right_to_left(disparity_right, disparity_left)
    left_seen_right = left_to_right(disparity_left, disparity_right)
    return ((disparity_left - right_seen_left).abs().mean()
            + (disparity_right - left_seen_right).abs().mean())
