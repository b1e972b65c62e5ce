"""Image -> model input: colour order, scaling, mean/std, padding (pure functions)."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.schemas import load_schema

METADATA_PREFIX = "geoprep."


@dataclass(frozen=True)
class Preprocess:
    """How a model wants its input (``schemas/segmentation_model.json``).

    Attributes:
        color_order: ``RGB`` or ``BGR``. scale: pixels are multiplied by this first.
        mean, std: (3,) per channel, in the model's channel order, after scaling.
        category_map: name in ``schemas/category_maps.json``.
        pad_multiple: dynamic-size models get H, W padded up to a multiple of this.
        output: ``logits`` or ``probabilities``.
    """

    color_order: str = "RGB"
    scale: float = 1 / 255
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    category_map: str = "cityscapes19"
    pad_multiple: int = 8
    output: str = "logits"

    def __post_init__(self) -> None:
        if self.color_order not in ("RGB", "BGR"):
            raise GeoprepError(f"color_order must be RGB or BGR, got {self.color_order!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise GeoprepError(f"mean and std need 3 values (std > 0), got {self.mean}, "
                               f"{self.std}")
        if self.pad_multiple < 1:
            raise GeoprepError(f"pad_multiple must be >= 1, got {self.pad_multiple}")
        if self.output not in ("logits", "probabilities"):
            raise GeoprepError(f"output must be logits or probabilities, got {self.output!r}")

    @classmethod
    def resolve(cls, metadata: dict[str, str], overrides: dict[str, Any]) -> Preprocess:
        """Defaults, then the model's ``geoprep.*`` metadata, then explicit ``overrides``.

        Raises:
            GeoprepError: a metadata value that is not JSON or not valid.
        """
        known = {k["name"] for k in load_schema("segmentation_model")["keys"]}
        values: dict[str, Any] = {}
        for key, text in metadata.items():
            name = key.removeprefix(METADATA_PREFIX)
            if key.startswith(METADATA_PREFIX) and name in known:
                try:
                    values[name] = json.loads(text)
                except json.JSONDecodeError:
                    raise GeoprepError(f"model metadata {key!r} is not JSON: {text[:40]!r}") \
                        from None
        values.update({k: v for k, v in overrides.items() if v is not None})
        for name in ("mean", "std"):
            if name in values:
                values[name] = tuple(float(v) for v in values[name])
        return replace(cls(), **values)


def to_input(images_bgr: np.ndarray, prep: Preprocess) -> np.ndarray:
    """(N, H, W, 3) uint8 BGR images (OpenCV order) -> (N, 3, H, W) float32 model input
    (:func:`frame_to_input` of each)."""
    images_bgr = np.asarray(images_bgr)
    if images_bgr.ndim != 4 or images_bgr.shape[3] != 3 or images_bgr.dtype != np.uint8:
        raise ValueError(f"images must be (N, H, W, 3) uint8, got {images_bgr.shape} "
                         f"{images_bgr.dtype}")
    n, h, w, _ = images_bgr.shape
    out = np.empty((n, 3, h, w), dtype=np.float32)
    for image, frame in zip(images_bgr, out):
        frame_to_input(image, prep, out=frame)
    return out


def padded_size(size: tuple[int, int], multiple: int) -> tuple[int, int]:
    """(H, W) rounded up to multiples of ``multiple``: what :func:`pad_to_multiple` gives."""
    return size[0] + -size[0] % multiple, size[1] + -size[1] % multiple


def frame_to_input(image: np.ndarray, prep: Preprocess, multiple: int = 1,
                   out: np.ndarray | None = None, image_order: str = "BGR") -> np.ndarray:
    """(H, W, 3) uint8 image, channels in ``image_order`` (BGR: OpenCV's; RGB: the PNG's)
    -> (3, H', W') float32 model input, padded bottom/right by edge replication to
    multiples of ``multiple`` (as :func:`pad_to_multiple`, which commutes with the
    per-pixel mapping, so the uint8 image is padded), written into ``out`` where given
    (C-contiguous, e.g. one frame of a batch).

    ``(pixel * scale - mean) / std`` per channel in the model's order, computed as one
    256-entry float32 lookup table per channel (exactly that float32 arithmetic) applied
    by ``cv2.LUT`` to each colour plane.
    """
    height, width = padded_size(image.shape[:2], multiple)
    if (height, width) != image.shape[:2]:
        image = cv2.copyMakeBorder(image, 0, height - image.shape[0], 0,
                                   width - image.shape[1], cv2.BORDER_REPLICATE)
    if out is None:
        out = np.empty((3, height, width), dtype=np.float32)
    elif out.shape != (3, height, width) or out.dtype != np.float32 \
            or not out.flags.c_contiguous:  # cv2 would write elsewhere
        raise ValueError(f"out must be C-contiguous (3, {height}, {width}) float32, got "
                         f"{out.shape} {out.dtype}")
    planes = cv2.split(image)
    for channel, table in enumerate(_tables(prep)):
        source = channel if prep.color_order == image_order else 2 - channel
        cv2.LUT(planes[source], table, dst=out[channel])
    return out


@cache
def _tables(prep: Preprocess) -> tuple[np.ndarray, ...]:
    """(256,) float32 lookup tables of :func:`frame_to_input`, one per model channel."""
    levels = np.arange(256, dtype=np.float32) * np.float32(prep.scale)
    tables = tuple((levels - np.float32(mean)) / np.float32(std)
                   for mean, std in zip(prep.mean, prep.std))
    for table in tables:
        table.setflags(write=False)
    return tables


def pad_to_multiple(batch: np.ndarray, multiple: int) -> np.ndarray:
    """Pad (N, C, H, W) bottom/right by edge replication up to multiples of ``multiple``."""
    h, w = batch.shape[2:]
    ph, pw = -h % multiple, -w % multiple
    if ph == 0 and pw == 0:
        return batch
    return np.pad(batch, ((0, 0), (0, 0), (0, ph), (0, pw)), mode="edge")
