"""Throughput of ``geoprep segment`` against a bare ``session.run`` loop, same model.

The bare loop runs the model file as it stands (its own onnxruntime session, same
threads) on already-decoded, already-normalised, already-padded inputs and only calls
``session.run`` batch after batch: the floor for this model on this machine. It runs
with geoprep's session options (intra-op threads that sleep between ops), with
onnxruntime's defaults (they spin) and, where geoprep's layout has several concurrent
runs of few threads each, as those concurrent runs; each round's overhead is over the
fastest of them, so that geoprep's options never weaken the baseline. geoprep also decodes
PNGs, preprocesses, maps categories and encodes/writes masks (in threads, beside the
model or between runs as ``--io-overlap auto`` picks); on CPU a model ending in its own
upsampling runs cut before it, class ids decided from the coarse logits, else the
upsampling and argmax run inside the graph (appended at load, with I/O binding unless
``--no-io-binding``); the frames go through the stage runner.
The arms alternate over ``--rounds`` rounds (bare first in even rounds, geoprep first
in odd ones), so that a change in the machine's load hits all of them.
``--graph-arm`` adds an arm: the bare loop on geoprep's own session (the model with the
appended upsampling + argmax; onnxruntime runs the whole graph even when asked for the
logits only), the baseline this benchmark used before 2026-12-17. ``--io-overlap-arm``
adds ``geoprep segment`` with the other I/O schedule than the one ``--io-overlap auto``
picks here (decoding and writing beside ``session.run``, or between runs).
``--images kitti`` puts the real KITTI sample's image_02 and image_03 frames (from
``../shared`` or ``$GEOPREP_SHARED``, cycled) in place of the synthetic drive's: real
street scenes (more region borders for the demo segmenter, trained on synthetic drives
only) in KITTI's own encoding (Sub-filtered rows, ~890 kB a frame; ``geoprep synth``
writes Sub-filtered rows too, ~380 kB; both decoded by geoprep's fast path).
Prints frames/s of each arm (best and median over the rounds) and its CPU seconds a
frame, geoprep's overhead (goals: <= 25% for the demo segmenter on a 2-core machine,
<= 5% for PSPNet-50): the median of the per-round overheads over the fastest bare arm of
each round, and over the one bare arm fastest by its median over the run, each with a
distribution-free 95% interval for the median (order statistics; a goal is met with
confidence where the interval's top is within it); the same over the bare loop with
geoprep's layout (what the pipeline adds around the same ``session.run`` calls); the
same figure for that bare loop over the faster of the other bare loops each round
(where the loops run about equally fast, the per-round pick's bias: the luckiest of
several noisy samples sits below every arm's typical rate, so a loop with no overhead
scores above zero); the CPU overhead over that same-layout loop, per round with its
interval; and ms/frame per stage. Rounds of few frames charge concurrent runs
(geoprep's and the bare loop's alike) the wait for the last run of the round, which a
real run pays once a 32-frame task. Usage:
  python benchmarks/bench_segment.py [--model M.onnx|demo] [--frames 24] [--batch 4]
      [--rounds 3] [--size 1242x375] [--threads 0] [--no-io-binding] [--graph-arm]
      [--io-overlap-arm] [--images synthetic|kitti]
Without --model, a small 19-class conv net (random weights, stride 4) is exported first.
PSPNet-50 (random weights: the overhead does not depend on them). Rounds of 2 frames, one
for each concurrent run, keep the arms compared within seconds of each other on a machine
whose speed swings within seconds (the figure over geoprep's layout is the tight one);
rounds of 6 frames charge the concurrent runs a third of the round-end wait, for the
comparison with one run over every core (96 rounds, about 80 minutes, resolve it to
about +-1.6% here; 24 rounds did not):
  python pipelines/export_pspnet.py scratch/pspnet50.onnx --height 64 --width 64
  python benchmarks/bench_segment.py --model scratch/pspnet50.onnx --frames 2 --batch 1 \
      --rounds 80
  python benchmarks/bench_segment.py --model scratch/pspnet50.onnx --frames 6 --batch 1 \
      --rounds 96
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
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


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free interval for the median of ``values`` (order statistics: the
    k-th smallest and k-th largest, k the largest with P(Binomial(n, 1/2) < k) <=
    (1 - level) / 2), covering at least ``level``; None where n is too small (< 6)."""
    n, ordered = len(values), sorted(values)
    tail, k = 0.0, 0
    while tail + math.comb(n, k) / 2 ** n <= (1 - level) / 2:
        tail += math.comb(n, k) / 2 ** n
        k += 1
    return (ordered[k - 1], ordered[n - k]) if k else None


