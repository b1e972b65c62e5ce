"""Pinhole camera maths in torch: intrinsics at a scale, back-projection, projection,
and the disparity convention.

Conventions (all of geoprep.train):
- Pixels: (u, v) = (column, row), 0-based, integer values at pixel *centres*; ``K`` maps a
  point in the rectified camera frame (x right, y down, z forward, metres) to them.
- Disparity: the network predicts ``d`` as a **fraction of the image width** (Godard et
  al.'s convention). In pixels at a map of width w it is ``d * w``; a left pixel u sees the
  point the right camera sees at ``u - d * w``. Depth ``Z = f_x * b / (d * w)`` with f_x the
  focal length of the K scaled to that width, so Z does not depend on the scale (f_x / w
  is constant) and one disparity map means the same depth at every resolution.
"""

from __future__ import annotations

import torch

from geoprep.train.checks import check_intrinsics, check_map


def scale_intrinsics(K: torch.Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> torch.Tensor:
    """K for an image resized from ``from_hw`` to ``to_hw`` (whole image, no crop).

    Pixel centres map exactly: ``u' + 0.5 = (u + 0.5) * w' / w``, so
    ``f' = f * s`` and ``c' = (c + 0.5) * s - 0.5`` on each axis.

    Shape:
        K: (B, 3, 3) -> (B, 3, 3).
    """
    check_intrinsics(K)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    scale = K.new_tensor([sx, sy, 1.0])
    out = K * scale[None, :, None]
    out[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    out[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return out


def pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Homogeneous pixel centres [u, v, 1] of an image.

    Shape:
        -> (3, H * W), row-major (index = v * W + u), dtype/device of ``like``.
    """
    v, u = torch.meshgrid(torch.arange(height, dtype=like.dtype, device=like.device),
                          torch.arange(width, dtype=like.dtype, device=like.device), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """X = K^-1 [u, v, 1]^T Z for every pixel (the paper's Eq. 1).

    Shape:
        depth: (B, 1, H, W) camera-z depth (m); K: (B, 3, 3) for (H, W) -> (B, 3, H * W)
        points in the camera frame (m).
    """
    check_map(depth, "depth", channels=1)
    check_intrinsics(K, batch=depth.shape[0])
    _, _, h, w = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(h, w, depth)  # (B, 3, N), z = 1
    return rays * depth.reshape(depth.shape[0], 1, -1)


def project(points: torch.Tensor, K: torch.Tensor, min_depth: float = 1e-3) -> torch.Tensor:
    """Perspective projection pi(K X) of camera-frame points to pixel centres.

    z is clamped below at ``min_depth`` so points behind the camera stay finite (they
    land far outside the image, where sampling pads with the border).

    Shape:
        points: (B, 3, N); K: (B, 3, 3) -> (B, 2, N) pixel (u, v).
    """
    check_intrinsics(K, batch=points.shape[0])
    pix = K @ points
    return pix[:, :2] / pix[:, 2:3].clamp(min=min_depth)


def disparity_to_depth(disparity: torch.Tensor, K: torch.Tensor, baseline_m: torch.Tensor) -> torch.Tensor:
    """Depth Z = f_x * b / (d * w) from disparity ``d`` as a fraction of width.

    Shape:
        disparity: (B, 1, H, W), > 0; K: (B, 3, 3) for (H, W); baseline_m: (B,) metres
        -> (B, 1, H, W) metres.
    """
    check_map(disparity, "disparity", channels=1)
    return _stereo_scale(disparity, K, baseline_m) / disparity


def depth_to_disparity(depth: torch.Tensor, K: torch.Tensor, baseline_m: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`disparity_to_depth`: d = f_x * b / (Z * w), a fraction of width.

    Shape:
        depth: (B, 1, H, W) metres; K: (B, 3, 3) for (H, W); baseline_m: (B,) -> (B, 1, H, W).
    """
    check_map(depth, "depth", channels=1)
    return _stereo_scale(depth, K, baseline_m) / depth


def _stereo_scale(like: torch.Tensor, K: torch.Tensor, baseline_m: torch.Tensor) -> torch.Tensor:
    """f_x * b / w: the depth (m) at disparity 1, broadcastable to ``like`` (B, 1, H, W)."""
    batch = like.shape[0]
    check_intrinsics(K, batch=batch)
    if not isinstance(baseline_m, torch.Tensor) or baseline_m.shape != (batch,):
        raise ValueError(f"baseline_m must have shape ({batch},), got {tuple(getattr(baseline_m, 'shape', ()))}")
    return (K[:, 0, 0] * baseline_m / like.shape[-1])[:, None, None, None]
