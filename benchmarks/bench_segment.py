"""Throughput of ``geoprep segment`` against a bare ``session.run`` loop, same model.

The bare loop gets already-decoded, already-normalised, already-padded inputs and only
calls ``session.run`` batch after batch: the floor for this model on this machine.
geoprep also decodes PNGs, preprocesses, maps categories and encodes/writes masks (in
threads, overlapped with the model); the upsampling and argmax run inside the graph
(appended at load), and the frames go through the stage runner. Prints frames/s of both,
geoprep's overhead (goals: <= 25% for the demo segmenter on a 2-core machine, <= 5% for
PSPNet-50), and ms/frame per stage. Usage:
  python benchmarks/bench_segment.py [--model M.onnx] [--frames 24] [--batch 4]
Without --model, a small 19-class conv net (random weights, stride 4) is exported first.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="an ONNX file or `demo` (the bundled one)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()

    from geoprep.models import model_path
    from geoprep.segment.model import load_model
    from geoprep.segment.preprocess import pad_to_multiple, to_input
    from geoprep.stages.segment import SegmentOptions, run_segment
    from geoprep.stages.synth import run_synth

    work = Path(tempfile.mkdtemp())
    args.model = small_model(work / "small.onnx") if args.model is None else model_path(args.model)
    synth = run_synth(work / "raw", frames=args.frames, seed=11, progress=False)
    model = load_model(args.model, threads=args.threads)
    images = [cv2.imread(str(p)) for p in sorted((synth.drive_dir / "image_02/data").glob("*.png"))]
    inputs = pad_to_multiple(to_input(np.stack(images), model.preprocess),
                             model.preprocess.pad_multiple)
    batches = [inputs[i:i + args.batch] for i in range(0, len(inputs), args.batch)]
    model.session.run([model.output_name], {model.input_name: batches[0]})  # warm-up

    start = time.perf_counter()
    for batch in batches:
        model.session.run([model.output_name], {model.input_name: batch})
    bare = time.perf_counter() - start

    options = SegmentOptions(model=args.model, batch=args.batch, threads=args.threads,
                             force=True)
    run_segment(synth.root, work / "warm", options, progress=False)
    summary = run_segment(synth.root, work / "work", options, progress=False)
    ours = summary.pipeline_seconds

    n = len(images)
    print(f"model {args.model.name} ({model.providers[0]}), {n} frames "
          f"{images[0].shape[1]}x{images[0].shape[0]}, batch {args.batch}")
    print(f"  bare session.run loop: {n / bare:7.2f} frames/s  ({1000 * bare / n:6.1f} ms/frame)")
    print(f"  geoprep segment:       {n / ours:7.2f} frames/s  ({1000 * ours / n:6.1f} ms/frame)")
    print(f"  overhead: {100 * (ours / bare - 1):+.1f}%   (goals: demo segmenter <= +25%, "
          "PSPNet-50 <= +5%)")
    print("  geoprep ms/frame by stage (decode, preprocess, encode run in threads beside run):")
    for stage, seconds in summary.stage_seconds.items():
        print(f"    {stage:12s} {1000 * seconds / n:6.1f}")


if __name__ == "__main__":
    main()
