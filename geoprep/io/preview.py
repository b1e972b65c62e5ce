"""Preview images a person can look at: lines drawn over KITTI frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_bytes


def read_color_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR image (OpenCV order); raises naming the file if unreadable."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise GeoprepError("image missing or not a readable PNG", path)
    return image


def draw_segment(image: np.ndarray, ends: tuple[tuple[float, float], tuple[float, float]],
                 color: tuple[int, int, int], thickness: int = 2) -> None:
    """Draw an anti-aliased segment between two (u, v) pixel points, in place."""
    (u0, v0), (u1, v1) = ends
    shift = 4
    scale = 1 << shift
    cv2.line(image, (round(u0 * scale), round(v0 * scale)), (round(u1 * scale), round(v1 * scale)),
             color, thickness, cv2.LINE_AA, shift)


def draw_caption(image: np.ndarray, lines: list[str]) -> None:
    """Write text lines in the top-left corner, white on a dark box, in place."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    width = max(cv2.getTextSize(t, font, scale, 1)[0][0] for t in lines) + 12
    box = image[: 18 * len(lines) + 8, :width]
    box[:] = (box * 0.35).astype(image.dtype)
    for i, text in enumerate(lines):
        cv2.putText(image, text, (6, 18 + 18 * i), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def write_png(path: Path, image: np.ndarray) -> None:
    """Encode ``image`` as PNG and write it atomically."""
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise GeoprepError("PNG encoding failed", path)
    atomic_write_bytes(path, data.tobytes())
