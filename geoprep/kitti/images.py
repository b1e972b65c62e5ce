"""KITTI camera images (``image_0X/data/<frame>.png``): 8-bit RGB PNGs of the rectified
size ``S_rect_0X`` that ``calib_cam_to_cam.txt`` states, read and checked against it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.png_check import PngInfo, check_png
from geoprep.io.png_decode import PngDataError, Scratch, decode_png
from geoprep.kitti.calib import CAM_TO_CAM, Calibration
from geoprep.kitti.discovery import DriveRef


def _size_problem(info: PngInfo, size: tuple[int, int], camera: int) -> str | None:
    if (info.width, info.height) == tuple(size) and info.bit_depth == 8 and info.channels == 3:
        return None
    return (f"image is {info.width}x{info.height}, {info.bit_depth}-bit with {info.channels} "
            f"channel(s); expected {size[0]}x{size[1]} 8-bit RGB (S_rect_0{camera} of "
            f"{CAM_TO_CAM})")


def read_camera_image(path: str | Path, size: tuple[int, int], camera: int,
                      scratch: Scratch | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB (the PNG's own order) of one camera image, checked before
    decoding, decoded by :func:`geoprep.io.png_decode.decode_png` (KITTI's Sub-filtered
    rows by libdeflate and a prefix sum, others by libpng; the GIL released): the same
    pixels as OpenCV's decoder (``benchmarks/bench_png_decode.py``); into ``scratch``
    where given (the image is then overwritten by this thread's next decode).

    Raises:
        GeoprepError: naming the file: missing, corrupt PNG, or not 8-bit RGB of ``size``
            (W, H).
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise GeoprepError("image missing", path) from None
    except OSError as exc:
        raise GeoprepError(f"image unreadable: {exc.strerror}", path) from None
    problem = _size_problem(check_png(data, path), size, camera)
    if problem:
        raise GeoprepError(problem, path)
    try:
        return decode_png(data, scratch, path)
    except PngDataError:
        raise GeoprepError("image does not decode (corrupt PNG data)", path) from None


def check_calibrated_size(drive: DriveRef, calib: Calibration, camera: int) -> None:
    """Check that the drive's first image of ``camera`` has the size ``S_rect`` states
    (outputs sized by ``S_rect``, e.g. depth maps, would not match the images otherwise).

    Reads the PNG header only; a drive without images of ``camera``, or whose first image
    is unreadable (the stages that read images report that one), passes.

    Raises:
        GeoprepError: naming the image and ``S_rect_0X``.
    """
    frames = drive.frames(f"image_0{camera}")
    if not frames.size:
        return
    path = drive.sensor_file(f"image_0{camera}", int(frames[0]))
    try:
        with open(path, "rb") as f:
            info = check_png(f.read(33) + _IEND, path)  # signature + IHDR chunk
    except (OSError, GeoprepError):
        return
    problem = _size_problem(info, calib.camera(camera).S_rect, camera)
    if problem:
        raise GeoprepError(problem, path)


_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
"""An empty IEND chunk: appended to a file's first 33 bytes, check_png reads the header."""
