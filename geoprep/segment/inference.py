"""Running a segmentation model on frames of any size: dynamic models whole (padded),
fixed-size models by sliding-window crops (overlap averaged in logit space) or by
resizing; logits upsampled bilinearly to the input size before the argmax.

:func:`predict_coarse` returns what the model gave before upsampling, so that
``geoprep segment`` can upsample and take the argmax (:func:`classes_from_logits`) in
worker threads while the next batch runs."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Literal

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.segment.class_graph import CLASS_OUTPUT, NONFINITE_OUTPUT
from geoprep.segment.model import SegModel, check_class_count
from geoprep.segment.preprocess import pad_to_multiple
from geoprep.segment.upsample import upsampled_argmax

FixedMode = Literal["slide", "resize"]
SLIDE_OVERLAP = 1 / 3
"""Fraction of a crop shared with its neighbour (PSPNet's evaluation: stride 2/3 crop)."""

log = logging.getLogger(__name__)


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
    if not np.isfinite(output).all():
        raise GeoprepError(f"model output holds NaN or inf ({int(np.sum(~np.isfinite(output)))} "
                           "of its values): no mask is written from it", model.path)
    if model.preprocess.output == "probabilities":
        return np.log(np.maximum(output, 1e-12))
    return output


def model_batches(model: SegModel, batch: np.ndarray) -> Iterator[tuple[np.ndarray, int]]:
    """(N, ...) frames as the model takes them: all N at once where its batch dimension
    is dynamic, else chunks of its fixed size, the last filled up by repeating its last
    frame. Yields (chunk, how many of its frames are real)."""
    step = model.fixed_batch or batch.shape[0]
    for start in range(0, batch.shape[0], step):
        chunk = batch[start:start + step]
        real = chunk.shape[0]
        if real < step:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], step - real, axis=0)])
        yield chunk, real


def run_model(model: SegModel, batch: np.ndarray) -> np.ndarray:
    """``session.run``: (N, 3, H, W) input -> (N, C, h, w) logits, h <= H and w <= W
    (in chunks of the model's fixed batch size, if it has one)."""
    parts = [model.session.run([model.run_output], {model.input_name: chunk})[0][:real]
             for chunk, real in model_batches(model, batch)]
    output = parts[0] if len(parts) == 1 else np.concatenate(parts)  # one run: no copy
    logits = _as_logits(output, model)
    height, width = batch.shape[2:]
    if logits.shape[2] > height or logits.shape[3] > width:
        raise GeoprepError(f"model output {logits.shape[2:]} is larger than its input "
                           f"{(height, width)}", model.path)
    return logits


def run_upsampled(model: SegModel, batch: np.ndarray) -> np.ndarray:
    """:func:`run_model` with the logits upsampled to the input: (N, 3, H, W) -> (N, C, H, W)."""
    return np.stack([resize_maps(item, batch.shape[2:]) for item in run_model(model, batch)])


def argmax_channels(logits: np.ndarray) -> np.ndarray:
    """(C, H, W) -> (H, W) uint8 index of the largest channel, the first on ties (as
    ``np.argmax(axis=0)``, which is slower here: it reduces across strided memory)."""
    if logits.shape[0] > 256:
        raise ValueError(f"{logits.shape[0]} channels do not fit uint8 class ids")
    best = logits[0].copy()
    index = np.zeros(logits.shape[1:], dtype=np.uint8)
    better = np.empty(logits.shape[1:], dtype=bool)
    for channel in range(1, logits.shape[0]):
        np.greater(logits[channel], best, out=better)
        np.maximum(best, logits[channel], out=best)
        np.copyto(index, channel, where=better)
    return index


def upsample_logits(logits: np.ndarray, padded: tuple[int, int], size: tuple[int, int]
                    ) -> np.ndarray:
    """(C, h, w) model logits -> (C, H, W): upsampled to the ``padded`` input size the
    model saw, then cropped to the frame's ``size`` (H, W)."""
    return resize_maps(logits, padded)[:, :size[0], :size[1]]


def classes_from_logits(logits: np.ndarray, padded: tuple[int, int], size: tuple[int, int]
                        ) -> np.ndarray:
    """(C, h, w) model logits -> (H, W) uint8 class ids of the logits upsampled as
    :func:`upsample_logits` does: decided at the coarse resolution where a pixel's taps
    agree (:func:`~geoprep.segment.upsample.upsampled_argmax`), else upsampled whole."""
    if logits.shape[1:] != tuple(padded):
        ids = upsampled_argmax(logits, padded, size)
        if ids is not None:
            return ids
    return argmax_channels(upsample_logits(logits, padded, size))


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
            logits = run_upsampled(model, np.ascontiguousarray(padded[:, :, y:y + ch, x:x + cw]))
            if total is None:
                total = np.zeros((n, logits.shape[1], *padded.shape[2:]), dtype=np.float32)
            total[:, :, y:y + ch, x:x + cw] += logits
            count[y:y + ch, x:x + cw] += 1
    return (total / count)[:, :, :height, :width]


