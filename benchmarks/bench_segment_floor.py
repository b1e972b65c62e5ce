"""The floor of ``geoprep segment``'s overhead on this machine: the CPU time of the work
it does for each frame besides ``session.run``, one stage at a time on one thread,
against the model's own time a frame in a bare ``session.run`` loop on the model file
(as ``bench_segment.py``'s baseline: its own session, geoprep's session options; one run
at a time on every core, or geoprep's concurrent runs, whichever is faster).

The stages are those of ``geoprep/stages/segment.py`` (``load_input``, ``finish``), on a
1242x375 synthetic frame and, where ``../shared`` (or ``$GEOPREP_SHARED``) holds it, a
real KITTI frame: the PNG decode (``read_camera_image``), preprocessing
(``frame_to_input``), class ids from the model's coarse logits
(``classes_from_logits``), the category map and pixel counts, the mask's PNG encode and
its atomic write. Between runs that work can use every core while the model waits, so
with ``C`` cores its wall time is at least (sum of the stages) / C a frame; geoprep's own
run of the model (cut before a trailing upsampling on CPU; its concurrent runs) is timed
too. The floor of the
overhead is (geoprep's run + sum / C) over the bare loop's wall time a frame, less one:
the least that any schedule of that work can add (``bench_segment.py`` measures the
overhead itself; its excess over the floor is what scheduling and contention cost).
Usage:
  python benchmarks/bench_segment_floor.py [--model demo] [--repeat 30] [--frames 16]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def cpu_ms(work: Callable[[], object], repeat: int) -> float:
    """Median CPU ms of ``work`` on this thread over ``repeat`` calls (after one)."""
    work()
    times = []
    for _ in range(repeat):
        start = time.thread_time()
        work()
        times.append(time.thread_time() - start)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="demo")
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--frames", type=int, default=16, help="frames a bare-loop round")
    args = parser.parse_args()
    cv2.setNumThreads(1)

    from geoprep.io.atomic import atomic_write_bytes
    from geoprep.kitti.images import read_camera_image
    from geoprep.models import model_path
    from geoprep.runner import usable_cores
    import onnxruntime as ort

    from geoprep.segment.inference import classes_from_logits, predict_coarse
    from geoprep.segment.model import default_providers, session_options
    from geoprep.segment.preprocess import frame_to_input
    from geoprep.segment.sessions import worker_model
    from geoprep.stages.segment import SegmentOptions, input_multiple, pixel_counts
    from geoprep.stages.synth import run_synth

    model, layout = worker_model(SegmentOptions(model=model_path(args.model)).spec, 0)
    if model.class_ids:
        raise SystemExit("the model's class ids come from its graph here: no coarse logits")
    bare = {threads: ort.InferenceSession(str(model.path), session_options(threads),
                                          providers=default_providers())
            for threads in {0, layout.threads}}  # every core; geoprep's threads a run
    cores = usable_cores()
    with tempfile.TemporaryDirectory(prefix="bench_segment_floor_") as tmp:
        work = Path(tmp)
        synth = run_synth(work / "raw", frames=1, size=(1242, 375), seed=11, progress=False)
        frames = {"synthetic": sorted((synth.drive_dir / "image_02/data").glob("*.png"))[0]}
        shared = Path(os.environ.get("GEOPREP_SHARED", REPO.parent / "shared"))
        kitti = sorted(shared.glob("kitti_sample/*/*_sync/image_02/data/*.png"))
        if kitti:
            frames["KITTI sample"] = kitti[0]
        for name, path in frames.items():
            image = read_camera_image(path, (1242, 375), 2)
            tensor = frame_to_input(image, model.preprocess, input_multiple(model), None, "RGB")
            batch = np.ascontiguousarray(np.repeat(tensor[None], 4, axis=0))
            logits, padded = predict_coarse(model, batch[:1])
            classes = classes_from_logits(logits[0], padded, (375, 1242))
            mask = model.categories.to_categories(classes)
            data = cv2.imencode(".png", mask)[1].tobytes()
            stages = {
                "PNG decode": lambda: read_camera_image(path, (1242, 375), 2),
                "preprocess": lambda: frame_to_input(image, model.preprocess, input_multiple(model),
                                                     None, "RGB"),
                "class ids": lambda: classes_from_logits(logits[0], padded, (375, 1242)),
                "category map + counts": lambda: pixel_counts(model.categories.to_categories(classes)),
                "mask PNG encode": lambda: cv2.imencode(".png", mask),
                "atomic write": lambda: atomic_write_bytes(work / "mask.png", data),
            }
            costs = {stage: cpu_ms(fn, args.repeat) for stage, fn in stages.items()}
            def bare_run(threads: int = 0) -> None:
                bare[threads].run([model.output_name], {model.input_name: batch})

            runs = {"bare": (bare_run, 1),
                    "bare, concurrent": (lambda: bare_run(layout.threads), layout.runs),
                    "geoprep": (lambda: predict_coarse(model, batch), layout.runs)}
            walls: dict[str, list[float]] = {arm: [] for arm in runs}
            for round_ in range(3):  # alternating
                for arm in (list(runs) if round_ % 2 == 0 else list(runs)[::-1]):
                    run, concurrent = runs[arm]
                    start = time.perf_counter()
                    with ThreadPoolExecutor(concurrent) as pool:
                        list(pool.map(lambda _: run(), range(args.frames // 4)))
                    walls[arm].append((time.perf_counter() - start) / (args.frames // 4 * 4))
            one, both, ours = (1000 * min(walls[arm]) for arm in runs)
            wall = min(one, both)
            total = sum(costs.values())
            print(f"{name} frame ({path.stat().st_size / 1e3:.0f} kB), {model.path.name}, CPU ms a "
                  f"frame on one thread (median of {args.repeat}): "
                  + ", ".join(f"{s} {c:.2f}" for s, c in costs.items()) + f"; sum {total:.2f}")
            print(f"  ms of wall time a frame, batch 4, best of 3 rounds: bare session.run on the "
                  f"model file {one:.1f} (one run at a time), {both:.1f} ({layout.runs} at once, "
                  f"{layout.threads} thread(s) each), geoprep's run {ours:.1f} ({layout.runs} at "
                  f"once); floor of the overhead on "
                  f"{cores} cores: ({ours:.1f} + {total:.2f} / {cores}) / {wall:.1f} - 1 = "
                  f"{100 * ((ours + total / cores) / wall - 1):+.1f}%")


if __name__ == "__main__":
    main()
