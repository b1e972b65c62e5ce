"""KITTI depth PNGs: uint16, value = round(depth * 256), 0 = no measurement."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.png_check import check_png

SCALE = 256.0
MAX_DEPTH = 65535 / SCALE
"""Largest depth a KITTI depth PNG can hold (255.996 m)."""


def depth_to_uint16(depth: np.ndarray) -> np.ndarray:
    """Float metres -> uint16 KITTI units of the same shape, e.g. (H, W) or (P,) (round
    half up; clipped)."""
    scaled = np.floor(np.asarray(depth, dtype=np.float64) * SCALE + 0.5)
    return np.clip(scaled, 0, 65535).astype(np.uint16)


def encode_depth_png(depth: np.ndarray) -> bytes:
    """PNG bytes of a (H, W) float depth map in KITTI's convention."""
    ok, data = cv2.imencode(".png", depth_to_uint16(depth))
    if not ok:
        raise GeoprepError("PNG encoding of a depth map failed")
    return data.tobytes()


def read_depth_units(path: str | Path) -> np.ndarray:
    """(H, W) uint16 KITTI units (depth * 256, 0 = no measurement) of a depth PNG.

    Raises:
        GeoprepError: missing, unreadable, corrupt (structure and CRCs are checked before
            decoding, so that libpng prints nothing), or not a 16-bit single-channel PNG.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise GeoprepError(f"depth PNG missing or unreadable ({exc.strerror})", path) from None
    check_png(data, path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise GeoprepError("depth PNG not decodable", path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise GeoprepError(f"not a KITTI depth PNG (uint16, one channel): got {image.dtype} "
                           f"with shape {image.shape}", path)
    return image


def read_depth_png(path: str | Path) -> np.ndarray:
    """(H, W) float32 metres from a KITTI depth PNG (0 = no measurement).

    Raises:
        GeoprepError: as :func:`read_depth_units`.
    """
    return read_depth_units(path).astype(np.float32) / np.float32(SCALE)
