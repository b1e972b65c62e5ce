"""Evaluation at each image's native size, for batches that mix KITTI's image sizes.

A batch (see :mod:`geoprep.shards.decode`) holds ground truth padded to its largest
size and each sample's own ``depth_size``; every image is evaluated against its own
native map, with the crop computed from that map's height and width
(:func:`geoprep.evaluate.crops.crop_box`), as monodepth2's ``evaluate_depth.py`` does per
ground-truth image. So a batch mixing sizes gives the per-image results of evaluating
each image alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from geoprep.evaluate.protocol import EvalOptions, ImageResult, evaluate_image
from geoprep.shards.codec import resize_mask


def native_ground_truth(depth: np.ndarray, depth_size: np.ndarray | None) -> list[np.ndarray]:
    """Each sample's ground truth at its native size.

    Shape:
        depth: (B, H_max, W_max) metres, 0 = none; depth_size: (B, 2) (width, height) of
        each sample (None: every map is the full (H_max, W_max)) -> B maps (H_i, W_i).
    """
    if depth_size is None:
        return list(depth)
    return [d[:h, :w] for d, (w, h) in zip(depth, np.asarray(depth_size).tolist())]


def evaluate_batch(inv_depth: np.ndarray, ground_truth: Sequence[np.ndarray],
                   options: EvalOptions, masks: np.ndarray | None = None
                   ) -> list[ImageResult | None]:
    """Per-image results of a batch: prediction i against ground truth i at its own size.

    Shape:
        inv_depth: (B, h, w) predicted 1/Z at the model's size; ground_truth: B maps
        (H_i, W_i) metres; masks: optional (B, h, w) uint8 category ids at the model's
        size (resized to each ground truth by nearest neighbour).
    """
    out = []
    for i, (inv, gt) in enumerate(zip(inv_depth, ground_truth)):
        labels = None if masks is None else resize_mask(np.asarray(masks[i]), gt.shape[::-1])
        out.append(evaluate_image(inv, gt, options, labels))
    return out
