"""geoprep.io.png_encode: 8-bit PNGs written as KITTI's camera PNGs are (every row
Sub-filtered), decoded to exactly the pixels by libpng, OpenCV and geoprep's fast path;
synthetic drives' camera PNGs are such files."""

from __future__ import annotations

import struct
import zlib

import cv2
import imagecodecs
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import geoprep.io.png_decode as png_decode_module
from geoprep.io.png_check import check_png
from geoprep.io.png_decode import decode_png
from geoprep.io.png_encode import encode_png
from geoprep.stages.synth import run_synth


def idat_rows(data: bytes, height: int) -> np.ndarray:
    """The inflated rows (filter byte first) of a PNG's IDAT chunks, parsed here."""
    pos, stream = 8, b""
    while pos < len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"IDAT":
            stream += data[pos + 8:pos + 8 + length]
        pos += 12 + length
    return np.frombuffer(zlib.decompress(stream), np.uint8).reshape(height, -1)


@settings(max_examples=120, deadline=None)
@given(height=st.integers(1, 19), width=st.integers(1, 29), channels=st.sampled_from([1, 3]),
       seed=st.integers(0, 2 ** 32 - 1))
def test_pixels_round_trip_through_every_decoder(height, width, channels, seed):
    rng = np.random.default_rng(seed)
    shape = (height, width) if channels == 1 else (height, width, 3)
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    data = encode_png(image)
    info = check_png(data, "x.png")
    assert (info.width, info.height, info.bit_depth, info.channels) == (width, height, 8,
                                                                        channels)
    assert (idat_rows(data, height)[:, 0] == 1).all()  # Sub on every row
    assert np.array_equal(imagecodecs.png_decode(data), image)
    opencv = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(opencv if channels == 1 else opencv[..., ::-1], image)
    assert np.array_equal(decode_png(data), image)
    assert encode_png(image) == data  # deterministic


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint16), np.zeros((4, 4, 4), np.uint8),
                                 np.zeros((0, 4), np.uint8), np.zeros(4, np.uint8)])
def test_refuses_what_it_cannot_write(bad):
    with pytest.raises(ValueError, match="encode_png takes"):
        encode_png(bad)


def test_synthetic_camera_pngs_take_the_fast_path(tmp_path, monkeypatch):
    """A synthetic drive's camera PNGs are Sub-filtered throughout, as KITTI's: they
    decode with libpng out of reach, to the pixels libpng gives."""
    synth = run_synth(tmp_path / "raw", frames=2, size=(96, 40), seed=3, progress=False)
    paths = sorted(synth.drive_dir.glob("image_0[23]/data/*.png"))
    assert len(paths) == 4
    expected = [imagecodecs.png_decode(p.read_bytes()) for p in paths]

    def no_libpng(data):
        raise AssertionError("libpng was called")

    monkeypatch.setattr(png_decode_module, "png_decode", no_libpng)
    for path, pixels in zip(paths, expected):
        assert np.array_equal(decode_png(path.read_bytes()), pixels)
