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
    view = memoryview(data)
    pos, kinds = len(SIGNATURE), []
    while pos < len(data):
        if pos + 12 > len(data):
            raise GeoprepError(f"PNG truncated at byte {pos} of {len(data)}", path)
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > len(data):
            raise GeoprepError(f"PNG truncated: chunk {kind!r} at byte {pos} needs {length} "
                               f"bytes, file has {len(data)}", path)
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if crc32(view[pos + 4:end - 4]) != crc:
            raise GeoprepError(f"PNG corrupt: CRC mismatch in chunk {kind!r} at byte {pos}",
                               path)
        kinds.append(kind)
        pos = end
        if kind == b"IEND":
            break
    if not kinds or kinds[0] != b"IHDR" or kinds[-1] != b"IEND":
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
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise GeoprepError(f"{what} missing", path) from None
    info = check_png(data, path)
    if (info.width, info.height) != tuple(size) or info.bit_depth != 8 \
            or info.channels != channels:
        raise GeoprepError(f"{what} is {info.width}x{info.height}, {info.bit_depth}-bit, "
                           f"{info.channels} channel(s); expected {size[0]}x{size[1]} 8-bit "
                           f"with {channels}", path)
    return data
