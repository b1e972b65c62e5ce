"""Image -> model input: colour order, scaling, mean/std, padding (pure functions)."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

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
    """(N, H, W, 3) uint8 BGR images (OpenCV order) -> (N, 3, H, W) float32 model input.

    ``(pixel * scale - mean) / std`` per channel in the model's order, computed as one
    256-entry lookup table per channel (exactly that float32 arithmetic, and no
    (N, H, W, 3) broadcasting, which numpy runs slowly).
    """
    images_bgr = np.asarray(images_bgr)
    if images_bgr.ndim != 4 or images_bgr.shape[3] != 3 or images_bgr.dtype != np.uint8:
        raise ValueError(f"images must be (N, H, W, 3) uint8, got {images_bgr.shape} "
                         f"{images_bgr.dtype}")
    source = (2, 1, 0) if prep.color_order == "RGB" else (0, 1, 2)
    levels = np.arange(256, dtype=np.float32) * np.float32(prep.scale)
    n, h, w, _ = images_bgr.shape
    out = np.empty((n, 3, h, w), dtype=np.float32)
    for channel, (src, mean, std) in enumerate(zip(source, prep.mean, prep.std)):
        lut = (levels - np.float32(mean)) / np.float32(std)
        out[:, channel] = lut[images_bgr[..., src]]
    return out


def pad_to_multiple(batch: np.ndarray, multiple: int) -> np.ndarray:
    """Pad (N, C, H, W) bottom/right by edge replication up to multiples of ``multiple``."""
    h, w = batch.shape[2:]
    ph, pw = -h % multiple, -w % multiple
    if ph == 0 and pw == 0:
        return batch
    return np.pad(batch, ((0, 0), (0, 0), (0, ph), (0, pw)), mode="edge")
