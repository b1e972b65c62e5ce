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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

BORDER_LIMIT = 0.3
"""Above this fraction of undecided pixels (noisy logits: random nets) the logits are
upsampled whole (:func:`geoprep.segment.inference.resize_maps`) instead."""
SHARED_KINDS = 8
"""Most block kinds an axis may have for the cells of one kind to share their weights
(:class:`Geometry`; an integer scale has 3: the first block, the inner ones, the last)."""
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


@dataclass(frozen=True)
class Geometry:
    """What upsampling (h, w) logits to ``padded`` and cropping to ``size`` (H, W) takes,
    for every frame of that geometry (cached: :func:`geometry`).

    Attributes:
        y0, x0: (H,), (W,) int64 top-left tap of each output row and column.
        row_start, row_count / col_start, col_count: (h,) / (w,) int64: output rows
            ``row_start[i] ..`` (``row_count[i]`` of them) have ``y0 == i``; columns alike.
        weights: 4 x (H * W) float32, flat: each output pixel's w11, w21, w12, w22
            (``wx0 * wy0``, ``wx1 * wy0``, ``wx0 * wy1``, ``wx1 * wy1``).
        row_kind / col_kind: (h,) / (w,) int64: coarse rows (columns) whose blocks have
            the same rows and weights share a kind, numbered from 0.
    """

    y0: np.ndarray
    x0: np.ndarray
    row_start: np.ndarray
    row_count: np.ndarray
    col_start: np.ndarray
    col_count: np.ndarray
    weights: tuple[np.ndarray, ...]
    row_kind: np.ndarray
    col_kind: np.ndarray

    @property
    def kinds(self) -> tuple[int, int]:
        """How many row kinds and column kinds."""
        return int(self.row_kind.max(initial=0)) + 1, int(self.col_kind.max(initial=0)) + 1

    @property
    def shared(self) -> bool:
        """Whether cells of one (row kind, column kind) are few enough kinds to be decided
        together with one block of weights (:data:`SHARED_KINDS`)."""
        return max(self.kinds) <= SHARED_KINDS


