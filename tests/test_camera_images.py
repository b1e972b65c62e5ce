"""Camera images (geoprep/kitti/images.py): decoded (geoprep.io.png_decode) to exactly OpenCV's
pixels (RGB, the PNG's order), checked before decoding, and a PNG whose chunks are whole
but whose image data does not inflate is one error naming the file."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.images import read_camera_image
from geoprep.segment.preprocess import Preprocess, frame_to_input
from geoprep.stages.synth import run_synth


def _opencv_rgb(path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


def test_real_kitti_frames_decode_to_opencvs_pixels(real_drive):
    paths = sorted((real_drive / "image_02" / "data").glob("*.png"))
    paths += sorted((real_drive / "image_03" / "data").glob("*.png"))
    assert paths
    for path in paths:
        image = read_camera_image(path, (1242, 375), 2)
        assert image.dtype == np.uint8 and image.shape == (375, 1242, 3)
        assert np.array_equal(image, _opencv_rgb(path))


def test_synthetic_frames_decode_to_opencvs_pixels(tmp_path):
    synth = run_synth(tmp_path / "raw", frames=3, size=(160, 48), seed=5, progress=False)
    for path in sorted((synth.drive_dir / "image_02" / "data").glob("*.png")):
        assert np.array_equal(read_camera_image(path, (160, 48), 2), _opencv_rgb(path))


def test_an_rgb_frame_gives_the_model_input_of_its_bgr_twin():
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (21, 35, 3), dtype=np.uint8)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    for order in ("RGB", "BGR"):
        prep = Preprocess(color_order=order, mean=(0.2, 0.4, 0.6), std=(0.3, 0.2, 0.1))
        assert np.array_equal(frame_to_input(rgb, prep, 8, image_order="RGB"),
                              frame_to_input(bgr, prep, 8))


def test_whole_chunks_with_data_that_does_not_inflate_name_the_file(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    data = bytearray(cv2.imencode(".png", image)[1].tobytes())
    pos = 8
    while pos < len(data):  # zero part of IDAT's deflate data, then fix the chunk's CRC
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"IDAT":
            data[pos + 13:pos + 23] = bytes(10)
            struct.pack_into(">I", data, pos + 8 + length,
                             zlib.crc32(bytes(data[pos + 4:pos + 8 + length])))
        pos += 12 + length
    path = tmp_path / "0000000000.png"
    path.write_bytes(bytes(data))
    with pytest.raises(GeoprepError, match="image does not decode") as caught:
        read_camera_image(path, (40, 30), 2)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_a_png_with_no_image_data_is_one_error_in_the_segment_and_shard_paths(tmp_path):
    """Whole chunks and CRCs, no IDAT: libpng's refusal (whose error text once escaped as
    a UnicodeDecodeError) is one error naming the file, where segment and build-shards
    decode."""
    from geoprep.shards.codec import decode_image, stored_image

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 40, 30, 8, 2, 0, 0, 0))
            + chunk(b"IEND", b""))
    path = tmp_path / "0000000000.png"
    path.write_bytes(data)
    for decode in (lambda: read_camera_image(path, (40, 30), 2),
                   lambda: stored_image(path, (40, 30), (20, 16), "raw"),
                   lambda: decode_image(data, "png", (40, 30), path)):
        with pytest.raises(GeoprepError, match="decod") as caught:
            decode()
        assert str(path) in str(caught.value) and "\n" not in str(caught.value)
