"""Check a PNG file's structure without decoding it: signature, chunk lengths, every
chunk's CRC, IHDR first and IEND last.

Copying KITTI's PNG bytes into shards must not copy a corrupt file, but decoding each
1242x375 frame costs ~10 ms; the structure and CRC check costs ~0.1 ms and catches
truncation and flipped bytes anywhere in the file. The CRCs are ISA-L's (``isal``:
carry-less multiply, ~15x zlib's table-driven crc32 on this project's VM, 24 against
1.6 GB/s), which leaves the walk over the chunks (~1 us each, 8 kB IDAT chunks) as most
of the cost.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from isal.isal_zlib import crc32

from geoprep.errors import GeoprepError

SIGNATURE = b"\x89PNG\r\n\x1a\n"
CHUNK_HEAD = struct.Struct(">I4s").unpack_from
"""A chunk's length and type at an offset."""
_CRC = struct.Struct(">I").unpack_from
COLOR_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
"""PNG colour type -> channels (3 = palette, one index per pixel)."""


@dataclass(frozen=True)
class PngInfo:
    """IHDR of a PNG: size in pixels, bit depth per sample, colour type and channels."""

    width: int
    height: int
    bit_depth: int
    color_type: int

    @property
    def channels(self) -> int:
        return COLOR_CHANNELS[self.color_type]


def check_png(data: bytes, path: str | Path) -> PngInfo:
    """Validate ``data`` as a complete PNG file and return its header.

    Raises:
        GeoprepError: naming ``path``: not a PNG, truncated, a chunk's CRC is wrong, or
            IHDR/IEND missing or misplaced.
    """
    if not data.startswith(SIGNATURE):
        raise GeoprepError("not a PNG file (bad signature)", path)
    view, size = memoryview(data), len(data)
    pos, first, last = len(SIGNATURE), None, None  # first and last chunk types
    while pos < size:  # kept tight: ~1 us a chunk of Python is most of the check's cost
        if pos + 12 > size:
            raise GeoprepError(f"PNG truncated at byte {pos} of {size}", path)
        length, kind = CHUNK_HEAD(data, pos)
        end = pos + 12 + length
        if end > size:
            raise GeoprepError(f"PNG truncated: chunk {kind!r} at byte {pos} needs {length} "
                               f"bytes, file has {size}", path)
        if crc32(view[pos + 4:end - 4]) != _CRC(data, end - 4)[0]:
            raise GeoprepError(f"PNG corrupt: CRC mismatch in chunk {kind!r} at byte {pos}",
                               path)
        if first is None:
            first = kind
        last = kind
        pos = end
        if kind == b"IEND":
            break
    if first != b"IHDR" or last != b"IEND":
        kinds = [] if first is None else [first, last]
        raise GeoprepError(f"PNG incomplete: chunks {kinds[:1]}...{kinds[-1:]} (IHDR first, "
                           "IEND last expected)", path)
    if pos != len(data):
        raise GeoprepError(f"PNG has {len(data) - pos} bytes after IEND", path)
    width, height, bit_depth, color_type = struct.unpack_from(">IIBB", data, 16)
    if color_type not in COLOR_CHANNELS:
        raise GeoprepError(f"PNG has unknown colour type {color_type}", path)
    return PngInfo(width=width, height=height, bit_depth=bit_depth, color_type=color_type)


def read_png_checked(path: str | Path, size: tuple[int, int], channels: int,
                     what: str) -> bytes:
    """The bytes of an 8-bit PNG of ``size`` (W, H) with ``channels``, after checking.

    Raises:
        GeoprepError: missing, corrupt, or another size, depth or channel count.
    """
    try:
        with open(path, "rb") as file:  # not Path(path).read_bytes(): a few us less
            data = file.read()
    except FileNotFoundError:
        raise GeoprepError(f"{what} missing", path) from None
    info = check_png(data, path)
    if (info.width, info.height) != tuple(size) or info.bit_depth != 8 \
            or info.channels != channels:
        raise GeoprepError(f"{what} is {info.width}x{info.height}, {info.bit_depth}-bit, "
                           f"{info.channels} channel(s); expected {size[0]}x{size[1]} 8-bit "
                           f"with {channels}", path)
    return data
