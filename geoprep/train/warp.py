"""View synthesis by sampling: horizontal disparity warps for stereo pairs, and
reprojection through depth, K and a relative pose for temporal frames.

All sampling is bilinear ``grid_sample`` with ``align_corners=False`` (pixel centres at
(2u + 1) / W - 1) and border padding. Disparity follows :mod:`geoprep.train.camera`: a
fraction of width, so a shift of d * W pixels is 2 d in normalised coordinates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geoprep.train.camera import backproject, project
from geoprep.train.checks import check_map


def _base_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(1, H, W, 2) normalised (x, y) of every pixel centre."""
    ys = (2 * torch.arange(height, dtype=like.dtype, device=like.device) + 1) / height - 1
    xs = (2 * torch.arange(width, dtype=like.dtype, device=like.device) + 1) / width - 1
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([x, y], -1)[None]


def sample(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear sample at normalised (x, y), border padding.

    Shape:
        image: (B, C, H, W); grid: (B, h, w, 2) -> (B, C, h, w).
    """
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)


def shift_horizontally(image: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """image(u + d * W, v): sample each pixel ``d`` widths to the right (left if d < 0).

    Shape:
        image: (B, C, H, W); disparity: (B, 1, H, W) signed fraction of width -> (B, C, H, W).
    """
    check_map(image, "image")
    check_map(disparity, "disparity", channels=1)
    if disparity.shape[0] != image.shape[0] or disparity.shape[2:] != image.shape[2:]:
        raise ValueError(f"disparity {tuple(disparity.shape)} does not match image {tuple(image.shape)}")
    _, _, h, w = image.shape
    grid = _base_grid(h, w, image).expand(image.shape[0], -1, -1, -1).clone()
    grid[..., 0] = grid[..., 0] + 2 * disparity[:, 0]
    return sample(image, grid)


def from_other_view(other: torch.Tensor, disparity: torch.Tensor, other_side: torch.Tensor) -> torch.Tensor:
    """This view synthesised from the other camera of a rectified pair: I^o(u - s d W, v).

    ``other_side`` s is +1 where the other camera is to the right (a left view, its pixel u
    sees what the right camera sees at u - d W) and -1 where it is to the left. Godard et
    al.'s Eq. 6 writes the same map with the opposite sign of d.

    Shape:
        other: (B, C, H, W); disparity: (B, 1, H, W) >= 0 of this view; other_side: (B,)
        +1 or -1 -> (B, C, H, W).
    """
    if other_side.shape != (other.shape[0],):
        raise ValueError(f"other_side must have shape ({other.shape[0]},), got {tuple(other_side.shape)}")
    return shift_horizontally(other, -other_side.to(disparity)[:, None, None, None] * disparity)


def reproject(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
              T_source_target: torch.Tensor) -> torch.Tensor:
    """The target view synthesised from a source frame (the paper's Eq. 8 warp).

    Each target pixel is back-projected with its depth (Eq. 1), moved into the source
    camera by ``T_source_target`` (x_source = R x_target + t) and projected with K; the
    source image is sampled there.

    Shape:
        source: (B, C, H, W); depth: (B, 1, H, W) target camera-z (m); K: (B, 3, 3) for
        (H, W); T_source_target: (B, 4, 4) -> (B, C, H, W).
    """
    check_map(source, "source")
    if T_source_target.shape != (source.shape[0], 4, 4):
        raise ValueError(f"T_source_target must have shape ({source.shape[0]}, 4, 4), "
                         f"got {tuple(T_source_target.shape)}")
    b, _, h, w = source.shape
    points = backproject(depth, K)
    moved = T_source_target[:, :3, :3] @ points + T_source_target[:, :3, 3:]
    pix = project(moved, K)  # (B, 2, N)
    scale = pix.new_tensor([2.0 / w, 2.0 / h])[None, :, None]
    grid = ((pix + 0.5) * scale - 1).transpose(1, 2).reshape(b, h, w, 2)
    return sample(source, grid)
