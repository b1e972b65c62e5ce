"""The evaluation protocol: from a predicted inverse-depth map and a ground-truth depth map
to per-image metrics, then per-image averages (overall and per semantic category).

Per image: ground truth valid where min_depth < Z* < cap and inside the crop; the
prediction resized (bilinear, on inverse depth) to the ground truth's native size;
for mono models scaled by median(Z*) / median(Z) over the valid pixels (Zhou et al.);
then clipped to [min_depth, cap]; metrics over the valid pixels. Stereo models are in
metres already (the baseline fixes the scale) and are not rescaled. Category metrics
use the same (image-wide) scale and the valid pixels of that category only.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from geoprep.evaluate.crops import crop_mask
from geoprep.evaluate.metrics import METRICS, depth_metrics


@dataclass(frozen=True)
class EvalOptions:
    """cap: largest depth evaluated and predicted (m); min_depth: smallest (m); crop:
    ``garg``, ``eigen`` or ``none``; median_scaling: rescale each prediction (mono)."""

    cap: float = 80.0
    min_depth: float = 1e-3
    crop: str = "garg"
    median_scaling: bool = False


@dataclass(frozen=True)
class ImageResult:
    """One image: metrics over all valid pixels, per category id, and the scale used."""

    metrics: dict[str, float]
    categories: dict[int, dict[str, float]]
    scale: float
    pixels: int


@dataclass(frozen=True)
class EvalResult:
    """Averages over images (each image weighs the same) and how many images went in;
    a category averages over the images that have valid pixels of it."""

    metrics: dict[str, float]
    images: int
    categories: dict[int, dict[str, float]] = field(default_factory=dict)
    category_images: dict[int, int] = field(default_factory=dict)


def resize_prediction(inv_depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Depth (m) at the ground truth's size from a predicted inverse-depth map.

    Shape:
        inv_depth: (h, w) positive 1/m (or relative) -> (H, W) depth.
    """
    inv = np.asarray(inv_depth, dtype=np.float64)
    if inv.ndim != 2:
        raise ValueError(f"prediction must be a 2-D map, got shape {inv.shape}")
    if inv.shape != (height, width):
        inv = cv2.resize(inv, (width, height), interpolation=cv2.INTER_LINEAR)
    return 1.0 / np.maximum(inv, 1e-12)


def evaluate_image(inv_depth: np.ndarray, gt_depth: np.ndarray, options: EvalOptions,
                   labels: np.ndarray | None = None) -> ImageResult | None:
    """Metrics of one prediction against its ground truth (None if no valid pixel).

    Shape:
        inv_depth: (h, w) predicted 1/Z; gt_depth: (H, W) metres, 0 = no measurement;
        labels: optional (H, W) uint8 category ids (255 = void) at the ground truth's size.
    """
    gt = np.asarray(gt_depth, dtype=np.float64)
    if gt.ndim != 2:
        raise ValueError(f"ground truth must be a 2-D map, got shape {gt.shape}")
    valid = (gt > options.min_depth) & (gt < options.cap) & crop_mask(options.crop, *gt.shape)
    if not valid.any():
        return None
    pred = resize_prediction(inv_depth, *gt.shape)
    scale = float(np.median(gt[valid]) / np.median(pred[valid])) if options.median_scaling else 1.0
    pred = np.clip(pred * scale, options.min_depth, options.cap)
    per_category: dict[int, dict[str, float]] = {}
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != gt.shape:
            raise ValueError(f"labels {labels.shape} must match the ground truth {gt.shape}")
        for c in np.unique(labels[valid]):
            if c != 255:
                sel = valid & (labels == c)
                per_category[int(c)] = depth_metrics(pred[sel], gt[sel])
    return ImageResult(metrics=depth_metrics(pred[valid], gt[valid]), categories=per_category,
                       scale=scale, pixels=int(valid.sum()))


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in METRICS}


def aggregate(results: Iterable[ImageResult | None]) -> EvalResult:
    """Per-image averages of the metrics (images without valid pixels are left out).

    Raises:
        ValueError: no image had a valid pixel.
    """
    kept = [r for r in results if r is not None]
    if not kept:
        raise ValueError("no image has valid ground truth to evaluate")
    by_category: dict[int, list[dict[str, float]]] = {}
    for r in kept:
        for c, m in r.categories.items():
            by_category.setdefault(c, []).append(m)
    return EvalResult(metrics=_mean([r.metrics for r in kept]), images=len(kept),
                      categories={c: _mean(rows) for c, rows in sorted(by_category.items())},
                      category_images={c: len(rows) for c, rows in sorted(by_category.items())})
