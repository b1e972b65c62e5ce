"""Evaluation protocol: metrics vs a plain loop implementation, crops, scaling, categories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geoprep.evaluate.crops import crop_box, crop_mask
from geoprep.evaluate.metrics import METRICS, depth_metrics
from geoprep.evaluate.protocol import EvalOptions, aggregate, evaluate_image
from geoprep.evaluate.table import format_table


def plain_metrics(pred: list[float], gt: list[float]) -> dict[str, float]:
    """Table 1 written out term by term, one pixel at a time."""
    n = len(gt)
    sums = dict.fromkeys(METRICS, 0.0)
    for z, g in zip(pred, gt):
        sums["abs_rel"] += abs(z - g) / g
        sums["sq_rel"] += (z - g) ** 2 / g
        sums["rmse"] += (z - g) ** 2
        sums["rmse_log"] += (math.log(z) - math.log(g)) ** 2
        sums["log10"] += abs(math.log10(z) - math.log10(g))
        delta = max(z / g, g / z)
        sums["a1"] += delta < 1.25
        sums["a2"] += delta < 1.25 ** 2
        sums["a3"] += delta < 1.25 ** 3
    out = {k: v / n for k, v in sums.items()}
    out["rmse"], out["rmse_log"] = math.sqrt(out["rmse"]), math.sqrt(out["rmse_log"])
    return out


def fixed_arrays(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = rng.uniform(2.0, 79.0, 500)
    return gt * rng.uniform(0.6, 1.5, 500), gt


def test_metrics_equal_a_plain_implementation():
    pred, gt = fixed_arrays()
    ours, plain = depth_metrics(pred, gt), plain_metrics(list(pred), list(gt))
    for k in METRICS:
        assert ours[k] == pytest.approx(plain[k], abs=1e-6, rel=1e-9), k
    assert 0 < ours["a1"] < ours["a2"] < ours["a3"] <= 1


def test_garg_crop_indices_at_kitti_size():
    assert crop_box("garg", 375, 1242) == (153, 371, 44, 1197)
    mask = crop_mask("garg", 375, 1242)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    assert crop_box("eigen", 375, 1242) == (124, 342, 44, 1197)
    assert crop_box("none", 375, 1242) == (0, 375, 0, 1242)
    with pytest.raises(ValueError, match="unknown crop"):
        crop_box("kitti", 375, 1242)


def test_protocol_masks_crops_resizes_and_clips_like_a_plain_loop():
    rng = np.random.default_rng(5)
    H, W = 30, 62
    gt = rng.uniform(0.5, 100.0, (H, W))
    gt[rng.uniform(size=(H, W)) < 0.6] = 0.0  # sparse, like LiDAR
    inv_pred = np.full((15, 31), 1 / 20.0)  # half size: resized to (30, 62), constant 20 m
    inv_pred[0, 0] = 1 / 500.0  # beyond the cap once resized: clipped
    options = EvalOptions(cap=50.0, crop="garg")
    result = evaluate_image(inv_pred, gt, options)
    top, bottom, left, right = crop_box("garg", H, W)
    pred_px, gt_px = [], []
    for v in range(top, bottom):
        for u in range(left, right):
            if 1e-3 < gt[v, u] < 50.0:
                gt_px.append(gt[v, u])
                pred_px.append(20.0)
    expected = plain_metrics(pred_px, gt_px)
    assert result.pixels == len(gt_px) and result.scale == 1.0
    for k in METRICS:
        assert result.metrics[k] == pytest.approx(expected[k], abs=1e-6), k


def test_median_scaling_recovers_a_scaled_prediction():
    rng = np.random.default_rng(2)
    gt = rng.uniform(3.0, 60.0, (20, 40))
    inv_pred = 1.0 / (gt * 0.1)  # right up to scale
    plain = evaluate_image(inv_pred, gt, EvalOptions(crop="none"))
    scaled = evaluate_image(inv_pred, gt, EvalOptions(crop="none", median_scaling=True))
    assert plain.metrics["abs_rel"] > 0.85
    assert scaled.scale == pytest.approx(10.0) and scaled.metrics["abs_rel"] < 1e-9
    assert scaled.metrics["a1"] == 1.0


def test_per_category_metrics_use_each_categorys_pixels_and_per_image_means():
    gt = np.full((10, 20), 10.0)
    labels = np.full((10, 20), 255, np.uint8)
    labels[:, :10], labels[:, 10:15] = 0, 2
    inv = np.full((10, 20), 1 / 10.0)
    inv[:, 10:15] = 1 / 12.0  # vehicles 20% too far
    first = evaluate_image(inv, gt, EvalOptions(crop="none"), labels)
    assert first.categories[0]["abs_rel"] == pytest.approx(0.0)
    assert first.categories[2]["abs_rel"] == pytest.approx(0.2)
    assert first.metrics["abs_rel"] == pytest.approx(0.2 * 50 / 200)
    second = evaluate_image(np.full((10, 20), 1 / 11.0), gt, EvalOptions(crop="none"),
                            np.zeros((10, 20), np.uint8))
    total = aggregate([first, None, second])
    assert total.images == 2 and total.category_images == {0: 2, 2: 1}
    assert total.metrics["abs_rel"] == pytest.approx((0.05 + 0.1) / 2)  # per-image mean
    assert total.categories[2]["abs_rel"] == pytest.approx(0.2)


def test_no_valid_pixels_and_bad_shapes():
    assert evaluate_image(np.ones((4, 4)), np.zeros((4, 4)), EvalOptions()) is None
    with pytest.raises(ValueError, match="no image"):
        aggregate([None])
    with pytest.raises(ValueError, match="labels"):
        evaluate_image(np.ones((4, 4)), np.ones((4, 4)), EvalOptions(crop="none"), np.zeros((3, 4)))


def test_table_has_the_papers_columns_and_rows():
    pred, gt = fixed_arrays()
    text = format_table([("Godard", "/", depth_metrics(pred, gt)), ("Ours", "V+C+F", depth_metrics(gt, gt))], 80)
    lines = text.splitlines()
    assert lines[0] == "Depth: cap 80m"
    assert "AbsRel" in lines[3] and "1.25^3" in lines[3] and lines[3].index("RMSElog") < lines[3].index("1.25")
    assert "| V+C+F" in lines[6] and lines[6].rstrip().endswith("1.000")
