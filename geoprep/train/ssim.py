"""SSIM on 3x3 windows, as monodepth2 computes it (reflection padding, box filter)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geoprep.train.checks import check_map, check_same_shape

C1 = 0.01**2
C2 = 0.03**2
"""SSIM's stabilising constants for intensities in [0, 1]."""


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM index over 3x3 windows (1 = identical).

    Shape:
        x, y: (B, C, H, W), intensities in [0, 1] -> (B, C, H, W) in [-1, 1].
    """
    check_map(x, "x")
    check_same_shape(x, y, "x and y")
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    den = (mu_x * mu_x + mu_y * mu_y + C1) * (sigma_x + sigma_y + C2)
    return num / den
