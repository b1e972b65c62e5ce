"""Where ``geoprep segment``'s time goes between model runs: a timeline of one run.

Runs ``run_segment`` on a synthetic drive (the demo segmenter, batch 4, 1242x375) with
its per-frame work recorded: each ``session.run`` batch (``predict_coarse``), each
decode + preprocess (``load_input``) and each class ids + encode + write (``finish``),
with its thread, wall span and thread CPU time. Prints per round the bare loop's and
the pipeline's ms a frame, the runs' and the gaps' wall time a frame, the loads' and
finishes' CPU and wall ms a frame, and for one gap (between batches 10 and 11 of the
last round) every event inside it. With ``--io-overlap off`` the I/O runs in the gaps,
so the CPU done in a gap over (its wall time x cores) is how busy the cores were.
Usage:
  python benchmarks/trace_segment_gaps.py [--io-overlap off|on] [--images synthetic|kitti]
      [--frames 96] [--rounds 4]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_segment import bare_session, kitti_frames  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--io-overlap", choices=("off", "on"), default="off")
    parser.add_argument("--images", choices=("synthetic", "kitti"), default="synthetic")
    parser.add_argument("--frames", type=int, default=96)
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args()

    import geoprep.stages.segment as segment
    from geoprep.models import model_path
    from geoprep.segment.preprocess import pad_to_multiple, to_input
    from geoprep.stages.synth import run_synth

    events: list[tuple[str, float, float, float, str]] = []  # kind, start, end, CPU, thread

    def recorded(function, kind: str):
        def wrapper(*args, **kwargs):
            start, cpu = time.perf_counter(), time.thread_time()
            result = function(*args, **kwargs)
            events.append((kind, start, time.perf_counter(), time.thread_time() - cpu,
                           threading.current_thread().name))
            return result
        return wrapper

    for name, kind in (("predict_coarse", "run"), ("load_input", "load"), ("finish", "finish")):
        setattr(segment, name, recorded(getattr(segment, name), kind))
    work = Path(tempfile.mkdtemp(prefix="trace_segment_"))
    try:
        synth = run_synth(work / "raw", frames=args.frames, size=(1242, 375), seed=11,
                          progress=False)
        if args.images == "kitti":
            kitti_frames(synth.drive_dir, (1242, 375))
        options = segment.SegmentOptions(model=model_path("demo"), force=True,
                                         io_overlap=args.io_overlap)
        model, _ = segment.worker_model(options.spec,
                                        segment.requested_runs(0, args.io_overlap))
        if model.class_ids:
            raise SystemExit("the demo segmenter is not cut here: no coarse runs to trace")
        bare = bare_session(model.path, 0)  # one run at a time, every core
        images = [cv2.imread(str(p))
                  for p in sorted((synth.drive_dir / "image_02/data").glob("*.png"))]
        inputs = pad_to_multiple(to_input(np.stack(images), model.preprocess),
                                 model.preprocess.pad_multiple)
        batches = [np.ascontiguousarray(inputs[i:i + 4]) for i in range(0, len(inputs), 4)]
        n = len(images)
        for round_ in range(args.rounds + 1):  # round 0 warms up
            start = time.perf_counter()
            for batch in batches:
                bare.run([model.output_name], {model.input_name: batch})
            bare_s = time.perf_counter() - start
            events.clear()
            shutil.rmtree(work / "work", ignore_errors=True)
            wall = segment.run_segment(synth.root, work / "work", replace(options),
                                       progress=False).pipeline_seconds
            if not round_:
                continue
            runs = sorted((e for e in events if e[0] == "run"), key=lambda e: e[1])
            gaps, reach = [], runs[0][2]  # spans with no run going
            for e in runs[1:]:
                if e[1] > reach:
                    gaps.append(e[1] - reach)
                reach = max(reach, e[2])
            per = {kind: [e for e in events if e[0] == kind] for kind in ("load", "finish")}
            print(f"round {round_}: bare {1000 * bare_s / n:.2f} ms a frame, pipeline "
                  f"{1000 * wall / n:.2f} ({100 * (wall / bare_s - 1):+.1f}%); runs "
                  f"{1000 * sum(e[2] - e[1] for e in runs) / n:.2f} (CPU of their "
                  f"threads {1000 * sum(e[3] for e in runs) / n:.2f}), gaps "
                  f"{1000 * sum(gaps) / n:.2f} ms a frame (median gap "
                  f"{1000 * statistics.median(gaps or [0]):.1f} ms); " + "; ".join(
                      f"{kind} CPU {1000 * sum(e[3] for e in es) / n:.2f} wall "
                      f"{1000 * sum(e[2] - e[1] for e in es) / n:.2f}" for kind, es in per.items()))
        runs = [e for e in events if e[0] == "run"]
        if len(runs) > 11:
            start, end = runs[10][2], runs[11][1]
            inside = sorted((e for e in events if e[2] > start and e[1] < end), key=lambda e: e[1])
            cpu = sum(e[3] for e in inside if e[0] != "run")
            print(f"gap between batches 10 and 11: {1000 * (end - start):.1f} ms, I/O CPU in it "
                  f"{1000 * cpu:.1f} ms")
            for kind, begin, finish, used, thread in inside:
                print(f"  {kind:7s} {1000 * (begin - start):8.2f} -> {1000 * (finish - start):8.2f} ms"
                      f"  CPU {1000 * used:6.2f}  {thread}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
