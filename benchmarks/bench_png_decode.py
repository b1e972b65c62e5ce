"""Camera-image PNG decode: geoprep's (``geoprep.io.png_decode.decode_png``, what
``read_camera_image`` uses) against libpng (``imagecodecs.png_decode``) and OpenCV.

Decodes 1242x375 synthetic frames (``geoprep synth``: Sub-filtered rows, as KITTI's),
the same frames as OpenCV encodes them (libpng's adaptive filters, mostly Paeth rows:
what ``geoprep synth`` wrote before 2026-12-24's sixth session) and with Paeth rows
throughout (PNGs off the fast path: what it costs there) and, where ``../shared`` (or ``$GEOPREP_SHARED``) holds it, the real KITTI
sample's image_02 and image_03 frames, from bytes in memory, alternating the decoders
over ``--rounds`` rounds. Prints each decoder's CPU ms a frame on one thread (median
over the rounds), the ratios, and the wall time of two threads decoding at once against
one thread doing the same work (below 1: the decoder releases the GIL, so the I/O
threads of ``geoprep segment`` decode in parallel). The pixels are checked equal. Then
the synthetic frames' encode: OpenCV's (compression 1) against geoprep's
(``geoprep.io.png_encode.encode_png``, what ``geoprep synth`` writes).
Usage:
  python benchmarks/bench_png_decode.py [--frames 16] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from imagecodecs import PNG, png_decode, png_encode

from geoprep.io.png_decode import decode_png
from geoprep.io.png_encode import encode_png

REPO = Path(__file__).resolve().parents[1]


def opencv(data: bytes) -> np.ndarray:
    """OpenCV's decode, flipped to the PNG's RGB order."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def cpu_ms(decode: Callable[[bytes], np.ndarray], frames: list[bytes]) -> float:
    start = time.thread_time()
    for data in frames:
        decode(data)
    return 1000 * (time.thread_time() - start) / len(frames)


def two_thread_ratio(decode: Callable[[bytes], np.ndarray], frames: list[bytes]) -> float:
    """Wall time of two threads each decoding ``frames`` over one thread decoding them
    twice."""
    def work() -> None:
        for data in frames:
            decode(data)

    start = time.perf_counter()
    work(), work()
    serial = time.perf_counter() - start
    threads = [threading.Thread(target=work) for _ in range(2)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return (time.perf_counter() - start) / serial


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    from geoprep.stages.synth import run_synth

    work = Path(tempfile.mkdtemp(prefix="bench_png_decode_"))
    try:
        synth = run_synth(work / "raw", frames=args.frames, size=(1242, 375), seed=11,
                          progress=False)
        synthetic = [p.read_bytes() for p in
                     sorted((synth.drive_dir / "image_02/data").glob("*.png"))]
        sets = {"synthetic": synthetic,
                "synthetic, OpenCV's encoding": [
                    cv2.imencode(".png", png_decode(d)[..., ::-1],
                                 [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes() for d in synthetic],
                "synthetic, Paeth rows": [png_encode(png_decode(d), level=1,
                                                     filter=PNG.FILTER.PAETH) for d in synthetic]}
        shared = Path(os.environ.get("GEOPREP_SHARED", REPO.parent / "shared"))
        kitti = sorted(shared.glob("kitti_sample/*/*_sync/image_0[23]/data/*.png"))
        if kitti:
            sets["KITTI sample"] = [p.read_bytes() for p in kitti]
        decoders = {"OpenCV": opencv, "libpng": png_decode, "geoprep": decode_png}
        for name, frames in sets.items():
            for data in frames:
                assert np.array_equal(decode_png(data), opencv(data)), "pixels differ"
                assert np.array_equal(png_decode(data), opencv(data)), "pixels differ"
            times: dict[str, list[float]] = {}
            for round_ in range(args.rounds):
                for decoder in (list(decoders) if round_ % 2 == 0 else list(decoders)[::-1]):
                    times.setdefault(decoder, []).append(cpu_ms(decoders[decoder], frames))
            medians = {d: statistics.median(t) for d, t in times.items()}
            print(f"{name}: {len(frames)} frames, {np.mean([len(f) for f in frames]) / 1e3:.0f}"
                  f" kB each, CPU ms a frame (median of {args.rounds}): " + ", ".join(
                      f"{d} {m:.2f}" for d, m in medians.items())
                  + f"; geoprep / libpng {medians['geoprep'] / medians['libpng']:.2f}, "
                  f"geoprep / OpenCV {medians['geoprep'] / medians['OpenCV']:.2f}")
            print("  two threads at once / one thread, wall: " + ", ".join(
                f"{d} {two_thread_ratio(f, frames):.2f}" for d, f in decoders.items()))
        pixels = [png_decode(d) for d in synthetic]
        encoders = {"OpenCV (compression 1)": lambda image: cv2.imencode(
                        ".png", image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]),
                    "geoprep (encode_png)": encode_png}
        times = {name: [] for name in encoders}
        for round_ in range(args.rounds):
            for name in (list(encoders) if round_ % 2 == 0 else list(encoders)[::-1]):
                start = time.thread_time()
                for image in pixels:
                    encoders[name](image)
                times[name].append(1000 * (time.thread_time() - start) / len(pixels))
        print("synthetic frames' encode, CPU ms a frame (median): " + ", ".join(
            f"{name} {statistics.median(t):.2f}" for name, t in times.items()))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
