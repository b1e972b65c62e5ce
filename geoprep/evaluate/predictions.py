"""Predictions made elsewhere (monodepth2's ``--save_pred_disps``: an (N, h, w) array in
split order) -> depth at each ground truth's native size, ready for the protocol."""

from __future__ import annotations

import cv2
import numpy as np

PRED_KINDS = ("disparity", "depth")
"""What the predictions hold: ``disparity`` (monodepth2's sigmoid-scaled disparity, any
scale; depth = scale / disparity) or ``depth`` (metres, or up to scale)."""


def prediction_problem(pred: np.ndarray) -> str | None:
    """Why a predicted map cannot be scored (non-finite or non-positive values), or None.

    Shape: (h, w).
    """
    finite = np.isfinite(pred)
    if not finite.all():
        return f"{int((~finite).sum())} non-finite value(s)"
    positive = pred > 0
    if not positive.all():
        return f"{int((~positive).sum())} non-positive value(s) (min {float(pred.min()):g})"
    return None


def prediction_depth(pred: np.ndarray, kind: str, scale: float, height: int, width: int
                     ) -> np.ndarray:
    """Depth (m) at the ground truth's size: the map resized bilinearly (``cv2.resize``,
    as monodepth2's evaluation) in its own kind, a disparity then inverted, then
    multiplied by ``scale`` (``--pred-scale``; monodepth2's stereo models: 5.4).

    Shape: (h, w) positive -> (height, width) float64.
    """
    if kind not in PRED_KINDS:
        raise ValueError(f"pred kind must be one of {', '.join(PRED_KINDS)}, got {kind!r}")
    resized = cv2.resize(np.asarray(pred, dtype=np.float64), (width, height),
                         interpolation=cv2.INTER_LINEAR)
    depth = 1.0 / resized if kind == "disparity" else resized
    return depth * scale
