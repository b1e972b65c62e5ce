"""check_png: the structure and CRC check that guards the PNG bytes copied into shards."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.io.png_check import check_png


@pytest.fixture(scope="module")
def png() -> bytes:
    image = np.random.default_rng(0).integers(0, 256, (120, 200, 3), dtype=np.uint8)
    return cv2.imencode(".png", image)[1].tobytes()


def test_a_sound_png_gives_its_header(png):
    info = check_png(png, "x.png")
    assert (info.width, info.height, info.bit_depth, info.channels) == (200, 120, 8, 3)


@pytest.mark.parametrize("at", [0.3, 0.6, 0.9])
def test_a_flipped_byte_in_any_chunk_is_a_crc_mismatch(png, at):
    data = bytearray(png)
    data[int(len(data) * at)] ^= 0x10
    with pytest.raises(GeoprepError, match="CRC mismatch in chunk b'IDAT'"):
        check_png(bytes(data), "x.png")


def test_truncation_and_trailing_bytes_are_refused(png):
    with pytest.raises(GeoprepError, match="truncated"):
        check_png(png[:-100], "x.png")
    with pytest.raises(GeoprepError, match="bytes after IEND"):
        check_png(png + b"\0", "x.png")
