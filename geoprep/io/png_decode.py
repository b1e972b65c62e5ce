"""Decoding 8-bit PNGs, fast where every row is Sub- or un-filtered (KITTI's camera
images and geoprep's synthetic ones are Sub-filtered throughout).

There the pixels are the inflated rows' prefix sums along each row, per channel (PNG's
Sub filter: ``x[i] = f[i] + x[i - channels]`` mod 256), so libdeflate's inflate
(``imagecodecs.deflate_decode``: about half zlib's time) and one NumPy ``cumsum`` give
libpng's pixels in ~0.6 of its CPU (``benchmarks/bench_png_decode.py``). Any other PNG
(Up, Average or Paeth rows, 16-bit, palette, alpha, transparency, interlace) goes to
libpng (``imagecodecs.png_decode``). Both release the GIL, so decode threads run in
parallel.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
from imagecodecs import DeflateError, PngError, deflate_decode, png_decode

_HEAD = struct.Struct(">I4s").unpack_from  # a chunk's length and type
_IHDR = struct.Struct(">IIBBBBB").unpack_from  # width, height, depth, colour, -, -, interlace
FAST_CHANNELS = {0: 1, 2: 3}
"""PNG colour types of the fast path (grey, RGB) -> channels."""
SUB_OR_NONE = 1
"""Largest filter type the fast path takes: 0 (None) and 1 (Sub)."""
PROBE_ROWS = 8
"""Rows inflated first (zlib, ~0.1 ms) to send a file with other filters straight to
libpng, so that it is inflated once."""


class PngDataError(ValueError):
    """The PNG's image data does not inflate, or inflates to the wrong size."""


def decode_png(data: bytes) -> np.ndarray:
    """The pixels of a structurally valid PNG file (:func:`geoprep.io.png_check.check_png`
    passed), as ``imagecodecs.png_decode`` gives them.

    Shape: returns (H, W, 3) uint8 RGB for an 8-bit RGB file, (H, W) for 8-bit grey;
    other files as ``png_decode`` returns them.

    Raises:
        PngDataError: the image data is corrupt.
    """
    width, height, depth, colour, _, _, interlace = _IHDR(data, 16)
    channels = FAST_CHANNELS.get(colour)
    idat = None if channels is None or depth != 8 or interlace else _image_data(data)
    if idat is None:
        return _libpng(data)
    stride = width * channels + 1
    if not _sub_or_none(idat, stride, min(height, PROBE_ROWS)):
        return _libpng(data)
    try:
        rows = deflate_decode(idat, out=height * stride)
    except DeflateError as exc:
        raise PngDataError(str(exc)) from None
    if len(rows) != height * stride:
        raise PngDataError(f"image data inflates to {len(rows)} bytes, {height * stride} expected")
    rows = np.frombuffer(rows, np.uint8).reshape(height, stride)
    filters = rows[:, 0]
    if filters.max(initial=0) > SUB_OR_NONE:  # past the probed rows: inflated twice
        return _libpng(data)
    shape = (height, width, channels) if channels > 1 else (height, width)
    filtered = rows[:, 1:].reshape(height, width, channels)
    pixels = np.cumsum(filtered, axis=1, dtype=np.uint8)
    unfiltered = filters == 0
    if unfiltered.any():
        pixels[unfiltered] = filtered[unfiltered]
    return pixels.reshape(shape)


def _image_data(data: bytes) -> bytes | None:
    """The concatenated IDAT chunks of ``data``, or None if it has a chunk (PLTE, tRNS)
    that changes how libpng would map the samples."""
    view, size, pos, parts = memoryview(data), len(data), 8, []
    while pos + 8 <= size:
        length, kind = _HEAD(data, pos)
        if kind == b"IDAT":
            parts.append(view[pos + 8:pos + 8 + length])
        elif kind in (b"PLTE", b"tRNS"):
            return None
        elif kind == b"IEND":
            break
        pos += 12 + length
    return b"".join(parts)


def _sub_or_none(idat: bytes, stride: int, rows: int) -> bool:
    """Whether the first ``rows`` rows of the image data are Sub- or un-filtered (False
    where they do not inflate: libpng then names the fault)."""
    try:
        head = zlib.decompressobj().decompress(idat, rows * stride)
    except zlib.error:
        return False
    return len(head) == rows * stride and max(head[::stride], default=0) <= SUB_OR_NONE


def _libpng(data: bytes) -> np.ndarray:
    try:
        return png_decode(data)
    except PngError as exc:
        raise PngDataError(str(exc)) from None