def block_kinds(start: np.ndarray, count: np.ndarray, w0: np.ndarray, w1: np.ndarray
                ) -> np.ndarray:
    """Shape: (n,) block starts and counts of one axis, (N,) weights -> (n,) int64 kind of
    each block: equal for blocks of the same count and weights."""
    width = int(count.max(initial=0))
    offsets = np.arange(width)
    inside = offsets < count[:, None]  # (n, width)
    at = np.minimum(start[:, None] + offsets, len(w0) - 1)
    keys = np.where(inside[..., None], np.stack([w0[at], w1[at]], axis=-1), -1)  # weights >= 0
    keys = np.concatenate([count[:, None], keys.reshape(len(count), -1)], axis=1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


@lru_cache(maxsize=4)
def geometry(coarse: tuple[int, int], padded: tuple[int, int], size: tuple[int, int]
             ) -> Geometry:
    """The :class:`Geometry` of (h, w) ``coarse`` logits over a ``padded`` input cropped
    to ``size`` (read-only arrays, ~16 bytes a pixel)."""
    y0, _, wy0, wy1 = linear_taps(padded[0], coarse[0], size[0])
    x0, _, wx0, wx1 = linear_taps(padded[1], coarse[1], size[1])
    spans = [(np.searchsorted(taps, np.arange(n), "left"),
              np.searchsorted(taps, np.arange(n), "right")) for taps, n in ((y0, coarse[0]),
                                                                             (x0, coarse[1]))]
    weights = tuple((wx[None, :] * wy[:, None]).reshape(-1)
                    for wy in (wy0, wy1) for wx in (wx0, wx1))
    counts = [right - left for left, right in spans]
    row_kind = block_kinds(spans[0][0], counts[0], wy0, wy1)
    col_kind = block_kinds(spans[1][0], counts[1], wx0, wx1)
    arrays = (y0, x0, spans[0][0], counts[0], spans[1][0], counts[1], *weights, row_kind,
              col_kind)
    for array in arrays:
        array.setflags(write=False)
    return Geometry(*arrays[:6], weights, row_kind, col_kind)


def _blend(values: tuple, weights: tuple) -> np.ndarray:
    """onnxruntime's bilinear sum: ``w11 * X11 + w21 * X21 + w12 * X12 + w22 * X22``,
    in that order (in place: the same float32 roundings)."""
    total = weights[0] * values[0]
    term = np.empty_like(total)
    for value, weight in zip(values[1:], weights[1:]):
        total += np.multiply(weight, value, out=term)
    return total


def distinct_classes(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's distinct values, ascending, first.

    Shape: (m, 4) uint8 -> (m, 4) uint8 (the rest of a row: its largest value) and (m,)
    how many are distinct.
    """
    ordered = np.sort(classes, axis=1)
    repeated = ordered[:, 1:] == ordered[:, :-1]
    ordered[:, 1:][repeated] = 255  # after the distinct ones once sorted again
    ordered.sort(axis=1)
    distinct = 4 - repeated.sum(axis=1)
    largest = ordered[np.arange(len(ordered)), distinct - 1][:, None]
    return np.where(np.arange(4) < distinct[:, None], ordered, largest), distinct


def _decide_cells(ids: np.ndarray, pixels: np.ndarray, weights: tuple, classes: np.ndarray,
                  values: np.ndarray, seconds: np.ndarray, logits: np.ndarray,
                  taps: np.ndarray) -> None:
    """Write into ``ids`` the class of every output pixel of g border cells with P
    pixels each whose taps hold k distinct classes (the same P and k for all g).

    Shape: ``ids`` (H * W,) uint8, flat; ``pixels`` (g, P) flat output indices;
    ``weights`` 4 x (g, P) float32 (w11, w21, w12, w22 of each pixel), or 4 x (1, P)
    where the cells share them; ``classes``
    (g, k) the taps' distinct classes, ascending; ``values`` (k, 4 taps, g) each one's
    logit at each tap; ``seconds`` (4, g) the taps' second-best logits; ``taps`` (g, 4)
    flat coarse indices.
    """
    best = winner = None
    for candidate, at_taps in zip(classes.T, values):  # ascending: a tie keeps the first
        value = _blend(tuple(v[:, None] for v in at_taps), weights)
        if best is None:
            best, winner = value, np.repeat(candidate[:, None], pixels.shape[1], axis=1)
            continue
        take = (value > best).view(np.uint8)
        np.maximum(best, value, out=best)
        winner += take * (candidate[:, None] - winner)  # uint8: candidate where taken
    ids[pixels] = winner
    bound = _blend(tuple(s[:, None] for s in seconds), weights)
    rest = best - bound <= BOUND_MARGIN * (np.abs(bound) + 1)
    if rest.any():  # near the bound: every channel
        planes = logits.reshape(logits.shape[0], -1).T
        near = taps[np.nonzero(rest)[0]]
        blended = _blend(tuple(planes[near[:, t]] for t in range(4)),
                         tuple(np.broadcast_to(w, rest.shape)[rest][:, None] for w in weights))
        ids[pixels[rest]] = blended.argmax(axis=1)


def upsampled_argmax(logits: np.ndarray, padded: tuple[int, int], size: tuple[int, int]
                     ) -> np.ndarray | None:
    """Class ids of ``logits`` upsampled (linear, half-pixel) to ``padded`` and cropped to
    ``size``; None where too many pixels are undecided (:data:`BORDER_LIMIT`).

    The output pixels of a border cell (those whose top-left tap it is) form a block,
    its row span by its column span (:class:`Geometry`; at a scale of 4: 4 x 4 inside,
    more or fewer at the image's edges). Cells of one block kind (size and weights: one
    block of weights for them all, where an axis has few kinds) or else of one block size,
    and of one number of distinct tap classes, are decided together, each cell's tap
    values broadcast over its block.

    Shape: ``logits`` (C, h, w) float32; ``padded`` (H', W'); ``size`` (H, W) <= (H', W');
    returns (H, W) uint8.
    """
    channels, height, width = logits.shape
    grid = geometry((height, width), tuple(padded), tuple(size))
    index, second = top_two(logits)
    ids = index.take(grid.y0, 0).take(grid.x0, 1)
    edge = np.pad(index, ((0, 1), (0, 1)), mode="edge")  # i1 = i0 + 1, clamped
    corner = edge[:-1, :-1]
    disagree = (corner != edge[1:, :-1]) | (corner != edge[:-1, 1:]) | (corner != edge[1:, 1:])
    ci, cj = np.nonzero(disagree)
    block_rows, block_cols = grid.row_count[ci], grid.col_count[cj]
    if int(np.dot(block_rows, block_cols)) > BORDER_LIMIT * ids.size:
        return None
    if not len(ci):
        return ids
    ci1, cj1 = np.minimum(ci + 1, height - 1), np.minimum(cj + 1, width - 1)
    taps = np.stack([ci * width + cj, ci * width + cj1, ci1 * width + cj, ci1 * width + cj1],
                    axis=1)  # (m, 4): X11, X21, X12, X22
    classes, distinct = distinct_classes(index.reshape(-1)[taps])  # (m, 4), (m,)
    # per border cell, each distinct tap class valued at every tap: (4 classes, 4 taps, m)
    values = logits.reshape(-1)[classes.T[:, None, :].astype(np.int64) * (height * width)
                                + taps.T[None, :, :]]
    seconds = second.reshape(-1)[taps].T  # (4, m)
    corners = grid.row_start[ci] * size[1] + grid.col_start[cj]  # each block's first pixel
    shared = grid.shared
    if shared:
        groups = (grid.row_kind[ci] * grid.kinds[1] + grid.col_kind[cj]) * 5 + distinct
    else:
        groups = (block_rows * (grid.col_count.max() + 1) + block_cols) * 5 + distinct
    flat = ids.reshape(-1)
    for group in np.unique(groups[(block_rows > 0) & (block_cols > 0)]):
        cells = np.nonzero(groups == group)[0]
        rows, cols, k = block_rows[cells[0]], block_cols[cells[0]], distinct[cells[0]]
        offsets = (np.arange(rows)[:, None] * size[1] + np.arange(cols)).reshape(-1)
        pixels = corners[cells][:, None] + offsets  # (g, rows * cols)
        _decide_cells(flat, pixels, tuple(w.take(pixels[:1] if shared else pixels)
                                          for w in grid.weights),
                      classes[cells, :k], values[:k, :, cells], seconds[:, cells], logits,
                      taps[cells])
    return ids
