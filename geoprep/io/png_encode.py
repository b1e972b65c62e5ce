"""Encoding 8-bit PNGs as KITTI's camera PNGs are written: every row Sub-filtered,
deflated (libdeflate, ``imagecodecs.deflate_encode``) into one IDAT chunk.

A Sub row is each byte less the one ``channels`` before it (one NumPy subtraction), and
decodes by a prefix sum (:func:`geoprep.io.png_decode.decode_png`'s fast path). On a
1242x375 synthetic frame this writes ~2% smaller files than OpenCV's encoder at
compression 1 (libpng's adaptive filters, mostly Paeth rows) in ~0.3 of its CPU, and
they decode in ~0.35 of the time (``benchmarks/bench_png_decode.py``). The bytes depend on
the pixels and libdeflate's version only.
"""

from __future__ import annotations

import struct

import numpy as np
from imagecodecs import deflate_encode
from isal.isal_zlib import crc32

from geoprep.io.png_check import SIGNATURE

LEVEL = 2
"""libdeflate's compression level: past 2 files shrink by ~1% a level for ~15% more time."""
SUB = 1
"""PNG's Sub filter type."""
COLOUR_TYPES = {1: 0, 3: 2}
"""Channels -> PNG colour type (grey, RGB)."""


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc32(kind + body))


def encode_png(image: np.ndarray, level: int = LEVEL) -> bytes:
    """The PNG file of an 8-bit image, every row Sub-filtered.

    Shape: ``image`` (H, W) grey or (H, W, 3) RGB (the PNG's channel order, not
    OpenCV's BGR) uint8, H and W >= 1.
    """
    channels = 1 if image.ndim == 2 else image.shape[-1]
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or channels not in COLOUR_TYPES \
            or 0 in image.shape:
        raise ValueError(f"encode_png takes (H, W) or (H, W, 3) uint8, got {image.shape} "
                         f"{image.dtype}")
    height, width = image.shape[:2]
    rows = np.ascontiguousarray(image).reshape(height, width * channels)
    filtered = np.empty((height, width * channels + 1), np.uint8)
    filtered[:, 0] = SUB
    filtered[:, 1:channels + 1] = rows[:, :channels]
    np.subtract(rows[:, channels:], rows[:, :-channels], out=filtered[:, channels + 1:])
    header = struct.pack(">IIBBBBB", width, height, 8, COLOUR_TYPES[channels], 0, 0, 0)
    return b"".join((SIGNATURE, _chunk(b"IHDR", header),
                     _chunk(b"IDAT", deflate_encode(filtered, level=level)), _chunk(b"IEND", b"")))
