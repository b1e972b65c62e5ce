"""Throughput of ``geoprep segment`` against a bare ``session.run`` loop, same model.

The bare loop runs the model file as it stands (its own onnxruntime session, same
threads) on already-decoded, already-normalised, already-padded inputs and only calls
``session.run`` batch after batch: the floor for this model on this machine. geoprep
also decodes PNGs, preprocesses, maps categories and encodes/writes masks (in threads,
overlapped with the model); the upsampling and argmax run inside the graph (appended at
load), with I/O binding unless ``--no-io-binding``, and the frames go through the stage
runner. The two arms alternate over ``--rounds`` rounds (bare first in even rounds,
geoprep first in odd ones), so that a change in the machine's load hits both.
``--graph-arm`` adds a third arm: the same bare loop on geoprep's own session (the model
with the appended upsampling + argmax; onnxruntime runs the whole graph even when asked
for the logits only), the baseline this benchmark used before 2026-12-17.
Prints frames/s of each arm (best and median over the rounds), geoprep's overhead (goals:
<= 25% for the demo segmenter on a 2-core machine, <= 5% for PSPNet-50), the median of
the per-round overheads, CPU seconds a frame of each, and ms/frame per stage. Usage:
  python benchmarks/bench_segment.py [--model M.onnx|demo] [--frames 24] [--batch 4]
      [--rounds 3] [--size 1242x375] [--threads 0] [--no-io-binding] [--graph-arm]
Without --model, a small 19-class conv net (random weights, stride 4) is exported first.
PSPNet-50 (random weights: the overhead does not depend on them):
  python pipelines/export_pspnet.py scratch/pspnet50.onnx --height 64 --width 64
  python benchmarks/bench_segment.py --model scratch/pspnet50.onnx --frames 4 --batch 2
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def small_model(path: Path) -> Path:
    """Export a small fully-convolutional 19-class net (random weights) to ``path``."""
    import torch

    from geoprep.segment.onnx_export import export_onnx

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 16, 3, stride=2, padding=1), torch.nn.ReLU(),
        torch.nn.Conv2d(16, 32, 3, stride=2, padding=1), torch.nn.ReLU(),
        torch.nn.Conv2d(32, 32, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(32, 19, 1))
    return export_onnx(net, torch.randn(1, 3, 64, 64), path, {"pad_multiple": 4})


def bare_session(path: Path, threads: int):
    """The model file in a session of its own, as geoprep opens it (no appended nodes)."""
    import onnxruntime as ort

    from geoprep.segment.model import default_providers

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), options, providers=default_providers())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="an ONNX file or `demo` (the bundled one)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="1242x375", help="WxH of the synthetic frames")
    parser.add_argument("--no-io-binding", dest="io_binding", action="store_false")
    parser.add_argument("--graph-arm", action="store_true",
                        help="also time the bare loop on geoprep's session (appended nodes)")
    args = parser.parse_args()

    from geoprep.models import model_path
    from geoprep.segment.preprocess import pad_to_multiple, to_input
    from geoprep.segment.sessions import cached_model
    from geoprep.stages.segment import SegmentOptions, run_segment
    from geoprep.stages.synth import run_synth

    work = Path(tempfile.mkdtemp(prefix="bench_segment_"))
    try:
        args.model = small_model(work / "small.onnx") if args.model is None \
            else model_path(args.model)
        width, height = (int(v) for v in args.size.split("x"))
        synth = run_synth(work / "raw", frames=args.frames, size=(width, height), seed=11,
                          progress=False)
        options = SegmentOptions(model=args.model, batch=args.batch, threads=args.threads,
                                 io_binding=args.io_binding, force=True)
        model = cached_model(options.spec)  # the session run_segment uses
        bare = bare_session(args.model, args.threads)
        images = [cv2.imread(str(p))
                  for p in sorted((synth.drive_dir / "image_02/data").glob("*.png"))]
        inputs = pad_to_multiple(to_input(np.stack(images), model.preprocess),
                                 model.preprocess.pad_multiple)
        batches = [inputs[i:i + args.batch] for i in range(0, len(inputs), args.batch)]
        output = bare.get_outputs()[0].name

        cpu = {"bare": [], "geoprep": []}  # CPU seconds of this process, all threads

        def bare_arm(session=bare) -> float:
            start, start_cpu = time.perf_counter(), time.process_time()
            for batch in batches:
                session.run([output], {model.input_name: batch})
            if session is bare:
                cpu["bare"].append(time.process_time() - start_cpu)
            return time.perf_counter() - start

        def geoprep_arm() -> tuple[float, dict[str, float]]:
            shutil.rmtree(work / "work", ignore_errors=True)
            start_cpu = time.process_time()
            summary = run_segment(synth.root, work / "work", options, progress=False)
            cpu["geoprep"].append(time.process_time() - start_cpu)
            return summary.pipeline_seconds, summary.stage_seconds

        bare.run([output], {model.input_name: batches[0]})  # warm-up
        geoprep_arm()
        cpu["geoprep"].clear()
        n = len(images)
        print(f"model {args.model.name} ({model.providers[0]}, I/O binding "
              f"{'on: ' + model.binder.device if model.binder else 'off'}), {n} frames "
              f"{width}x{height}, batch {args.batch}, {args.rounds} rounds, load "
              f"{os.getloadavg()[0]:.2f}")
        bare_s, ours_s, graph_s, stages = [], [], [], []
        for round_ in range(args.rounds):
            if round_ % 2 == 0:
                bare_s.append(bare_arm())
                ours, seconds = geoprep_arm()
            else:
                ours, seconds = geoprep_arm()
                bare_s.append(bare_arm())
            if args.graph_arm:
                graph_s.append(bare_arm(model.session))
            ours_s.append(ours)
            stages.append(seconds)
            graph = f", bare on geoprep's session {n / graph_s[-1]:7.3f}" if graph_s else ""
            print(f"  round {round_}: bare {n / bare_s[-1]:7.3f} frames/s, geoprep "
                  f"{n / ours:7.3f} frames/s{graph}, overhead {100 * (ours / bare_s[-1] - 1):+.1f}%"
                  f"  (load {os.getloadavg()[0]:.2f})")
        arms = [("bare session.run loop", bare_s), ("geoprep segment", ours_s)]
        for name, values in arms + ([("bare, geoprep's session", graph_s)] if graph_s else []):
            print(f"  {name:24s} best {n / min(values):7.3f} frames/s, median "
                  f"{n / statistics.median(values):7.3f} frames/s")
        paired = statistics.median(o / b - 1 for o, b in zip(ours_s, bare_s))
        print(f"  overhead: best vs best {100 * (min(ours_s) / min(bare_s) - 1):+.1f}%, median "
              f"vs median {100 * (statistics.median(ours_s) / statistics.median(bare_s) - 1):+.1f}%"
              f", median per round {100 * paired:+.1f}%   (goals: demo segmenter <= +25%, "
              "PSPNet-50 <= +5%)")
        bare_cpu, ours_cpu = (statistics.median(cpu[arm]) for arm in ("bare", "geoprep"))
        print(f"  CPU seconds a frame (this process, all threads; less sensitive to other "
              f"jobs than wall time): bare {bare_cpu / n:.3f}, geoprep {ours_cpu / n:.3f} "
              f"(median), overhead {100 * (ours_cpu / bare_cpu - 1):+.1f}%")
        if graph_s:
            print(f"  overhead over the bare loop on geoprep's session: median per round "
                  f"{100 * statistics.median(o / g - 1 for o, g in zip(ours_s, graph_s)):+.1f}%")
        print("  geoprep ms/frame by stage, median over rounds (decode, preprocess, encode run "
              "in threads beside run):")
        for stage in stages[0]:
            print(f"    {stage:12s} {1000 * statistics.median(s[stage] for s in stages) / n:8.1f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
