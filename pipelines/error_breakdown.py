"""Where a trained run's depth error is, on the synthetic drives of an ablation.

For one run of ``pipelines/ablate.py`` (or any stereo run trained on its shards): pixel
AbsRel on the left frames of a split against the dense synthetic truth, Garg crop, cap
80 m, as ablate.py scores it, split by the pixel's true class (the truth labels), its
true depth and its image column (tenths of the width). Each bin gives its share of the
pixels, its AbsRel and its bias: the mean sign of prediction − truth (+1: all too far).
Also the range of the predicted disparity (fractions of the width) against the
network's ``min_disp`` / ``max_disp``, and the split's image-mean AbsRel (ablate.py's
figure). pipelines/ablation_results.md, "Why the baseline stalled", quotes it.

Usage:
  python pipelines/error_breakdown.py OUT RUN [--split test|train] [--images 40]

OUT: the ablation folder (``OUT/work/shards``, ``OUT/raw/truth``); RUN: a run folder or
checkpoint. ``--images``: the first N left frames of the split in stored order (the
training split is drive by drive). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.evaluate.protocol import EvalOptions, aggregate, crop_mask, evaluate_image, resize_prediction  # noqa: E402
from geoprep.stages.evaluate import checkpoint_of, load_model  # noqa: E402
from geoprep.synth.scene import CLASS_NAMES  # noqa: E402
from geoprep.train.inference import predict_depth  # noqa: E402
from geoprep.train.shard_batches import ShardBatches, training_batch  # noqa: E402

DEPTH_BINS = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 80))


def _bins(error: np.ndarray, bias: np.ndarray, groups: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """name -> [share of pixels, AbsRel, bias] for each non-empty boolean selection."""
    return {name: [round(float(sel.mean()), 3), round(float(error[sel].mean()), 3), round(float(bias[sel].mean()), 2)]
            for name, sel in groups.items() if sel.any()}


def breakdown(out: Path, run: Path, split: str = "test", images: int | None = None) -> dict:
    """The breakdown of ``run`` on ``split`` (see the module docstring)."""
    model, config = load_model(checkpoint_of(run), torch.device("cpu"))
    options = EvalOptions(cap=80.0, crop="garg")
    truth = out / "raw" / "truth"
    rows, error, bias, depth, label, column, disparity = [], [], [], [], [], [], []
    for raw in ShardBatches(out / "work" / "shards", split, 8, shuffle=False, drop_last=False).dataset.batches(0):
        batch = training_batch(raw)
        left = [i for i, side in enumerate(raw["side"]) if side == "l"]
        if images is not None:
            left = left[:images - len(rows)]
        if not left:
            continue
        with torch.no_grad():
            disparity.append(model(batch["image"][left])[0][:, 0].numpy())
        predicted = predict_depth(model, batch["image"][left], batch["K"][left], batch["baseline_m"][left])
        for pred, i in zip(predicted[:, 0].numpy(), left):
            stem = truth / raw["drive"][i]
            gt = np.load(stem / "depth_02" / f"{int(raw['frame'][i]):010d}.npy")
            labels = cv2.imread(str(stem / "labels_02" / f"{int(raw['frame'][i]):010d}.png"), cv2.IMREAD_UNCHANGED)
            rows.append(evaluate_image(1.0 / pred, gt, options))
            valid = (gt > options.min_depth) & (gt < options.cap) & crop_mask("garg", *gt.shape)
            z = np.clip(resize_prediction(1.0 / pred, *gt.shape), options.min_depth, options.cap)
            error.append(np.abs(z - gt)[valid] / gt[valid])
            bias.append(np.sign(z - gt)[valid])
            depth.append(gt[valid])
            label.append(labels[valid])
            column.append(np.broadcast_to(np.arange(gt.shape[1]) / gt.shape[1], gt.shape)[valid])
        if images is not None and len(rows) >= images:
            break
    error, bias, depth, label, column = (np.concatenate(v) for v in (error, bias, depth, label, column))
    d = np.concatenate(disparity)
    tenths = np.minimum((column * 10).astype(int), 9)
    return {
        "run": str(run), "split": split, "images": len(rows),
        "abs_rel": round(aggregate(rows).metrics["abs_rel"], 4),
        "pixel_abs_rel": round(float(error.mean()), 4),
        "class": _bins(error, bias, {CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c): label == c
                                     for c in np.unique(label)}),
        "depth_m": _bins(error, bias, {f"{lo}-{hi}": (depth >= lo) & (depth < hi) for lo, hi in DEPTH_BINS}),
        "column_tenth": _bins(error, bias, {str(t): tenths == t for t in range(10)}),
        "disparity": {"min": round(float(d.min()), 4), "max": round(float(d.max()), 4),
                      "p99": round(float(np.percentile(d, 99)), 4), "min_disp": config.min_disp,
                      "max_disp": config.max_disp,
                      "share_near_min": round(float((d < config.min_disp * 1.02).mean()), 4),
                      "share_near_max": round(float((d > config.max_disp * 0.98).mean()), 4)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("run", type=Path)
    parser.add_argument("--split", default="test", choices=("test", "train"))
    parser.add_argument("--images", type=int, default=None, help="the first N left frames only")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(json.dumps(breakdown(args.out.resolve(), args.run, args.split, args.images), indent=1))


if __name__ == "__main__":
    main()
