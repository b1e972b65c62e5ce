"""Category maps (``schemas/category_maps.json``): model class ids -> paper categories."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.schemas import load_schema

VOID = 255


@dataclass(frozen=True)
class CategoryMap:
    """One map.

    Attributes:
        name: its key in the schema. categories: category names; a mask pixel holds the
        index. class_names: model class names by id. lut: (256,) uint8 class id ->
        category index, ``VOID`` for unmapped ids. horizontal, vertical: the categories
        SIGL regularises by default with L_HP / L_VP; sigl_weights: the window form's
        default per-category weights (others 1).
    """

    name: str
    categories: tuple[str, ...]
    class_names: tuple[str, ...]
    lut: np.ndarray
    horizontal: tuple[str, ...] = ()
    vertical: tuple[str, ...] = ()
    sigl_weights: tuple[tuple[str, float], ...] = ()

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def to_categories(self, classes: np.ndarray) -> np.ndarray:
        """(..., H, W) class ids -> uint8 category ids of that shape (``VOID`` = 255).
        A (H, W) uint8 frame goes through ``cv2.LUT`` (the bytes of ``lut[classes]``,
        ~8x faster)."""
        if classes.ndim == 2 and classes.dtype == np.uint8:
            return cv2.LUT(classes, self.lut)
        return self.lut[classes]


def map_names() -> list[str]:
    """The names of the category maps in the schema."""
    return sorted(load_schema("category_maps")["maps"])


@cache
def category_map(name: str) -> CategoryMap:
    """Load the map ``name`` from ``schemas/category_maps.json``.

    Raises:
        GeoprepError: no such map, or a map whose class ids are not 0..C-1.
    """
    maps = load_schema("category_maps")["maps"]
    if name not in maps:
        raise GeoprepError(f"unknown category map {name!r}; choose one of {', '.join(sorted(maps))}")
    entry = maps[name]
    categories = tuple(entry["categories"])
    classes = entry["classes"]
    if [c["id"] for c in classes] != list(range(len(classes))):
        raise GeoprepError(f"category map {name!r}: class ids must be 0..{len(classes) - 1}")
    lut = np.full(256, VOID, dtype=np.uint8)
    for c in classes:
        if c["category"] is not None:
            lut[c["id"]] = categories.index(c["category"])
    lut.setflags(write=False)
    sigl = entry.get("sigl", {})
    horizontal, vertical = tuple(sigl.get("horizontal", ())), tuple(sigl.get("vertical", ()))
    weights = tuple(sorted((str(k), float(v)) for k, v in sigl.get("weights", {}).items()))
    unknown = sorted(set(horizontal + vertical + tuple(k for k, _ in weights)) - set(categories))
    if unknown:
        raise GeoprepError(f"category map {name!r}: SIGL defaults name unknown categories {unknown}")
    return CategoryMap(name=name, categories=categories,
                       class_names=tuple(c["name"] for c in classes), lut=lut,
                       horizontal=horizontal, vertical=vertical, sigl_weights=weights)
