"""The error and accuracy metrics of the paper's Table 1 (Eigen et al.), on valid pixels."""

from __future__ import annotations

import numpy as np

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "a1", "a2", "a3")
"""Metric keys: AbsRel, SqRel, RMSE (m), RMSE log, log10, and the accuracies delta < 1.25,
1.25^2, 1.25^3 (fractions in [0, 1])."""
LOWER_IS_BETTER = frozenset(METRICS[:5])


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Table 1's metrics over matching depth samples.

    AbsRel = mean |Z - Z*| / Z*; SqRel = mean (Z - Z*)^2 / Z*; RMSE = sqrt mean (Z - Z*)^2;
    RMSE log = sqrt mean (ln Z - ln Z*)^2; log10 = mean |log10 Z - log10 Z*|; a_k = share of
    samples with max(Z / Z*, Z* / Z) < 1.25^k.

    Shape:
        pred, gt: (N,) positive depths (m), N >= 1 -> {name: float}.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 1 or pred.size == 0:
        raise ValueError(f"pred and gt must be equal non-empty 1-D arrays, got {pred.shape} and {gt.shape}")
    if not (np.all(pred > 0) and np.all(gt > 0)):
        raise ValueError("depths must be positive")
    diff = pred - gt
    log_ratio = np.log(pred) - np.log(gt)
    ratio = np.maximum(pred / gt, gt / pred)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff * diff / gt)),
        "rmse": float(np.sqrt(np.mean(diff * diff))),
        "rmse_log": float(np.sqrt(np.mean(log_ratio * log_ratio))),
        "log10": float(np.mean(np.abs(np.log10(pred) - np.log10(gt)))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }
