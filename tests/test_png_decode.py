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


@pytest.mark.parametrize("fault", ["zeroed", "short"])
def test_image_data_that_does_not_inflate_to_the_image_is_an_error(fault):
    image = make((10, 8, 3, 5))
    png = bytearray(encode(image, [1] * 10, idat_size=10 ** 6))
    if fault == "zeroed":  # whole chunks, data that does not inflate (CRC fixed)
        start = png.index(b"IDAT") + 4
        png[start + 20:start + 40] = bytes(20)
        body = bytes(png[start - 4:-16])
        png[-16:-12] = struct.pack(">I", zlib.crc32(body))
    else:  # the 10-row header over 9 rows' data
        png = bytearray(encode(image, [1] * 10)[:33] + encode(make((9, 8, 3, 5)), [1] * 9)[33:])
    with pytest.raises(PngDataError):
        decode_png(bytes(png))


def libpngs_verdict(png: bytes):
    try:
        return imagecodecs.png_decode(png)
    except Exception:  # noqa: BLE001 - any refusal
        return None


def head(width: int, height: int, colour: int = 2, method: int = 0, filtering: int = 0,
         length: int = 13) -> bytes:
    return chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, colour, method, filtering, 0)
                 + bytes(length - 13))


def test_files_libpng_judges_get_its_verdict_and_a_refusal_is_png_data_error():
    """Where libpng decodes a file the fast path could misjudge (surplus rows, chunks it
    does not know, odd headers), the pixels are libpng's; where libpng refuses, however
    its error surfaces, the refusal is PngDataError."""
    image = make((6, 5, 3, 3))
    good = encode(image, [1] * 6)
    signature, ihdr, rest = good[:8], good[8:33], good[33:]
    split = encode(image, [1] * 6, idat_size=16)[33:]  # IDAT chunks of 16 bytes (28 a chunk)
    assert split[4:8] == split[32:36] == b"IDAT"
    seven = make((7, 5, 3, 4))
    surplus = encode(seven, [1] * 7)[33:]  # a seventh row past the header's six
    cases = {
        "surplus rows": signature + ihdr + surplus,
        "no image data": signature + ihdr + chunk(b"IEND", b""),
        "unknown critical chunk": signature + ihdr + chunk(b"ZZZZ", b"x") + rest,
        "second IHDR": signature + ihdr + ihdr + rest,
        "IHDR of 14 bytes": signature + head(5, 6, length=14) + rest,
        "compression method 1": signature + head(5, 6, method=1) + rest,
        "filter method 1": signature + head(5, 6, filtering=1) + rest,
        "IDAT split by tEXt": signature + ihdr + split[:28] + chunk(b"tEXt", b"a\0b") + split[28:],
        "zero height": signature + head(5, 0) + rest,
    }
    for name, png in cases.items():
        expected = libpngs_verdict(png)
        if expected is None:
            with pytest.raises(PngDataError):
                decode_png(png)
        else:
            assert np.array_equal(decode_png(png), expected), name
    assert np.array_equal(decode_png(cases["surplus rows"]), seven[:6])  # libpng keeps 6 rows


def test_not_a_png_and_a_huge_header_are_refused_at_once():
    for data in (b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xe0" + bytes(40)):
        with pytest.raises(PngDataError, match="not a PNG"):
            decode_png(data)
    huge = b"\x89PNG\r\n\x1a\n" + head(100_000, 100_000) + chunk(b"IEND", b"")
    with pytest.raises(PngDataError, match="too large"):
        decode_png(huge)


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


def test_a_scratch_is_reused_and_each_decode_gives_its_own_pixels():
    from geoprep.io.png_decode import Scratch

    rng = np.random.default_rng(3)
    first, second = (rng.integers(0, 256, (9, 13, 3), dtype=np.uint8) for _ in range(2))
    smaller = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    scratch = Scratch()
    one = decode_png(encode(first, [1] * 9), scratch)
    assert np.array_equal(one, first) and np.shares_memory(one, scratch.pixels)
    two = decode_png(encode(second, [1, 0] * 4 + [1]), scratch)
    assert np.array_equal(two, second) and np.shares_memory(two, one)  # the same buffer
    three = decode_png(encode(smaller, [1] * 5), scratch)  # another size: new buffers
    assert np.array_equal(three, smaller) and not np.shares_memory(three, two)
    up = decode_png(encode(first, [2] * 9), scratch)  # Up rows, libpng's: a new array
    assert np.array_equal(up, first) and not np.shares_memory(up, scratch.pixels)


def test_libpngs_warnings_name_the_file_from_every_decode_thread(tmp_path, capsys):
    """libpng decodes a file with surplus rows but warns; the warning line names the file
    at the default verbosity, also where two threads decode at once."""
    from concurrent.futures import ThreadPoolExecutor

    from geoprep.log import setup_logging

    setup_logging(0)
    paths = []
    for n in range(4):
        image, longer = make((6, 5, 3, n)), make((7, 5, 3, n + 10))
        longer[:6] = image
        header = encode(image, [1] * 6)[:33]
        paths.append(tmp_path / f"frame{n}.png")
        paths[-1].write_bytes(header + encode(longer, [1] * 7)[33:])  # a seventh row
    with ThreadPoolExecutor(2) as pool:
        decoded = list(pool.map(lambda p: read_camera_image(p, (5, 6), 2).copy(), paths * 3))
    assert all(np.array_equal(d, make((6, 5, 3, i % 4))) for i, d in enumerate(decoded))
    lines = [line for line in capsys.readouterr().err.splitlines() if "Too much image data" in line]
    assert len(lines) == 12
    assert sorted(lines) == sorted(f"warning: {p}: PNG warning: IDAT: Too much image data"
                                   for p in paths * 3)
    decode_png(paths[0].read_bytes())  # no path given: the warning names none
    assert capsys.readouterr().err.strip() == "warning: PNG warning: IDAT: Too much image data"
