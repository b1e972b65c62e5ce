"""Decoding 8-bit PNGs, fast where every row is Sub- or un-filtered (KITTI's camera
images are Sub-filtered throughout).

There the pixels are the inflated rows' prefix sums along each row, per channel (PNG's
Sub filter: ``x[i] = f[i] + x[i - channels]`` mod 256), so libdeflate's inflate
(``imagecodecs.deflate_decode``: about half zlib's time) and one uint8 prefix sum
(``imagecodecs.delta_decode``: 3/4 of a NumPy ``cumsum``'s time) give
libpng's pixels in ~0.65 of its CPU (``benchmarks/bench_png_decode.py``); ``geoprep
synth`` writes such files (:mod:`geoprep.io.png_encode`). Any other PNG (Up, Average or
Paeth rows, as OpenCV writes; 16-bit, palette, alpha, transparency, interlace) goes to
libpng (``imagecodecs.png_decode``). Both release the GIL, so decode threads run in
parallel.
"""

from __future__ import annotations

import logging
import struct
import threading
import zlib
from pathlib import Path

import numpy as np
from imagecodecs import DeflateError, deflate_decode, delta_decode, png_decode

from geoprep.io.png_check import CHUNK_HEAD, COLOR_CHANNELS, SIGNATURE

_IHDR = struct.Struct(">IIBBBBB").unpack_from  # size, depth, colour, methods, interlace
FAST_COLOURS = (0, 2)
"""PNG colour types of the fast path: grey and RGB."""
SUB_OR_NONE = 1
"""Largest filter type the fast path takes: 0 (None) and 1 (Sub)."""
PROBE_ROWS = 8
"""Rows inflated first (zlib, ~0.1 ms) to send a file with other filters straight to
libpng, so that it is inflated once."""


class _NameTheFile(logging.Filter):
    """Puts the file this thread decodes (:func:`decode_png`'s ``path``) before
    imagecodecs' log records: libpng's warnings on a file it decodes anyway (surplus
    image data, a bad ancillary chunk) name no file."""

    local = threading.local()

    def filter(self, record: logging.LogRecord) -> bool:
        path = getattr(self.local, "path", None)
        if path is not None:
            record.msg, record.args = f"{path}: {record.getMessage()}", ()
        return True


logging.getLogger("imagecodecs").addFilter(_NameTheFile())


class PngDataError(ValueError):
    """The PNG does not decode (libpng's verdict, or too large to decode)."""


MAX_ROW_BYTES = 1 << 30
"""Largest inflated image (bytes of rows) decoded: OpenCV's pixel limit, against a
header that claims a huge image."""
KNOWN_CHUNKS = frozenset({b"IHDR", b"IDAT", b"IEND"})
"""The critical chunks of the fast path; any other critical chunk (PLTE, an unknown
one) and tRNS send the file to libpng, which maps or refuses it."""