def overhead_line(walls: list[float], baselines: list[float]) -> str:
    """The median per-round overhead of ``walls`` over ``baselines`` (seconds, one of
    each a round) in percent, with its 95% interval."""
    ratios = [wall / base for wall, base in zip(walls, baselines)]
    interval = median_interval(ratios)
    span = (f" (95% interval {100 * (interval[0] - 1):+.1f}% .. {100 * (interval[1] - 1):+.1f}%)"
            if interval else " (too few rounds for a 95% interval)")
    return f"{100 * (statistics.median(ratios) - 1):+.1f}%{span}"


def bare_session(path: Path, threads: int, geoprep_options: bool = True):
    """The model file in a session of its own (no appended nodes): with geoprep's session
    options (:func:`geoprep.segment.model.session_options`), or onnxruntime's defaults
    (its intra-op threads spin between ops) with the same thread count."""
    import onnxruntime as ort

    from geoprep.segment.model import default_providers, session_options

    if geoprep_options:
        options = session_options(threads)
    else:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), options, providers=default_providers())


def kitti_frames(drive_dir: Path, size: tuple[int, int]) -> None:
    """Overwrite the synthetic drive's image_02 frames with the real KITTI sample's
    image_02 and image_03 frames, cycled (exits where the sample is absent)."""
    shared = Path(os.environ.get("GEOPREP_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    kitti = sorted(shared.glob("kitti_sample/*/*_sync/image_0[23]/data/*.png"))
    if not kitti or size != (1242, 375):
        raise SystemExit(f"--images kitti needs {shared}/kitti_sample and --size 1242x375")
    for i, path in enumerate(sorted((drive_dir / "image_02/data").glob("*.png"))):
        path.write_bytes(kitti[i % len(kitti)].read_bytes())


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
    parser.add_argument("--io-overlap-arm", action="store_true",
                        help="also time geoprep with the I/O schedule auto does not pick")
    parser.add_argument("--images", choices=("synthetic", "kitti"), default="synthetic",
                        help="the synthetic drive's frames, or the real KITTI sample's")
    args = parser.parse_args()

    from geoprep.models import model_path
    from geoprep.segment.preprocess import pad_to_multiple, to_input
    from geoprep.segment.sessions import worker_model
    from geoprep.stages.segment import SegmentOptions, overlaps_io, run_segment
    from geoprep.stages.synth import run_synth

    work = Path(tempfile.mkdtemp(prefix="bench_segment_"))
    try:
        args.model = small_model(work / "small.onnx") if args.model is None \
            else model_path(args.model)
        width, height = (int(v) for v in args.size.split("x"))
        synth = run_synth(work / "raw", frames=args.frames, size=(width, height), seed=11,
                          progress=False)
        if args.images == "kitti":
            kitti_frames(synth.drive_dir, (width, height))
        options = SegmentOptions(model=args.model, batch=args.batch, threads=args.threads,
                                 io_binding=args.io_binding, force=True)
        model, layout = worker_model(options.spec, 0)  # the session run_segment uses
        bare = {"geoprep's options": bare_session(args.model, args.threads),
                "onnxruntime's defaults": bare_session(args.model, args.threads, False)}
        if layout.runs > 1:  # geoprep's layout: concurrent runs of few threads each
            bare[f"{layout.runs} concurrent runs"] = bare_session(args.model, layout.threads)
        images = [cv2.imread(str(p))
                  for p in sorted((synth.drive_dir / "image_02/data").glob("*.png"))]
        inputs = pad_to_multiple(to_input(np.stack(images), model.preprocess),
                                 model.preprocess.pad_multiple)
        batches = [inputs[i:i + args.batch] for i in range(0, len(inputs), args.batch)]

        cpu: dict[str, list[float]] = {}  # CPU seconds of this process, all threads
        wall: dict[str, list[float]] = {}

        def bare_arm(name: str, session, output: str = model.output_name) -> None:
            start, start_cpu = time.perf_counter(), time.process_time()
            if name.endswith("concurrent runs"):
                with ThreadPoolExecutor(layout.runs) as pool:
                    list(pool.map(lambda b: session.run([output], {model.input_name: b}),
                                  batches))
            else:
                for batch in batches:
                    session.run([output], {model.input_name: batch})
            cpu.setdefault(name, []).append(time.process_time() - start_cpu)
            wall.setdefault(name, []).append(time.perf_counter() - start)

        stages = []

        def geoprep_arm(name: str = "geoprep", io_overlap: str = "auto") -> None:
            shutil.rmtree(work / "work", ignore_errors=True)
            start_cpu = time.process_time()
            summary = run_segment(synth.root, work / "work",
                                  replace(options, io_overlap=io_overlap), progress=False)
            cpu.setdefault(name, []).append(time.process_time() - start_cpu)
            wall.setdefault(name, []).append(summary.pipeline_seconds)
            if name == "geoprep":
                stages.append(summary.stage_seconds)

        auto_overlaps = overlaps_io("auto")
        arms = [lambda name=name, session=session: bare_arm(name, session)
                for name, session in bare.items()] + [geoprep_arm]
        if args.graph_arm:
            arms.append(lambda: bare_arm("graph", model.session, model.run_output))
        if args.io_overlap_arm:
            arms.append(lambda: geoprep_arm("other", "off" if auto_overlaps else "on"))
        for arm in arms:  # warm-up
            arm()
        cpu.clear(), wall.clear(), stages.clear()
        n = len(images)
        print(f"model {args.model.name} ({model.providers[0]}, I/O binding "
              f"{'on: ' + model.binder.device if model.binder else 'off'}; I/O "
              f"{'beside' if auto_overlaps else 'between'} the runs), {n} {args.images} frames "
              f"{width}x{height}, batch {args.batch}, {args.rounds} rounds, load "
              f"{os.getloadavg()[0]:.2f}")
        baseline = []  # per round: the faster bare loop
        for round_ in range(args.rounds):
            for arm in (arms if round_ % 2 == 0 else arms[::-1]):
                arm()
            baseline.append(min(wall[name][-1] for name in bare))
            rates = ", ".join(f"{name} {n / wall[name][-1]:7.3f}" for name in wall)
            print(f"  round {round_}: frames/s {rates}; overhead "
                  f"{100 * (wall['geoprep'][-1] / baseline[-1] - 1):+.1f}%, geoprep's runs "
                  f"{stages[-1]['run'] / n:.3f} s a frame  (load {os.getloadavg()[0]:.2f})")
        titles = {**{name: f"bare, {name}" for name in bare}, "geoprep": "geoprep segment",
                  "graph": "bare, geoprep's session",
                  "other": f"geoprep, I/O {'between' if auto_overlaps else 'beside'} runs"}
        for name, values in wall.items():
            print(f"  {titles[name]:32s} best {n / min(values):7.3f} frames/s, median "
                  f"{n / statistics.median(values):7.3f} frames/s, CPU "
                  f"{statistics.median(cpu[name]) / n:.3f} s a frame (median)")
        ours = wall["geoprep"]
        print(f"  overhead over the faster bare loop: best vs best "
              f"{100 * (min(ours) / min(baseline) - 1):+.1f}%, median vs median "
              f"{100 * (statistics.median(ours) / statistics.median(baseline) - 1):+.1f}%, "
              f"median per round {overhead_line(ours, baseline)}   "
              "(goals: demo segmenter <= +25%, PSPNet-50 <= +5%)")
        steady = min(bare, key=lambda name: statistics.median(wall[name]))
        print(f"  over one bare arm, the fastest by its median ({steady}): median per round "
              f"{overhead_line(ours, wall[steady])}   (no arm "
              "picked per round, so the noise of three arms does not lower the baseline)")
        same = f"{layout.runs} concurrent runs" if layout.runs > 1 else "geoprep's options"
        print(f"  over the bare loop with geoprep's layout ({same}): "
              f"median per round {overhead_line(ours, wall[same])}   "
              "(what the pipeline adds around the same session.run calls)")
        others = [min(wall[o][r] for o in bare if o != same) for r in range(args.rounds)]
        print(f"  the bare loop with geoprep's layout ({same}) over the faster of the other bare "
              f"loops each round: median per round "
              f"{overhead_line(wall[same], others)}   (where the "
              "loops run about equally fast, as PSPNet-50's do, what a per-round pick adds "
              "to a loop with no overhead)")
        print(f"  CPU overhead over the bare loop with geoprep's layout (this process, all "
              f"threads; a slow core burns more CPU seconds too): median per round "
              f"{overhead_line(cpu['geoprep'], cpu[same])}")
        if "graph" in wall:
            print(f"  overhead over the bare loop on geoprep's session: median per round "
                  f"{overhead_line(ours, wall['graph'])}")
        if "other" in wall:
            print(f"  {titles['other']}: overhead median per round "
                  f"{overhead_line(wall['other'], baseline)}, CPU over geoprep's layout "
                  f"{overhead_line(cpu['other'], cpu[same])}")
        print("  geoprep ms/frame by stage, median over rounds (wall time; decode, preprocess, "
              "postprocess and encode run in threads):")
        for stage in stages[0]:
            print(f"    {stage:12s} {1000 * statistics.median(s[stage] for s in stages) / n:8.1f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
