"""Records (from :mod:`geoprep.shards.reader`) -> training samples of torch tensors, and
batches of them.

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
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch

from geoprep.errors import GeoprepError
from geoprep.geometry.intrinsics import resized_intrinsics
from geoprep.shards.codec import decode_image, decode_mask, resize_mask
from geoprep.shards.schema import Codec, Mode, fields_required_by

DepthLayout = Literal["dense", "sparse"]
DEPTH_SCALE = 256.0
"""Stored depth units per metre (KITTI depth PNG convention)."""
IDENTITY = ("date", "drive", "frame", "side", "split")
SPARSE_KEYS = ("depth_index", "depth_value")
PAD_VALUES = {"mask": 255}
"""Fill of padded pixels per key (0 for every other per-pixel field)."""


def image_tensor(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 (any strides) -> contiguous (3, H, W) uint8 tensor (one copy)."""
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))


def dense_depth(index: np.ndarray, value: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(Hd, Wd) float32 metres from row-major ``index`` (M,) and depth * 256 ``value``
    (M,) at ``size`` (Wd, Hd); 0 where there is no measurement."""
    width, height = size
    depth = np.zeros(width * height, np.float32)
    depth[index] = value.astype(np.float32) / DEPTH_SCALE
    return depth.reshape(height, width)


def _present(record: dict[str, Any], name: str, mode: Mode, where: str) -> Any:
    if record[name] is None:
        raise GeoprepError(f"record field {name!r} is null but mode {mode} needs it", where)
    return record[name]


def decode_sample(record: dict[str, Any], codec: Codec, mode: Mode,
                  depth: DepthLayout = "dense", resize_to: tuple[int, int] | None = None
                  ) -> dict[str, Any]:
    """A training sample (see the module docstring) from one record of a shard with
    ``codec`` and ``mode``; images, mask and K resized to ``resize_to`` (W', H') where the
    record is stored at another size.

    Raises:
        GeoprepError: undecodable image or mask, a size other than the record's, or a
            null field the mode needs (names the sample).
    """
    where = f"{record['drive']} frame {record['frame']} side {record['side']}"
    size = tuple(record["image_size"])
    target = tuple(resize_to) if resize_to is not None and tuple(resize_to) != size else None
    out: dict[str, Any] = {name: record[name] for name in IDENTITY}
    for name in sorted(fields_required_by(mode)):
        data = _present(record, name, mode, where)["bytes"]
        out[name] = image_tensor(decode_image(data, codec, size, where, target))
    mask = decode_mask(record["mask"]["bytes"], size, where)
    out["mask"] = torch.from_numpy(mask if target is None else resize_mask(mask, target))
    names = ("K", "gravity_cam") + (("T_prev_cur", "T_next_cur") if mode != "stereo" else ())
    out.update({name: torch.from_numpy(np.asarray(_present(record, name, mode, where),
                                                   np.float32)) for name in names})
    if target is not None:
        K = resized_intrinsics(out["K"].numpy(), size, target)
        out["K"] = torch.from_numpy(K.astype(np.float32))
    out["baseline_m"] = record["baseline_m"]
    out["image_size"] = torch.tensor(target or size, dtype=torch.int64)
    out["depth_size"] = torch.tensor(record["depth_size"], dtype=torch.int64)
    index, value = record["depth_index"], record["depth_value"]
    if depth == "dense":
        out["depth"] = torch.from_numpy(dense_depth(index, value, record["depth_size"]))
    else:
        out["depth_index"] = torch.from_numpy(index.astype(np.int64))
        out["depth_value"] = torch.from_numpy(value.astype(np.float32) / np.float32(DEPTH_SCALE))
    return out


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


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A batch of B samples: tensors stacked to (B, ...) (per-pixel fields of different
    sizes padded, see the module docstring), ``frame`` (B,) int64, ``baseline_m`` (B,)
    float32; strings and sparse depth stay lists of length B.

    Stacks with numpy (the tensors share its memory): ``torch.stack`` of a few MB took
    3 ms on one thread and 35 ms on two busy cores against 0.8 ms for ``np.stack``."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if key in SPARSE_KEYS or isinstance(values[0], str):
            out[key] = values
        elif isinstance(values[0], torch.Tensor):
            out[key] = torch.from_numpy(pad_stack([v.numpy() for v in values],
                                                  PAD_VALUES.get(key, 0)))
        else:
            out[key] = torch.tensor(values, dtype=torch.float32 if key == "baseline_m"
                                    else torch.int64)
    return out