class Scratch:
    """Buffers that :func:`decode_png` reuses on one thread (the inflated rows and the
    pixels): a result decoded into them is overwritten by the thread's next decode."""

    def __init__(self) -> None:
        self.rows: np.ndarray | None = None
        self.pixels: np.ndarray | None = None

    def take(self, rows: int, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(rows,) and ``shape`` uint8 buffers, allocated where the last ones differ."""
        if self.rows is None or self.rows.size != rows:
            self.rows = np.empty(rows, np.uint8)
        if self.pixels is None or self.pixels.shape != shape:
            self.pixels = np.empty(shape, np.uint8)
        return self.rows, self.pixels


def decode_png(data: bytes, scratch: Scratch | None = None,
               path: str | Path | None = None) -> np.ndarray:
    """The pixels of a PNG file as libpng (``imagecodecs.png_decode``) gives them, and
    its verdict on a file it refuses. Meant for files whose structure and CRCs
    :func:`geoprep.io.png_check.check_png` has checked. The fast path decodes into
    ``scratch`` where given (the result is then a view of it; libpng's are new arrays).
    ``path``: the file's name, put before libpng's warnings on it.

    Shape: returns (H, W, 3) uint8 RGB for an 8-bit RGB file, (H, W) for 8-bit grey;
    other files as ``png_decode`` returns them.

    Raises:
        PngDataError: the file does not decode (corrupt, or over :data:`MAX_ROW_BYTES`).
    """
    if len(data) < 33 or not data.startswith(SIGNATURE) or data[12:16] != b"IHDR":
        raise PngDataError("not a PNG file")
    width, height, depth, colour, method, filtering, interlace = _IHDR(data, 16)
    channels = COLOR_CHANNELS.get(colour, 4)
    stride = width * channels + 1
    if height * stride * max(depth, 8) // 8 > MAX_ROW_BYTES:
        raise PngDataError(f"image of {width}x{height} too large to decode")
    fast = (colour in FAST_COLOURS and depth == 8 and not (method or filtering or interlace)
            and width and height)
    idat = _image_data(data) if fast else None
    if idat is None or not _sub_or_none(idat, stride, min(height, PROBE_ROWS)):
        return _libpng(data, path)
    shape = (height, width, channels) if channels > 1 else (height, width)
    rows_out, pixels_out = (scratch.take(height * stride, (height, width, channels))
                            if scratch is not None else (height * stride, None))
    try:
        rows = deflate_decode(idat, out=rows_out)
    except DeflateError:  # corrupt, or more data than rows (libpng warns and decodes)
        return _libpng(data, path)
    if len(rows) != height * stride:
        return _libpng(data, path)
    rows = np.frombuffer(rows, np.uint8).reshape(height, stride)
    filters = rows[:, 0]
    if filters.max(initial=0) > SUB_OR_NONE:  # past the probed rows: inflated twice
        return _libpng(data, path)
    filtered = rows[:, 1:].reshape(height, width, channels)
    pixels = delta_decode(filtered, axis=1, out=pixels_out)
    unfiltered = filters == 0
    if unfiltered.any():
        pixels[unfiltered] = filtered[unfiltered]
    return pixels.reshape(shape)


def _image_data(data: bytes) -> bytes | None:
    """The IDAT chunks of ``data`` joined, or None where libpng must judge the file: a
    critical chunk but IHDR, IDAT and IEND (PLTE, an unknown one), tRNS, a second IHDR,
    IHDR of another length than 13, IDAT chunks that are not consecutive, or a zlib
    window under 32 kB (libpng checks the distances against it)."""
    view, size, pos, parts = memoryview(data), len(data), 8, []
    kinds: list[bytes] = []
    while pos + 8 <= size:
        length, kind = CHUNK_HEAD(data, pos)
        if (kind == b"tRNS" or (kind[0] < 97 and kind not in KNOWN_CHUNKS)
                or (kind == b"IHDR" and (kinds or length != 13))
                or (kind == b"IDAT" and parts and kinds[-1] != b"IDAT")):
            return None
        if kind == b"IDAT":
            parts.append(view[pos + 8:pos + 8 + length])
        kinds.append(kind)
        if kind == b"IEND":
            break
        pos += 12 + length
    idat = b"".join(parts)
    return idat if idat[:1] and idat[0] >> 4 == 7 and idat[0] & 15 == 8 else None


def _sub_or_none(idat: bytes, stride: int, rows: int) -> bool:
    """Whether the first ``rows`` rows of the image data are Sub- or un-filtered (False
    where they do not inflate: libpng then names the fault)."""
    try:
        head = zlib.decompressobj().decompress(idat, rows * stride)
    except zlib.error:
        return False
    return len(head) == rows * stride and max(head[::stride], default=0) <= SUB_OR_NONE


def _libpng(data: bytes, path: str | Path | None) -> np.ndarray:
    """``png_decode``, any failure of which (its errors, and the odd exception its error
    text raises) is :class:`PngDataError`; its warnings named by ``path``."""
    _NameTheFile.local.path = path
    try:
        return png_decode(data)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - the decoder's verdict, whatever its type
        raise PngDataError(f"{type(exc).__name__} from libpng") from None
    finally:
        _NameTheFile.local.path = None
