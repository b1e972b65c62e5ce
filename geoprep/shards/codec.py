"""Image bytes in shards: copy native PNGs, or resize once and encode; decode back.

Codecs (``geoprep.image_codec`` in the shard metadata): ``png`` (native: KITTI's own
PNG bytes; resized: 8-bit RGB PNG), ``jpeg`` (RGB, quality :data:`JPEG_QUALITY`) and
``raw`` (uint8 RGB, row-major (H, W, 3), no header: the size is the record's
``image_size``). ``raw`` is the default for resized shards: decoding is a memory copy
(at 640x192: ~0.01 ms against ~4 ms for PNG and ~0.8 ms for JPEG q95, which is also
lossy), at 1.5x the bytes of PNG (see ``benchmarks/bench_codec.py``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.png_check import check_png, read_png_checked
from geoprep.io.png_decode import PngDataError, decode_png
from geoprep.shards.schema import Codec

JPEG_QUALITY = 95


def _decode_png(data: bytes, path: str | Path) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) pixels of checked PNG bytes (:func:`decode_png`)."""
    try:
        return decode_png(data, path=path)
    except PngDataError:
        raise GeoprepError("PNG not decodable (corrupt image data)", path) from None


def _encode(image: np.ndarray, codec: Codec) -> bytes:
    """PNG/JPEG bytes of a BGR (H, W, 3) or (H, W) uint8 image (OpenCV order)."""
    if codec == "jpeg":
        ok, out = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    else:
        ok, out = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise GeoprepError(f"{codec} encoding failed")
    return out.tobytes()


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An (H, W, 3) uint8 image resized to ``size`` (W', H') with ``cv2.INTER_AREA``: the
    one image resampling of geoprep (build-time ``--resize`` and the reader's on-the-fly
    resize), so both give the same pixels."""
    return cv2.resize(np.ascontiguousarray(image), size, interpolation=cv2.INTER_AREA)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An (H, W) uint8 category mask resized to ``size`` (W', H') by centre-aligned
    nearest neighbour (``cv2.INTER_NEAREST_EXACT``), never mixing two ids."""
    return cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST_EXACT)


def stored_image(path: str | Path, native_size: tuple[int, int],
                 resize: tuple[int, int] | None, codec: Codec) -> bytes:
    """The bytes to store for a KITTI colour PNG at ``path``.

    Native (``resize`` None): the file's bytes, unchanged, after a structure and CRC
    check and a size check against ``native_size`` (W, H). Resized: decoded, resized
    once with ``cv2.INTER_AREA`` to ``resize`` (W, H), encoded with ``codec``.

    Raises:
        GeoprepError: missing, corrupt or wrongly sized image (names the file).
    """
    data = read_png_checked(path, native_size, 3, "image")
    if resize is None:
        return data
    image = resize_image(_decode_png(data, path), resize)
    if codec == "raw":
        return image.tobytes()
    return _encode(np.ascontiguousarray(image[..., ::-1]), codec)


def stored_mask(path: str | Path, image_size: tuple[int, int], resize: tuple[int, int] | None
                ) -> bytes:
    """The bytes to store for a category mask PNG: the file itself at native size, or
    resized to ``resize`` with centre-aligned nearest neighbour (``INTER_NEAREST_EXACT``)
    and re-encoded as PNG.

    Raises:
        GeoprepError: missing, corrupt, or not an 8-bit single-channel PNG of the image size.
    """
    data = read_png_checked(path, image_size, 1, "mask")
    if resize is None:
        return data
    return _encode(resize_mask(_decode_png(data, path), resize), "png")


def _bytes(data: bytes | np.ndarray) -> bytes:
    """``data`` as ``bytes`` (the reader's blocks hold uint8 views of the read buffer)."""
    return data if isinstance(data, bytes) else data.tobytes()


def decode_image(data: bytes | np.ndarray, codec: Codec, size: tuple[int, int],
                 where: str | Path = "", resize_to: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from stored image bytes; ``size`` is the record's (W, H); with
    ``resize_to`` (W', H'), resized to it by :func:`resize_image`. PNGs are decoded by
    :func:`~geoprep.io.png_decode.decode_png` (RGB), JPEGs by OpenCV (BGR, resized before
    the RGB view, which would cost a copy).

    Raises:
        GeoprepError: undecodable bytes (a PNG's structure and CRCs are checked first, so
            that libpng prints nothing), or a decoded size other than ``size``.
    """
    width, height = size
    if codec == "raw":
        if len(data) != width * height * 3:
            raise GeoprepError(f"raw image has {len(data)} bytes, expected {width}x{height}x3",
                               where)
        rgb = np.frombuffer(data, np.uint8).reshape(height, width, 3)
        return rgb if resize_to is None else resize_image(rgb, resize_to)
    if codec == "png":
        data = _bytes(data)
        check_png(data, where)
        image = _decode_png(data, where)
    else:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise GeoprepError(f"{codec} image not decodable", where)
    if image.shape != (height, width, 3) or image.dtype != np.uint8:
        raise GeoprepError(f"image decodes to {image.shape[1]}x{image.shape[0]} "
                           f"{image.dtype}, record says {width}x{height} uint8 RGB", where)
    image = image if resize_to is None else resize_image(image, resize_to)
    return image if codec == "png" else image[..., ::-1]


def decode_mask(data: bytes | np.ndarray, size: tuple[int, int], where: str | Path = ""
                ) -> np.ndarray:
    """(H, W) uint8 category ids from stored mask PNG bytes of ``size`` (W, H) (structure
    and CRCs checked first)."""
    data = _bytes(data)
    check_png(data, where)
    mask = _decode_png(data, where)
    if mask.ndim != 2 or mask.dtype != np.uint8 or mask.shape != (size[1], size[0]):
        raise GeoprepError(f"mask not decodable as {size[0]}x{size[1]} single-channel PNG",
                           where)
    return mask
