"""geoprep.io.png_decode: Sub- and un-filtered 8-bit PNGs decoded by inflate + prefix sum
to exactly the encoded pixels (and libpng's), every other PNG by libpng, and corrupt
image data one error."""

from __future__ import annotations

import struct
import zlib

import imagecodecs
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoprep.io.png_decode import PROBE_ROWS, PngDataError, decode_png
from geoprep.kitti.images import read_camera_image


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def encode(image: np.ndarray, filters: list[int], extra: bytes = b"", idat_size: int = 97) -> bytes:
    """A PNG of ``image`` written here, independently of libpng: row r filtered by
    ``filters[r]`` (0 None, 1 Sub, 2 Up), the deflate stream cut into IDAT chunks of
    ``idat_size`` bytes, ``extra`` chunks before the first."""
    height, width = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    rows = image.reshape(height, width * channels).astype(np.int16)
    out = []
    for r, kind in enumerate(filters):
        row = rows[r]
        if kind == 1:
            row = row - np.concatenate([np.zeros(channels, np.int16), row[:-channels]])
        elif kind == 2:
            row = row - (rows[r - 1] if r else 0)
        out.append(bytes([kind]) + (row % 256).astype(np.uint8).tobytes())
    stream = zlib.compress(b"".join(out), 6)
    header = struct.pack(">IIBBBBB", width, height, 8, 0 if channels == 1 else 2, 0, 0, 0)
    idats = b"".join(chunk(b"IDAT", stream[i:i + idat_size])
                     for i in range(0, len(stream), idat_size))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + extra + idats + chunk(b"IEND", b"")


images = st.tuples(st.integers(1, 23), st.integers(1, 31), st.sampled_from([1, 3]),
                   st.integers(0, 2 ** 32 - 1))


def make(shape_seed) -> np.ndarray:
    height, width, channels, seed = shape_seed
    rng = np.random.default_rng(seed)
    shape = (height, width) if channels == 1 else (height, width, channels)
    smooth = np.cumsum(rng.integers(-3, 4, shape), axis=1)  # image-like and random bytes
    return np.where(rng.random(shape) < 0.3, rng.integers(0, 256, shape), smooth % 256
                    ).astype(np.uint8)


@settings(max_examples=150, deadline=None)
@given(spec=images, data=st.data())
def test_any_row_filters_give_the_encoded_pixels_as_libpng_does(spec, data):
    image = make(spec)
    filters = data.draw(st.lists(st.integers(0, 2), min_size=spec[0], max_size=spec[0]))
    png = encode(image, filters)
    decoded = decode_png(png)
    assert decoded.dtype == np.uint8 and np.array_equal(decoded, image)
    assert np.array_equal(decoded, imagecodecs.png_decode(png))


def test_paeth_average_palette_and_transparency_go_to_libpng():
    image = make((12, 17, 3, 9))
    for kind in ("PAETH", "AVG", "UP"):
        png = imagecodecs.png_encode(image, filter=getattr(imagecodecs.PNG.FILTER, kind))
        assert np.array_equal(decode_png(png), image)
    trns = chunk(b"tRNS", struct.pack(">HHH", *image[0, 0].tolist()))
    png = encode(image, [1] * 12, extra=trns)  # the colour of pixel 0 marked transparent
    assert np.array_equal(decode_png(png), imagecodecs.png_decode(png))
    assert decode_png(png).shape == imagecodecs.png_decode(png).shape


def test_a_file_whose_later_rows_need_libpng_decodes_right():
    image = make((PROBE_ROWS + 5, 9, 3, 2))
    png = imagecodecs.png_encode(image, filter=imagecodecs.PNG.FILTER.SUB)
    mixed = encode(image, [1] * PROBE_ROWS + [2] * 5)  # Up rows past the probe: libpng
    assert np.array_equal(decode_png(mixed), image) and np.array_equal(decode_png(png), image)


@pytest.mark.parametrize("fault", ["zeroed", "short", "long"])
def test_image_data_that_does_not_inflate_to_the_image_is_an_error(fault):
    image = make((10, 8, 3, 5))
    png = bytearray(encode(image, [1] * 10, idat_size=10 ** 6))
    if fault == "zeroed":  # whole chunks, data that does not inflate (CRC fixed)
        start = png.index(b"IDAT") + 4
        png[start + 20:start + 40] = bytes(20)
        body = bytes(png[start - 4:-16])
        png[-16:-12] = struct.pack(">I", zlib.crc32(body))
    else:
        rows = 9 if fault == "short" else 11
        other = encode(make((rows, 8, 3, 5)), [1] * rows, idat_size=10 ** 6)
        header = encode(image, [1] * 10)[:33]  # the 10-row header over 9 or 11 rows' data
        png = bytearray(header + other[33:])
    with pytest.raises(PngDataError):
        decode_png(bytes(png))


def test_kitti_frames_take_the_fast_path_to_libpngs_pixels(real_drive, monkeypatch):
    """KITTI's camera PNGs are Sub-filtered throughout, so libpng is never called."""
    paths = sorted(real_drive.glob("image_0[23]/data/*.png"))
    expected = [imagecodecs.png_decode(p.read_bytes()) for p in paths]
    monkeypatch.setattr("geoprep.io.png_decode.png_decode", None)  # a call would fail
    for path, pixels in zip(paths, expected):
        assert set(row_filters(path.read_bytes(), 1242 * 3)) == {1}
        assert np.array_equal(read_camera_image(path, (1242, 375), 2), pixels)


def row_filters(png: bytes, row_bytes: int) -> bytes:
    """The filter byte of each row of an 8-bit PNG of ``row_bytes`` bytes a row."""
    parts, pos = [], 8
    while pos < len(png):
        length, name = struct.unpack_from(">I4s", png, pos)
        if name == b"IDAT":
            parts.append(png[pos + 8:pos + 8 + length])
        pos += 12 + length
    return zlib.decompress(b"".join(parts))[::row_bytes + 1]
