"""SIGL in the authors' published form: std ratios of points in small windows
(``--sigl-region window``; the paper's literal per-region form is :mod:`geoprep.train.sigl`).

The published code (feixh/GeoSup, GeoNet ``normal2.py`` / ``geonet_model_sigl.py``) does
not take one variance per whole category region. Per image it:

1. back-projects the predicted depth (Eq. 1) and gathers the points of every K x K window
   (K = 8, stride 4, valid windows only: no padding);
2. centres each window on its own mean;
3. takes the standard deviation of the centred points' projections along R = 5 unit
   directions: gravity gamma, and 4 horizontal lines 45 degrees apart in N(gamma) (0, 45,
   90, 135 degrees: the paper's 8 samples up to sign, which give the same std);
4. divides each window's 5 stds by their sum (the "std ratio"): dimensionless, so the loss
   does not change when the scene is scaled;
5. L_HP(c) = mean, over the windows labelled c, of the gravity ratio; L_VP(c) = mean over
   them of the smallest horizontal ratio. A window's label is the mask at the window grid,
   nearest: the pixel at the window's centre, (stride * i + K // 2, stride * j + K // 2).

A window on one plane perpendicular to gamma has gravity std 0; on one vertical plane
whose normal is a sampled direction, that direction's std is 0. So, unlike the region
form, two parallel facades at different offsets in one category give 0 (each window sees
one facade); only windows straddling two surfaces are penalised.

Deviations from the published code, on purpose:
- the camera's real K (scaled to each output scale) back-projects; the published code
  uses a fixed focal length 250 * 0.5^s and the image centre as principal point;
- the horizontal directions are anchored to the camera (direction 0 is the camera x axis
  made horizontal, see :func:`geoprep.train.sigl.horizontal_basis`); the published code
  rotates fixed spatial-frame directions by R_cs;
- no 1/K^2 factor inside the std and no additive epsilons in metres (1e-8 under the root,
  1e-3 in the ratio's denominator), which made the published ratio depend on the scene's
  scale; a relative guard keeps gradients finite instead;
- the window label is the centre pixel (the published code resizes the mask to the
  window grid with TensorFlow's nearest resize, which drifts towards the window's start
  by up to 3 pixels at the far edge).

Weights (published): flat 1.0, construction 0.5, vehicle 0.5, every other category 1.0
(each map's defaults are in ``schemas/category_maps.json``); scale s weighs 0.5^s (see
:mod:`geoprep.train.objective`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from geoprep.train.checks import check_vectors
from geoprep.train.sigl import VOID, horizontal_basis

WINDOW = 8
"""Published window size K (pixels)."""
STRIDE = 4
"""Published window stride (pixels)."""
_COS_SIN_4 = torch.tensor([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0],
                           [-math.sqrt(0.5), math.sqrt(0.5)]])
"""(4, 2) exact (cos, sin) of 0, 45, 90, 135 degrees."""
_GUARD = 1e-24
"""Relative guard: a window's variance is floored at this times its mean squared
distance (keeps sqrt's gradient finite where a window is exactly flat)."""


def window_directions(gravity: torch.Tensor) -> torch.Tensor:
    """gamma, then the 4 horizontal directions at 0, 45, 90, 135 degrees from e1 towards e2.

    Shape:
        gravity: (B, 3), any non-zero norm -> (B, 5, 3) unit rows.
    """
    check_vectors(gravity, "gravity")
    basis = horizontal_basis(gravity)  # (B, 2, 3)
    horizontal = _COS_SIN_4.to(basis)[None] @ basis
    return torch.cat([F.normalize(gravity, dim=1)[:, None], horizontal], dim=1)


def window_grid(height: int, width: int, window: int = WINDOW, stride: int = STRIDE) -> tuple[int, int]:
    """Rows and columns of valid windows of an H x W map (0 if the map is smaller)."""
    return (max(0, (height - window) // stride + 1), max(0, (width - window) // stride + 1))


def std_ratios(points: torch.Tensor, gravity: torch.Tensor, window: int = WINDOW,
               stride: int = STRIDE) -> torch.Tensor:
    """Each window's stds along gamma and the 4 horizontal directions, divided by their sum.

    Args:
        points: back-projected points X (Eq. 1) as a map, camera frame, metres.
        gravity: gamma in the camera frame.

    Shape:
        points: (B, 3, H, W); gravity: (B, 3) -> (B, 5, h, w) with (h, w) =
        :func:`window_grid`; channel 0 gravity, 1-4 horizontal; each window's 5 sum to 1.
    """
    if points.ndim != 4 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be floating (B, 3, H, W), got {tuple(points.shape)} {points.dtype}")
    if window < 2 or stride < 1:
        raise ValueError(f"need window >= 2 and stride >= 1, got {window}, {stride}")
    batch, _, height, width = points.shape
    check_vectors(gravity, "gravity", batch)
    rows, cols = window_grid(height, width, window, stride)
    if rows == 0 or cols == 0:
        return points.new_zeros(batch, 5, rows, cols)
    directions = window_directions(gravity.to(points.dtype))
    proj = torch.einsum("brd,bdhw->brhw", directions, points)  # (B, 5, H, W)
    # every window's pixels: (B, 5 * K * K, L) -> (B, 5, K * K, L)
    patches = F.unfold(proj, window, stride=stride).reshape(batch, 5, window * window, rows * cols)
    centred = patches - patches.mean(2, keepdim=True)
    var = (centred * centred).mean(2)  # (B, 5, L)
    floor = _GUARD * (patches * patches).mean(2).sum(1, keepdim=True).detach()
    std = torch.sqrt(var + floor)
    ratio = std / std.sum(1, keepdim=True)
    return ratio.reshape(batch, 5, rows, cols)


def window_labels(mask: torch.Tensor, window: int = WINDOW, stride: int = STRIDE) -> torch.Tensor:
    """The mask at the window grid, nearest: each window's centre pixel.

    Shape:
        mask: (B, H, W) integer category ids -> (B, h, w) long.
    """
    rows, cols = window_grid(mask.shape[1], mask.shape[2], window, stride)
    centre = window // 2
    return mask[:, centre:centre + stride * rows:stride, centre:centre + stride * cols:stride].long()


def window_terms(points: torch.Tensor, mask: torch.Tensor, gravity: torch.Tensor,
                 horizontal: Sequence[int], vertical: Sequence[int], window: int = WINDOW,
                 stride: int = STRIDE) -> dict[int, torch.Tensor]:
    """Each category's window-form term over the batch (0, never NaN, where it has no window).

    A horizontal category's term is the mean gravity ratio of its windows; a vertical
    one's the mean of their smallest horizontal ratio. Windows are pooled over the batch
    (the published reduction), unweighted (weights apply in the objective).

    Shape:
        points: (B, 3, H, W); mask: (B, H, W) integer (``VOID`` = 255 none); gravity:
        (B, 3) -> {category id: () dimensionless}.
    """
    if mask.shape != (points.shape[0], *points.shape[2:]) or mask.is_floating_point():
        raise ValueError(f"mask must be integer (B, H, W) = {(points.shape[0], *points.shape[2:])}, "
                         f"got {tuple(mask.shape)} {mask.dtype}")
    cats = list(horizontal) + list(vertical)
    if len(set(cats)) != len(cats) or not all(0 <= c < VOID for c in cats):
        raise ValueError(f"categories must be distinct ids in 0..254, got {cats}")
    ratio = std_ratios(points, gravity, window, stride)  # (B, 5, h, w)
    labels = window_labels(mask, window, stride)  # (B, h, w)
    per_window = torch.stack([ratio[:, 0], ratio[:, 1:].amin(1)])  # (2, B, h, w): HP, VP
    ids = torch.tensor(cats, dtype=torch.long, device=labels.device)
    member = (labels[None] == ids[:, None, None, None]).to(ratio.dtype)  # (C, B, h, w)
    kind = torch.tensor([0] * len(horizontal) + [1] * len(vertical), device=labels.device)
    sums = (member * per_window[kind]).sum((1, 2, 3))
    counts = member.sum((1, 2, 3))
    means = sums / counts.clamp(min=1)
    return {c: means[i] for i, c in enumerate(cats)}