def resize_through(model: SegModel, batch: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (N, 3, H, W) to the model's ``size``, run, resize the logits back."""
    height, width = batch.shape[2:]
    resized = np.stack([resize_maps(item, size) for item in batch])
    return np.stack([resize_maps(item, (height, width)) for item in run_upsampled(model, resized)])


def predict_coarse(model: SegModel, batch: np.ndarray, fixed_mode: FixedMode = "slide"
                   ) -> tuple[np.ndarray, tuple[int, int]]:
    """Logits before upsampling for a (N, 3, H, W) float32 batch: (N, C, h, w) and the
    (H', W') they cover: a dynamic model's padded input, or (H, W) for fixed-size models
    (whose crops are upsampled and merged here)."""
    if model.fixed_size is None:
        padded = pad_to_multiple(batch, model.preprocess.pad_multiple)
        return run_model(model, padded), padded.shape[2:]
    if fixed_mode == "slide":
        return slide(model, batch, model.fixed_size), batch.shape[2:]
    return resize_through(model, batch, model.fixed_size), batch.shape[2:]


def _name_bad_output(model: SegModel, batch: np.ndarray) -> None:
    """Run the model as its file stands (no appended nodes) and raise the contract
    error its output breaks (NaN or inf included), if any (the error path of
    :func:`predict_classes`)."""
    import onnxruntime as ort

    plain = ort.InferenceSession(str(model.path), providers=["CPUExecutionProvider"])
    _as_logits(plain.run([model.output_name], {model.input_name: batch})[0], model)


def _run_classes(model: SegModel, chunk: np.ndarray) -> tuple[np.ndarray, bool]:
    """One run of the class-ids graph: I/O-bound where ``model.binder`` is set, else
    ``session.run``. A binding that fails where ``session.run`` succeeds is turned off
    for this process's life (one warning); a model at fault raises from ``session.run``.
    Returns (N, H, W) uint8 ids and the graph's non-finite flag."""
    binder, refusal = model.binder, None
    if binder is not None and not binder.disabled:
        try:
            return binder.run(chunk)
        except Exception as exc:  # onnxruntime's own types
            refusal = str(exc).splitlines()[0][:200]
    ids, nonfinite = model.session.run([CLASS_OUTPUT, NONFINITE_OUTPUT],
                                       {model.input_name: chunk})
    if refusal is not None:
        binder.disabled = True
        log.warning("I/O binding failed on %s (%s): using session.run", model.path.name,
                    refusal)
    return ids, bool(nonfinite)


def predict_classes(model: SegModel, batch: np.ndarray) -> np.ndarray:
    """Class ids from the graph (``model.class_ids``): (N, 3, H, W) float32 ->
    (N, H', W') uint8 over the padded input (H', W' >= H, W; crop to the frame), the
    frames batched as the model allows (:func:`model_batches`).

    Raises:
        GeoprepError: the model's output holds NaN or inf, or breaks the contract (as
            :func:`run_model` names it).
    """
    padded = pad_to_multiple(batch, model.preprocess.pad_multiple)
    parts = []
    for chunk, real in model_batches(model, padded):
        try:
            ids, nonfinite = _run_classes(model, chunk)
        except Exception as exc:  # onnxruntime's own types: the appended nodes refused
            _name_bad_output(model, chunk)  # the output, e.g. its rank
            raise GeoprepError("model output does not upsample to class ids: "
                               f"{str(exc).splitlines()[0][:200]}", model.path) from None
        if nonfinite:  # NaN or inf, or an overflowing sum of finite logits
            _name_bad_output(model, chunk)  # raises where an output is NaN or inf
        parts.append(ids[:real])
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def predict_logits(model: SegModel, batch: np.ndarray, fixed_mode: FixedMode = "slide"
                   ) -> np.ndarray:
    """Logits at full input size for a (N, 3, H, W) float32 batch -> (N, C, H, W)."""
    logits, padded = predict_coarse(model, batch, fixed_mode)
    return np.stack([upsample_logits(item, padded, batch.shape[2:]) for item in logits])
