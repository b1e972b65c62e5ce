"""Records or block rows (from :mod:`geoprep.shards.reader`) -> batches of torch tensors
(:func:`decode_batch`), or one training sample (:func:`decode_sample`).

A sample holds, for a shard of image size (W, H) and depth size (Wd, Hd):

- ``image`` and, as the shard's mode fills them, ``image_stereo`` (stereo, both),
  ``image_prev``, ``image_next`` (mono, both): (3, H, W) uint8 RGB;
- ``mask``: (H, W) uint8 category ids (255 void);
- ``K``: (3, 3) float32 for (W, H); ``gravity_cam``: (3,) float32, rectified camera
  frame (x right, y down, z forward); ``T_prev_cur``, ``T_next_cur`` (mono, both):
  (4, 4) float32 mapping current-camera points into the neighbour's camera frame;
  ``baseline_m``: float;
- depth ``dense``: ``depth`` (Hd, Wd) float32 metres, 0 = no measurement; ``sparse``:
  ``depth_index`` (M,) int64 row-major indices into (Hd, Wd) and ``depth_value`` (M,)
  float32 metres;
- ``depth_size``, ``image_size``: (2,) int64 (width, height);
- identity: ``date``, ``drive``, ``side``, ``split`` (str), ``frame`` (int).

With ``resize_to`` (W', H') a record stored at another size is resized as it is decoded
(in the DataLoader workers): images with ``cv2.INTER_AREA``, the mask by nearest
neighbour, K by the pixel-centre rule (:func:`~geoprep.geometry.intrinsics.resized_intrinsics`)
- the same functions ``build-shards --resize`` uses, so both give the same sample;
``image_size`` is then (W', H'). Depth always stays at its native size.

Batches (:func:`collate`) of samples of different sizes - KITTI's five recording days
have five image sizes - are padded: each per-pixel field is placed at the top left of a
(B, ..., H_max, W_max) tensor of the batch's largest size, the rest filled with "nothing
there" (0 for images and depth, 255 = void for masks). ``image_size`` and ``depth_size``
give each sample's own extent, so ``depth[i, :depth_size[i, 1], :depth_size[i, 0]]`` is
sample i's native map (and depth > 0 its validity mask, padding included).

A batch is decoded straight into its (B, ...) tensors: each image is decoded (raw: a view
of the read buffer) and written channels-first into its slot, each depth map scattered
into its slot of a zeroed buffer; nothing is decoded per sample and then stacked. In a
DataLoader worker those tensors are allocated in shared memory, as the DataLoader's own
collate does, so the batch crosses to the main process without a copy.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from math import prod
from typing import Any, Literal

import cv2
import numpy as np
import torch
from torch.utils.data import get_worker_info

from geoprep.errors import GeoprepError
from geoprep.geometry.intrinsics import resized_intrinsics
from geoprep.shards.codec import decode_image, decode_mask, resize_mask
from geoprep.shards.schema import Codec, Mode, fields_required_by

DepthLayout = Literal["dense", "sparse"]
DEPTH_SCALE = 256.0
"""Stored depth units per metre (KITTI depth PNG convention)."""
IDENTITY = ("date", "drive", "frame", "side", "split")
SPARSE_KEYS = ("depth_index", "depth_value")
MASK_PAD = 255
"""Fill of padded mask pixels (void); 0 for every other per-pixel field."""
POSE_FIELDS = ("T_prev_cur", "T_next_cur")


def batch_fields(mode: Mode) -> tuple[str, ...]:
    """The record fields :func:`decode_batch` reads for ``mode`` (the columns a reader
    needs to fetch: no paths, no ``scan_path``, only the views' images)."""
    return (IDENTITY + tuple(sorted(fields_required_by(mode))) + ("mask", "image_size",
            "depth_size", "K", "gravity_cam", "baseline_m", "depth_index", "depth_value")
            + (POSE_FIELDS if mode != "stereo" else ()))


NUMPY_DTYPES = {torch.uint8: np.uint8, torch.float32: np.float32}


def _allocate(shape: Sequence[int], dtype: torch.dtype, fill: int | None) -> torch.Tensor:
    """A tensor for a batch, filled with ``fill`` unless None: inside a DataLoader worker
    in shared memory, as the DataLoader's collate allocates it (sent to the main process
    without a copy); else ordinary memory.

    A zero fill writes nothing where the pages come zeroed: numpy's ``zeros`` (calloc),
    and a new shared memory object (``_new_shared`` creates and truncates one, which POSIX
    zero-fills). Zeroing a batch of dense KITTI depth maps (15 MB) page by page cost ~1 ms
    a sample."""
    shape = tuple(shape)
    if get_worker_info() is None:
        if fill == 0:
            return torch.from_numpy(np.zeros(shape, NUMPY_DTYPES[dtype]))
        out = torch.empty(shape, dtype=dtype)
    else:
        storage = torch.UntypedStorage._new_shared(prod(shape) * dtype.itemsize)
        out = torch.empty(0, dtype=dtype).set_(storage, 0, shape)
        if fill == 0:
            return out
    return out if fill is None else out.fill_(fill)


def _planar(rgb: np.ndarray, out: np.ndarray) -> None:
    """Write an (h, w, 3) uint8 image channels-first into ``out`` (3, >= h, >= w) at the
    top left. Deinterleaved in one pass by ``cv2.split`` into the planes where they are
    contiguous (~3x numpy's strided copy, ~3x three ``extractChannel`` passes)."""
    height, width = rgb.shape[:2]
    if out.shape[1:] == (height, width) and rgb.flags.c_contiguous and out.flags.c_contiguous:
        planes = [out[0], out[1], out[2]]
        written = cv2.split(rgb, planes)
        if all(a.ctypes.data == b.ctypes.data for a, b in zip(written, planes)):
            return  # OpenCV wrote into the planes (it would allocate others on a mismatch)
    out[:, :height, :width] = rgb.transpose(2, 0, 1)


def _scatter_depth(out: np.ndarray, index: np.ndarray, value: np.ndarray) -> None:
    """Depth * 256 ``value`` (M,) at row-major ``index`` (M,) of a (Hd, Wd) map, written
    in metres into a zeroed ``out`` (>= Hd, >= Wd) at the top left (``out`` is (Hd,
    Wd) unless padded)."""
    metres = value.astype(np.float32) / DEPTH_SCALE
    if out.flags.c_contiguous:
        out.reshape(-1)[index] = metres
    else:
        out[np.divmod(index, out.shape[1])] = metres


def pad_stack(arrays: Sequence[np.ndarray], fill: int | float = 0) -> np.ndarray:
    """(B, ...) stack of arrays of one rank and dtype: ``np.stack`` when their shapes
    agree, else each at the top left of the largest extent on every axis, ``fill``
    elsewhere."""
    shapes = {a.shape for a in arrays}
    if len(shapes) == 1:
        return np.stack(arrays)
    out = np.full((len(arrays), *np.max(list(shapes), axis=0)), fill, arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[(i, *(slice(0, n) for n in a.shape))] = a
    return out


def sample_name(row: Mapping[str, Any]) -> str:
    """How errors name a record: ``<drive> frame <n> side <l|r>``."""
    return f"{row['drive']} frame {row['frame']} side {row['side']}"


def _present(row: Mapping[str, Any], name: str, mode: Mode) -> Any:
    if row[name] is None:
        raise GeoprepError(f"record field {name!r} is null but mode {mode} needs it",
                           sample_name(row))
    return row[name]


class _Slots:
    """A (count, *lead, H, W) batch tensor written a sample at a time at the top left of
    its slot, (H, W) the largest extent so far, so that samples are decoded as they
    arrive. Pads are ``fill``: a buffer whose samples so far all had one extent is left
    unfilled (each sample overwrites its slot) unless ``filled``; at the first sample of
    another extent it is re-allocated filled, the samples before copied into it (as
    when it grows)."""

    def __init__(self, count: int, lead: tuple[int, ...], dtype: torch.dtype, fill: int,
                 filled: bool):
        self.count, self.lead, self.dtype, self.fill, self.filled = count, lead, dtype, fill, filled
        self.tensor: torch.Tensor | None = None

    def slot(self, i: int, height: int, width: int) -> np.ndarray:
        """Sample ``i``'s (*lead, >= height, >= width) slot, the pads around
        (height, width) filled if the batch is padded."""
        if self.tensor is None:
            self.tensor = _allocate((self.count, *self.lead, height, width), self.dtype,
                                    self.fill if self.filled else None)
        else:
            tall, wide = self.tensor.shape[-2:]
            if (height, width) != (tall, wide) and (not self.filled or height > tall
                                                    or width > wide):
                grown = _allocate((self.count, *self.lead, max(tall, height), max(wide, width)),
                                  self.dtype, self.fill)
                grown.numpy()[:i, ..., :tall, :wide] = self.tensor.numpy()[:i]
                self.tensor, self.filled = grown, True
        return self.tensor.numpy()[i]


def decode_batch(rows: Iterable[Mapping[str, Any]], codec: Codec, mode: Mode,
                 depth: DepthLayout = "dense", resize_to: tuple[int, int] | None = None,
                 count: int | None = None) -> dict[str, Any]:
    """A batch of B samples (see the module docstring) from B records or block rows of a
    shard with ``codec`` and ``mode``; images, mask and K resized to ``resize_to`` (W',
    H') where a row is stored at another size. ``rows`` may be an iterator of ``count``
    rows: each is decoded as it comes (while the next is still being read).

    Returns:
        ``date``, ``drive``, ``side``, ``split``: lists of B str; ``frame`` (B,) int64;
        per view ``image*`` (B, 3, H, W) uint8; ``mask`` (B, H, W) uint8; ``K`` (B, 3, 3),
        ``gravity_cam`` (B, 3), ``T_prev_cur``, ``T_next_cur`` (B, 4, 4) (mono, both)
        float32; ``baseline_m`` (B,) float32; ``image_size``, ``depth_size`` (B, 2)
        int64; ``depth`` (B, Hd, Wd) float32, or ``depth_index`` / ``depth_value``:
        lists of B (M_i,) int64 / float32 tensors.

    Raises:
        GeoprepError: undecodable image or mask, a size other than the row's, or a null
            field the mode needs (names the sample).
    """
    if count is None:
        rows = list(rows)
        count = len(rows)
    wanted = None if resize_to is None else (int(resize_to[0]), int(resize_to[1]))
    views = sorted(fields_required_by(mode))
    images = {name: _Slots(count, (3,), torch.uint8, 0, False) for name in views}
    masks = _Slots(count, (), torch.uint8, MASK_PAD, False)
    maps = _Slots(count, (), torch.float32, 0, True)
    seen: list[Mapping[str, Any]] = []
    sizes, depth_sizes, small = [], [], {name: [] for name in ("K", "gravity_cam") + (
        POSE_FIELDS if mode != "stereo" else ())}
    for i, row in enumerate(rows):
        seen.append(row)
        stored = tuple(row["image_size"])
        target = None if wanted is None or wanted == stored else wanted
        width, height = size = target or stored
        sizes.append(size)
        where = sample_name(row)
        for name in views:
            rgb = decode_image(_present(row, name, mode)["bytes"], codec, stored, where, target)
            _planar(rgb, images[name].slot(i, height, width))
        mask = decode_mask(row["mask"]["bytes"], stored, where)
        mask = mask if target is None else resize_mask(mask, target)
        masks.slot(i, height, width)[:height, :width] = mask
        for name in small:
            small[name].append(np.asarray(_present(row, name, mode), np.float32))
        if target is not None:
            small["K"][i] = resized_intrinsics(small["K"][i], stored, target).astype(np.float32)
        depth_sizes.append(depth_size := tuple(row["depth_size"]))
        if depth == "dense":
            w, h = depth_size
            _scatter_depth(maps.slot(i, h, w)[:h, :w], row["depth_index"], row["depth_value"])
    if len(seen) != count:
        raise GeoprepError(f"a batch of {count} got {len(seen)} rows")
    out: dict[str, Any] = {name: [r[name] for r in seen] for name in IDENTITY}
    out["frame"] = torch.tensor(out["frame"], dtype=torch.int64)
    out.update({name: images[name].tensor for name in views})
    out["mask"] = masks.tensor
    out.update({name: torch.from_numpy(np.stack(values)) for name, values in small.items()})
    out["baseline_m"] = torch.tensor([r["baseline_m"] for r in seen], dtype=torch.float32)
    out["image_size"] = torch.tensor(sizes, dtype=torch.int64)
    out["depth_size"] = torch.tensor(depth_sizes, dtype=torch.int64)
    if depth == "dense":
        out["depth"] = maps.tensor
    else:
        out["depth_index"] = [torch.from_numpy(r["depth_index"].astype(np.int64)) for r in seen]
        out["depth_value"] = [torch.from_numpy(r["depth_value"].astype(np.float32)
                                               / np.float32(DEPTH_SCALE)) for r in seen]
    return out


def decode_sample(record: Mapping[str, Any], codec: Codec, mode: Mode,
                  depth: DepthLayout = "dense", resize_to: tuple[int, int] | None = None
                  ) -> dict[str, Any]:
    """One training sample (see the module docstring) from one record: the batch of one
    of :func:`decode_batch` without its batch axis (``frame`` int and ``baseline_m``
    float as in the record).

    Raises:
        GeoprepError: as :func:`decode_batch`.
    """
    batch = decode_batch([record], codec, mode, depth, resize_to)
    return {key: record[key] if key in ("frame", "baseline_m") else value[0]
            for key, value in batch.items()}
