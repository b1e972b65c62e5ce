"""Class ids of bilinearly upsampled logits without upsampling them: the argmax of
``Resize(linear, half_pixel)`` of coarse (C, h, w) logits, at (H, W), computed where it
is not already decided at the coarse resolution.

An upsampled pixel is a convex combination of its four source pixels (its taps). Where
the four agree on their class (the first on ties), that class wins the combination too,
so the pixel takes it from the coarse argmax. Elsewhere (region borders, a few percent
of the pixels of a real segmenter) the pixel's winner is among its taps' classes unless
another class could reach it: each tap's value of any class but its own is at most the
tap's second-best value, so the combination of those bounds every other class, and a
candidate clearly above it wins. What is left (near-ties of the bound) is blended over
all channels. The blend is onnxruntime's (``x_original = (x + 0.5) / scale - 0.5``,
clamped to the image, weights ``dx * dy`` products) in float32, so the ids equal the
argmax of the model's own upsampled output except where two classes tie to float
precision.
"""

from __future__ import annotations

import numpy as np

BORDER_LIMIT = 0.3
"""Above this fraction of undecided pixels (noisy logits: random nets) the logits are
upsampled whole (:func:`geoprep.segment.inference.resize_maps`) instead."""
BOUND_MARGIN = np.float32(1e-5)
"""Relative margin by which a taps' class must beat the bound on the others to be taken
without blending every channel (covers the float rounding of the bound)."""


def linear_taps(out_size: int, in_size: int, keep: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Source taps of half-pixel linear resizing of one axis from ``in_size`` to
    ``out_size``, for the first ``keep`` output positions.

    Shape: returns ``i0, i1`` (keep,) int64 source indices and ``w0, w1`` (keep,)
    float32 weights (``w0`` of ``i0``), as onnxruntime computes them.
    """
    scale = np.float32(out_size / in_size)
    source = (np.arange(keep, dtype=np.float32) + np.float32(0.5)) / scale - np.float32(0.5)
    source = np.clip(source, np.float32(0), np.float32(in_size - 1))
    i0 = np.minimum(source.astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    w0 = np.abs(source - i1).astype(np.float32)
    w1 = np.abs(source - i0).astype(np.float32)
    same = i0 == i1
    w0[same] = w1[same] = 0.5
    return i0, i1, w0, w1


def top_two(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape: (C, h, w) float32 -> (h, w) uint8 index of the largest channel (the first
    on ties) and (h, w) float32 second-largest value (the largest if it occurs twice)."""
    best = logits[0].copy()
    second = np.full_like(best, -np.inf)
    index = np.zeros(logits.shape[1:], dtype=np.uint8)
    better = np.empty(logits.shape[1:], dtype=bool)
    for channel in range(1, logits.shape[0]):
        values = logits[channel]
        np.greater(values, best, out=better)
        np.maximum(second, np.minimum(values, best), out=second)
        np.maximum(best, values, out=best)
        np.copyto(index, channel, where=better)
    return index, second


def _border_pixels(disagree: np.ndarray, rows: np.ndarray, cols: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The output pixels whose top-left tap is a coarse pixel in ``disagree``.

    Shape: ``disagree`` (h, w) bool; ``rows`` / ``cols`` (H,) / (W,) sorted ``i0`` taps;
    returns ``ci, cj`` (m,) the disagreeing coarse pixels and, for the n output pixels,
    ``cell`` (n,) their index into ``ci`` and ``ys, xs`` (n,) their rows and columns.
    """
    ci, cj = np.nonzero(disagree)
    row_start = np.searchsorted(rows, ci, "left")
    row_count = np.searchsorted(rows, ci, "right") - row_start
    col_start = np.searchsorted(cols, cj, "left")
    col_count = np.searchsorted(cols, cj, "right") - col_start
    counts = row_count * col_count
    cell = np.repeat(np.arange(len(ci)), counts)
    local = np.arange(len(cell)) - np.repeat(np.cumsum(counts) - counts, counts)
    width = col_count[cell]
    return ci, cj, cell, row_start[cell] + local // width, col_start[cell] + local % width


def _blend(values: tuple, weights: tuple) -> np.ndarray:
    """onnxruntime's bilinear sum: ``w11 * X11 + w21 * X21 + w12 * X12 + w22 * X22``."""
    total = weights[0] * values[0]
    for value, weight in zip(values[1:], weights[1:]):
        total = total + weight * value
    return total


def upsampled_argmax(logits: np.ndarray, padded: tuple[int, int], size: tuple[int, int]
                     ) -> np.ndarray | None:
    """Class ids of ``logits`` upsampled (linear, half-pixel) to ``padded`` and cropped to
    ``size``; None where too many pixels are undecided (:data:`BORDER_LIMIT`).

    Shape: ``logits`` (C, h, w) float32; ``padded`` (H', W'); ``size`` (H, W) <= (H', W');
    returns (H, W) uint8.
    """
    channels, height, width = logits.shape
    y0, y1, wy0, wy1 = linear_taps(padded[0], height, size[0])
    x0, x1, wx0, wx1 = linear_taps(padded[1], width, size[1])
    index, second = top_two(logits)
    ids = index.take(y0, 0).take(x0, 1)
    edge = np.pad(index, ((0, 1), (0, 1)), mode="edge")  # i1 = i0 + 1, clamped
    corner = edge[:-1, :-1]
    disagree = (corner != edge[1:, :-1]) | (corner != edge[:-1, 1:]) | (corner != edge[1:, 1:])
    ci, cj, cell, ys, xs = _border_pixels(disagree, y0, x0)
    if len(ys) > BORDER_LIMIT * ids.size:
        return None
    if not len(ys):
        return ids
    ci1, cj1 = np.minimum(ci + 1, height - 1), np.minimum(cj + 1, width - 1)
    taps = np.stack([ci * width + cj, ci * width + cj1, ci1 * width + cj, ci1 * width + cj1],
                    axis=1)  # (m, 4): X11, X21, X12, X22
    classes = index.reshape(-1)[taps]  # (m, 4)
    # per coarse pixel, each tap's class valued at every tap: (4 candidates, 4 taps, m)
    values = logits.reshape(-1)[classes.T[:, None, :].astype(np.int64) * (height * width)
                                + taps.T[None, :, :]]
    weights = tuple(wx[xs] * wy[ys] for wy in (wy0, wy1) for wx in (wx0, wx1))
    bound = _blend(tuple(s[cell] for s in second.reshape(-1)[taps].T), weights)
    best = winner = None
    for candidate, at_taps in zip(classes.T, values):
        value = _blend(tuple(v[cell] for v in at_taps), weights)
        label = candidate[cell]
        if best is None:
            best, winner = value, label
            continue
        take = (value > best) | ((value == best) & (label < winner))
        best, winner = np.where(take, value, best), np.where(take, label, winner)
    sure = best - bound > BOUND_MARGIN * (np.abs(bound) + 1)
    ids[ys[sure], xs[sure]] = winner[sure]
    rest = ~sure
    if rest.any():  # near the bound: every channel
        planes = logits.reshape(channels, -1).T
        near = taps[cell[rest]]
        values = _blend(tuple(planes[near[:, t]] for t in range(4)),
                        tuple(w[rest, None] for w in weights))
        ids[ys[rest], xs[rest]] = values.argmax(axis=1)
    return ids
