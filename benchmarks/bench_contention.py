"""What a thread beside ``session.run`` costs the model when its threads fill every core.

The cost that ``geoprep segment --io-overlap`` trades (:func:`geoprep.stages.segment.
overlaps_io`): a bare loop of geoprep's own session of the model (2 intra-op threads by
default, onnxruntime's for this machine) over preprocessed 1242x375 frames, alone and
with one thread beside it at the I/O threads' priority (10 nice levels down) that
decodes and preprocesses frames without pause (``decode``), does the same at about the
pipeline's pace (``paced``: one frame, then 35 ms asleep) or runs pure Python
(``python``: no memory traffic). Prints, per arm and round, the model's CPU ms a frame
(this process's CPU less the side thread's own) and its wall ms a frame; the arms
alternate. Usage:
  python benchmarks/bench_contention.py [--model demo] [--frames 16] [--rounds 2]
      [--threads 0]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def side_thread(kind: str, work: Callable[[], None], stop: threading.Event, used: list[float]) -> None:
    """Body of the side thread: ``work`` (decode) or pure Python until ``stop``; appends
    its own CPU seconds to ``used``."""
    from geoprep.stages.segment import _lower_priority

    _lower_priority()
    start = time.thread_time()
    while not stop.is_set():
        if kind == "python":
            sum(range(20000))
        else:
            work()
            if kind == "paced":
                time.sleep(0.035)
    used.append(time.thread_time() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="demo", help="an ONNX file or `demo`")
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()

    from geoprep.kitti.images import read_camera_image
    from geoprep.models import model_path
    from geoprep.segment.preprocess import frame_to_input
    from geoprep.segment.sessions import cached_model
    from geoprep.stages.segment import SegmentOptions, input_multiple
    from geoprep.stages.synth import run_synth

    work = Path(tempfile.mkdtemp(prefix="bench_contention_"))
    try:
        synth = run_synth(work / "raw", frames=args.frames, size=(1242, 375), seed=11,
                          progress=False)
        model = cached_model(SegmentOptions(model=model_path(args.model),
                                            threads=args.threads).spec)
        multiple = input_multiple(model)
        paths = sorted((synth.drive_dir / "image_02/data").glob("*.png"))
        frames = [frame_to_input(read_camera_image(p, (1242, 375), 2), model.preprocess,
                                 multiple) for p in paths]
        batches = [np.stack(frames[i:i + 4]) for i in range(0, len(frames), 4)]
        out = np.empty_like(frames[0])
        count = iter(range(1 << 30))

        def decode() -> None:
            path = paths[next(count) % len(paths)]
            frame_to_input(read_camera_image(path, (1242, 375), 2), model.preprocess,
                           multiple, out)

        def arm(kind: str) -> tuple[float, float, float]:
            stop, used = threading.Event(), []
            thread = None if kind == "alone" else threading.Thread(
                target=side_thread, args=(kind, decode, stop, used))
            if thread:
                thread.start()
            start, start_cpu = time.perf_counter(), time.process_time()
            for batch in batches:
                model.session.run([model.run_output], {model.input_name: batch})
            wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
            stop.set()
            if thread:
                thread.join()
            side = used[0] if used else 0.0
            n = len(frames)
            return 1000 * (cpu - side) / n, 1000 * wall / n, 1000 * side / n

        arm("alone")  # warm-up
        kinds = ["alone", "decode", "paced", "python"]
        print(f"model {Path(model.path).name}, {len(frames)} frames 1242x375, batch 4; "
              "model CPU ms a frame / wall ms a frame / side thread CPU ms a frame")
        for round_ in range(args.rounds):
            row = [f"{k} {c:5.1f} / {w:5.1f} / {s:4.1f}"
                   for k, (c, w, s) in ((k, arm(k)) for k in
                                        (kinds if round_ % 2 == 0 else kinds[::-1]))]
            print(f"  round {round_}: " + ";  ".join(row))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
