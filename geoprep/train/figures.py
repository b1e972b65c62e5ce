"""Pictures of a run, drawn with OpenCV (no plotting library): the loss curve, and
qualitative panels like the paper's Fig. 3 (input, predicted inverse depth, ground
truth inverse depth, AbsRel error map; darker = smaller error)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

_SERIES_COLOURS = [(180, 90, 20), (40, 140, 40), (30, 30, 200), (160, 60, 160), (0, 150, 200), (90, 90, 90)]
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def loss_curve(steps: Sequence[int], series: dict[str, Sequence[float]], size: tuple[int, int] = (900, 420),
               title: str = "training loss") -> np.ndarray:
    """(H, W, 3) uint8 BGR line chart of each series against the step, on a log10 y axis.

    Non-positive or non-finite values are left out of their series.
    """
    width, height = size
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, width - 160, 30, height - 40
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    cv2.putText(img, title, (left, 20), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    x = np.asarray(steps, dtype=np.float64)
    logs = {k: np.log10(np.where(np.asarray(v, float) > 0, np.asarray(v, float), np.nan)) for k, v in series.items()}
    finite = np.concatenate([v[np.isfinite(v)] for v in logs.values()] + [np.zeros(0)])
    if len(x) == 0 or finite.size == 0:
        return img
    y_lo, y_hi = float(np.floor(finite.min() * 4) / 4), float(np.ceil(finite.max() * 4) / 4)
    y_hi = y_hi if y_hi > y_lo else y_lo + 0.25
    x_lo, x_hi = float(x.min()), float(max(x.max(), x.min() + 1))

    def to_px(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        px = left + (xs - x_lo) / (x_hi - x_lo) * (right - left)
        py = bottom - (ys - y_lo) / (y_hi - y_lo) * (bottom - top)
        return np.stack([px, py], -1)

    for y_tick in np.linspace(y_lo, y_hi, 5):
        _, py = to_px(np.array([x_lo]), np.array([y_tick]))[0]
        cv2.line(img, (left - 4, int(py)), (right, int(py)), (225, 225, 225), 1)
        cv2.putText(img, f"{10 ** y_tick:.3g}", (4, int(py) + 4), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for x_tick in np.linspace(x_lo, x_hi, 5):
        px, _ = to_px(np.array([x_tick]), np.array([y_lo]))[0]
        cv2.putText(img, f"{x_tick:.0f}", (int(px) - 10, bottom + 16), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", ((left + right) // 2, height - 8), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, ys) in enumerate(logs.items()):
        colour = _SERIES_COLOURS[i % len(_SERIES_COLOURS)]
        ok = np.isfinite(ys)
        pts = np.round(to_px(x[ok], ys[ok]) * 16).astype(np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA, shift=4)
        cv2.putText(img, name, (right + 10, top + 16 + 18 * i), _FONT, 0.45, colour, 1, cv2.LINE_AA)
    return img


def colourise(values: np.ndarray, valid: np.ndarray, vmax: float, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """(H, W) values in [0, vmax] -> (H, W, 3) uint8 BGR, black where not ``valid``."""
    scaled = np.clip(np.nan_to_num(values / max(vmax, 1e-12)), 0, 1)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)
    img[~valid] = 0
    return img


def qualitative_panel(image: np.ndarray, pred_depth: np.ndarray, gt_depth: np.ndarray | None,
                      abs_rel_max: float = 0.3) -> np.ndarray:
    """One row of Fig. 3: input | predicted inverse depth | GT inverse depth | AbsRel error.

    Inverse depths share one colour scale (the prediction's 95th percentile, monodepth2's
    choice). Sparse ground truth is dilated 3x3 to be visible; the error map is
    |Z - Z*| / Z* on ground-truth pixels, 0 to ``abs_rel_max`` (darker = smaller error).

    Shape:
        image: (H, W, 3) RGB float [0, 1]; pred_depth: (H, W) m; gt_depth: (H, W) m, 0 =
        none, or None -> (H, 4 W, 3) uint8 BGR (2 W without ground truth).
    """
    rgb = cv2.cvtColor((np.clip(image, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    inv = 1.0 / np.maximum(pred_depth, 1e-6)
    vmax = float(np.percentile(inv, 95))
    panels = [rgb, colourise(inv, np.ones(inv.shape, bool), vmax)]
    if gt_depth is not None:
        valid = gt_depth > 0
        inv_gt = np.where(valid, 1.0 / np.maximum(gt_depth, 1e-6), 0.0)
        err = np.where(valid, np.abs(pred_depth - gt_depth) / np.maximum(gt_depth, 1e-6), 0.0)
        if valid.mean() < 0.3:
            kernel = np.ones((3, 3), np.uint8)
            inv_gt = cv2.dilate(inv_gt.astype(np.float32), kernel)
            err = cv2.dilate(err.astype(np.float32), kernel)
            valid = cv2.dilate(valid.astype(np.uint8), kernel) > 0
        panels += [colourise(inv_gt, valid, vmax), colourise(err, valid, abs_rel_max, cv2.COLORMAP_INFERNO)]
    return np.concatenate(panels, axis=1)


def resample_sparse(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (sparse) depth map moved to another size without inventing values: each measured
    pixel lands on the pixel whose centre is nearest its scaled centre, the nearest depth
    winning where several land together.

    Shape:
        depth: (Hd, Wd) m, 0 = none; size: (H, W) -> (H, W).
    """
    if depth.shape == tuple(size):
        return depth
    height, width = size
    v, u = np.nonzero(depth > 0)
    uu = np.clip(np.round((u + 0.5) * width / depth.shape[1] - 0.5).astype(int), 0, width - 1)
    vv = np.clip(np.round((v + 0.5) * height / depth.shape[0] - 0.5).astype(int), 0, height - 1)
    out = np.full((height, width), np.inf, depth.dtype)
    np.minimum.at(out, (vv, uu), depth[v, u])
    out[np.isinf(out)] = 0
    return out
