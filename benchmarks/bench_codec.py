"""Decode time and size of a resized KITTI frame per shard image codec.

Resizes image_02 frame 0 of the real sample (1242x375) to ``--size`` with INTER_AREA and
prints, for raw uint8, PNG (levels 1, 6) and JPEG (q95, q90): bytes, cv2 and PIL decode
ms (best of N), and the mean absolute pixel error; plus the folder-of-PNG baseline
(PIL decode of the native PNG, with and without resizing). Usage:
  python benchmarks/bench_codec.py [IMAGE] [--size 640x192] [--repeat 200]
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from bench_gravity import timings  # the script's folder is on sys.path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = (REPO.parent / "shared/kitti_sample/2011_09_26/2011_09_26_drive_0005_sync/"
           "image_02/data/0000000000.png")


def best_ms(fn, repeat: int) -> float:
    """Best wall time of ``fn()`` in ms."""
    return timings(fn, repeat)[0] * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("image", nargs="?", type=Path, default=DEFAULT)
    parser.add_argument("--size", default="640x192")
    parser.add_argument("--repeat", type=int, default=200)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    native = args.image.read_bytes()
    small = cv2.resize(cv2.imread(str(args.image)), (w, h), interpolation=cv2.INTER_AREA)
    pil_native = lambda: np.asarray(Image.open(io.BytesIO(native)).convert("RGB"))  # noqa: E731
    print(f"folder-of-PNG: PIL decode native {best_ms(pil_native, 30):.2f} ms, decode+resize "
          f"{best_ms(lambda: Image.open(io.BytesIO(native)).convert('RGB').resize((w, h)), 30):.2f} ms")
    encoded = {"raw": small[..., ::-1].tobytes()}
    for name, ext, flags in (("png1", ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]),
                             ("png6", ".png", [cv2.IMWRITE_PNG_COMPRESSION, 6]),
                             ("jpeg95", ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]),
                             ("jpeg90", ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90])):
        encoded[name] = cv2.imencode(ext, small, flags)[1].tobytes()
    for name, data in encoded.items():
        if name == "raw":
            decode = lambda d=data: np.frombuffer(d, np.uint8).reshape(h, w, 3).copy()  # noqa: E731
            pil, error = float("nan"), 0.0
        else:
            decode = lambda d=data: cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR)  # noqa: E731
            pil = best_ms(lambda d=data: np.asarray(Image.open(io.BytesIO(d)).convert("RGB")),
                          args.repeat)
            error = float(np.abs(decode().astype(int) - small).mean())
        print(f"{name:7s} {len(data):8d} bytes  cv2 {best_ms(decode, args.repeat):6.3f} ms  "
              f"PIL {pil:6.3f} ms  mean abs error {error:.2f}")


if __name__ == "__main__":
    main()
