"""Running a segmentation model on frames of any size: dynamic models whole (padded),
fixed-size models by sliding-window crops (overlap averaged in logit space) or by
resizing; logits upsampled bilinearly to the input size before the argmax."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.segment.model import SegModel, check_class_count
from geoprep.segment.preprocess import pad_to_multiple

FixedMode = Literal["slide", "resize"]
SLIDE_OVERLAP = 1 / 3
"""Fraction of a crop shared with its neighbour (PSPNet's evaluation: stride 2/3 crop)."""


def resize_maps(maps: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of (C, h, w) float maps to (C, H, W), half-pixel centres
    (``align_corners=False``), channels in blocks that OpenCV accepts."""
    height, width = size
    if maps.shape[1:] == (height, width):
        return maps
    out = np.empty((maps.shape[0], height, width), dtype=np.float32)
    for start in range(0, maps.shape[0], 256):  # cv2 takes at most 512 channels
        block = np.ascontiguousarray(maps[start:start + 256].transpose(1, 2, 0))
        resized = cv2.resize(block, (width, height), interpolation=cv2.INTER_LINEAR)
        out[start:start + 256] = resized.reshape(height, width, -1).transpose(2, 0, 1)
    return out


def _as_logits(output: np.ndarray, model: SegModel) -> np.ndarray:
    """Model output -> logits (log of probabilities), float32, checked as (N, C, h, w)."""
    if output.ndim != 4:
        raise GeoprepError(f"model output has shape {output.shape}, expected (N, C, h, w)",
                           model.path)
    check_class_count(output.shape[1], model.categories, model.path)
    output = output.astype(np.float32, copy=False)
    if model.preprocess.output == "probabilities":
        return np.log(np.maximum(output, 1e-12))
    return output


def run_model(model: SegModel, batch: np.ndarray) -> np.ndarray:
    """``session.run``: (N, 3, H, W) input -> (N, C, H, W) logits at the input size
    (in chunks of the model's fixed batch size, if it has one)."""
    step = model.fixed_batch or batch.shape[0]
    output = np.concatenate([
        model.session.run([model.output_name], {model.input_name: batch[i:i + step]})[0]
        for i in range(0, batch.shape[0], step)])
    logits = _as_logits(output, model)
    height, width = batch.shape[2:]
    if logits.shape[2] > height or logits.shape[3] > width:
        raise GeoprepError(f"model output {logits.shape[2:]} is larger than its input "
                           f"{(height, width)}", model.path)
    return np.stack([resize_maps(item, (height, width)) for item in logits])


def crop_origins(length: int, crop: int) -> list[int]:
    """Start offsets of crops of ``crop`` covering ``length`` with the PSPNet overlap."""
    if length <= crop:
        return [0]
    stride = max(1, int(np.ceil(crop * (1 - SLIDE_OVERLAP))))
    count = int(np.ceil((length - crop) / stride)) + 1
    return sorted({min(i * stride, length - crop) for i in range(count)})


def slide(model: SegModel, batch: np.ndarray, crop: tuple[int, int]) -> np.ndarray:
    """Sliding-window logits: (N, 3, H, W) -> (N, C, H, W), overlaps averaged.

    Frames smaller than the crop are padded (edge) to it first.
    """
    n, _, height, width = batch.shape
    ch, cw = crop
    padded = np.pad(batch, ((0, 0), (0, 0), (0, max(0, ch - height)),
                            (0, max(0, cw - width))), mode="edge")
    total = None
    count = np.zeros(padded.shape[2:], dtype=np.float32)
    for y in crop_origins(padded.shape[2], ch):
        for x in crop_origins(padded.shape[3], cw):
            logits = run_model(model, np.ascontiguousarray(padded[:, :, y:y + ch, x:x + cw]))
            if total is None:
                total = np.zeros((n, logits.shape[1], *padded.shape[2:]), dtype=np.float32)
            total[:, :, y:y + ch, x:x + cw] += logits
            count[y:y + ch, x:x + cw] += 1
    return (total / count)[:, :, :height, :width]


def resize_through(model: SegModel, batch: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (N, 3, H, W) to the model's ``size``, run, resize the logits back."""
    height, width = batch.shape[2:]
    resized = np.stack([resize_maps(item, size) for item in batch])
    logits = run_model(model, resized)
    return np.stack([resize_maps(item, (height, width)) for item in logits])


def predict_logits(model: SegModel, batch: np.ndarray, fixed_mode: FixedMode = "slide"
                   ) -> np.ndarray:
    """Logits at full input size for a (N, 3, H, W) float32 batch -> (N, C, H, W)."""
    height, width = batch.shape[2:]
    if model.fixed_size is None:
        logits = run_model(model, pad_to_multiple(batch, model.preprocess.pad_multiple))
        return logits[:, :, :height, :width]
    if fixed_mode == "slide":
        return slide(model, batch, model.fixed_size)
    return resize_through(model, batch, model.fixed_size)


def predict_classes(model: SegModel, batch: np.ndarray, fixed_mode: FixedMode = "slide"
                    ) -> np.ndarray:
    """(N, 3, H, W) model input -> (N, H, W) uint8 class ids (argmax of the logits)."""
    return predict_logits(model, batch, fixed_mode).argmax(axis=1).astype(np.uint8)
