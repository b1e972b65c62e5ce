"""Evaluation crops as fractions of the ground-truth size (Garg et al.; Eigen et al.).

Indices are ``int(fraction * size)`` (truncation), as the reference evaluation code
computes them: at KITTI's 375 x 1242 the Garg crop is rows 153:371, columns 44:1197.
"""

from __future__ import annotations

import numpy as np

CROPS: dict[str, tuple[float, float, float, float] | None] = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
    "none": None,
}
"""name -> (top, bottom, left, right) fractions of (H, H, W, W), or None for the full image."""


def crop_box(name: str, height: int, width: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel bounds, rows top:bottom and columns left:right."""
    if name not in CROPS:
        raise ValueError(f"unknown crop {name!r}; choose one of {', '.join(CROPS)}")
    box = CROPS[name]
    if box is None:
        return 0, height, 0, width
    top, bottom, left, right = box
    return int(top * height), int(bottom * height), int(left * width), int(right * width)


def crop_mask(name: str, height: int, width: int) -> np.ndarray:
    """(H, W) bool, True inside the crop."""
    top, bottom, left, right = crop_box(name, height, width)
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask
