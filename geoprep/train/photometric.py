"""The appearance (photometric) error of Godard et al.: alpha (1 - SSIM) / 2 + (1 - alpha) L1."""

from __future__ import annotations

import torch

from geoprep.train.checks import check_map, check_same_shape
from geoprep.train.ssim import ssim

ALPHA = 0.85
"""SSIM's share of the appearance error (Godard et al., monodepth2)."""


def appearance_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA) -> torch.Tensor:
    """Per-pixel appearance error, averaged over colour channels.

    alpha * clamp((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |pred - target|.

    Shape:
        pred, target: (B, C, H, W) in [0, 1] -> (B, 1, H, W), >= 0.
    """
    check_map(pred, "pred")
    check_same_shape(pred, target, "pred and target")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    l1 = (pred - target).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1


def min_reprojection_error(target: torch.Tensor, warped: list[torch.Tensor],
                           sources: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """monodepth2's per-pixel minimum reprojection with auto-masking of static pixels.

    The error at a pixel is the smallest appearance error over the source frames warped to
    the target; pixels where some *unwarped* source already matches better (a static
    camera, or objects moving with it) take that identity error instead, which carries no
    gradient to the depth.

    Shape:
        target: (B, C, H, W); warped, sources: S tensors (B, C, H, W) each -> (per-pixel
        error (B, 1, H, W), auto-mask (B, 1, H, W) bool, True where warping wins).
    """
    if not warped or len(warped) != len(sources):
        raise ValueError(f"need as many warped as source frames (>= 1), got {len(warped)} and {len(sources)}")
    reprojection = torch.cat([appearance_error(w, target) for w in warped], 1).min(1, keepdim=True).values
    identity = torch.cat([appearance_error(s, target) for s in sources], 1).min(1, keepdim=True).values
    mask = reprojection < identity
    return torch.where(mask, reprojection, identity), mask
