"""Stage ``geoprep segment``: semantic category masks for every image, with onnxruntime.

Writes ``<workdir>/masks/<drive>/image_0X/<frame>.png`` (uint8 category ids in the map's
order, 255 = void), with ``--save-classes`` also ``image_0X_classes/`` (raw class ids),
``<workdir>/masks/report.json`` and optional colour previews. The stage runner's tasks
are chunks of frames of one drive and camera (inline, process pool or Dask); each
process opens the model once (:mod:`geoprep.segment.sessions`). Within a task, images
are decoded into the batches' input buffers and masks encoded and written in
lower-priority threads: beside ``session.run`` (concurrent runs of a batch each,
:mod:`geoprep.segment.concurrency`), or with ``--io-overlap off`` between runs
(:func:`process`, :func:`overlaps_io`). Finished masks are kept
on re-run unless ``--force``; the report covers every frame of the plan, those of
earlier, interrupted runs included.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from geoprep import __version__
from geoprep.errors import GeoprepError, OnError, Policy
from geoprep.stages.summary_lines import tail_lines
from geoprep.io.atomic import atomic_write_bytes, atomic_write_text
from geoprep.io.png_decode import Scratch
from geoprep.io.preview import write_png
from geoprep.datasets import Dataset
from geoprep.kitti.images import read_camera_image
from geoprep.kitti.raw import KittiRaw
from geoprep.segment.categories import VOID, CategoryMap
from geoprep.segment.concurrency import RunLayout
from geoprep.segment.inference import (FixedMode, classes_from_logits, predict_classes,
                                       predict_coarse)
from geoprep.segment.model import SegModel
from geoprep.runner import (Backend, Task, TaskRecords, TaskResult, remove_temp_files,
                            run_tasks)
from geoprep.segment.preprocess import frame_to_input, padded_size
from geoprep.segment.sessions import ModelSpec, worker_model
from geoprep.workdir import (MASK_DIR, check_options_record, mask_path, masks_options_path,
                             preview_dir, report_path)

STAGES = ("decode", "preprocess", "run", "postprocess", "encode")
CHUNK_FRAMES = 32
"""Frames of one drive and camera per runner task."""
IoOverlap = Literal["auto", "on", "off"]


@dataclass(frozen=True)
class SegmentOptions:
    """Options of the segment stage (see ``geoprep segment --help``)."""

    model: Path
    cameras: tuple[int, ...] = (2,)
    batch: int = 4
    threads: int = 0
    runs: int = 0
    providers: tuple[str, ...] | None = None
    io_binding: bool = True
    overrides: dict = field(default_factory=dict)
    fixed_mode: FixedMode = "slide"
    save_classes: bool = False
    preview: int = 0
    force: bool = False
    on_error: OnError = "fail"
    io_workers: int = 2
    io_overlap: IoOverlap = "auto"
    workers: int = 1
    scheduler: str | None = None
    chunk: int = CHUNK_FRAMES

    @property
    def spec(self) -> ModelSpec:
        return ModelSpec.of(self.model, self.providers, self.threads, self.overrides,
                            self.io_binding)


@dataclass(frozen=True)
class Item:
    """One image to segment and where its outputs go."""

    drive: str
    camera: int
    frame: int
    image: Path
    mask: Path
    classes: Path | None
    size: tuple[int, int]
    """(W, H) the image must have: ``S_rect`` of its camera."""


@dataclass
class Tally:
    """Per-stage seconds and per-drive category pixel counts of a run."""

    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    pixels: dict[str, np.ndarray] = field(default_factory=dict)
    frames: int = 0


def input_multiple(model: SegModel) -> int:
    """What frames are padded to before the model: a dynamic model's ``pad_multiple``
    (:func:`~geoprep.segment.preprocess.pad_to_multiple`); 1 for fixed-size models,
    whose crops are made by :mod:`geoprep.segment.inference`."""
    return model.preprocess.pad_multiple if model.fixed_size is None else 1


_DECODE = threading.local()
"""Each thread's :class:`~geoprep.io.png_decode.Scratch`: :func:`load_input` turns the
decoded image into the model input before the thread decodes the next one."""


def load_input(item: Item, model: SegModel, out: np.ndarray | None
               ) -> tuple[np.ndarray, float, float] | GeoprepError:
    """Decode and preprocess one image (worker thread): its (3, H', W') float32 model
    input, padded as :func:`input_multiple` says (written into ``out`` where given),
    decode and preprocess seconds; or the error naming the file."""
    start = time.perf_counter()
    scratch = _DECODE.__dict__.setdefault("scratch", Scratch())
    try:
        image = read_camera_image(item.image, item.size, item.camera, scratch)
    except GeoprepError as error:
        return error
    decoded = time.perf_counter()
    tensor = frame_to_input(image, model.preprocess, input_multiple(model), out, "RGB")
    return tensor, decoded - start, time.perf_counter() - decoded


def pixel_counts(mask: np.ndarray) -> np.ndarray:
    """(H, W) uint8 -> (256,) int64 pixel count of each value (``cv2.calcHist``: a
    third of ``np.bincount``'s time, exact to 2**24 pixels a frame)."""
    if mask.size >= 1 << 24:
        return np.bincount(mask.ravel(), minlength=256)
    return cv2.calcHist([mask], [0], None, [256], [0, 256]).ravel().astype(np.int64)


def finish(item: Item, output: np.ndarray, padded: tuple[int, int],
           categories: CategoryMap) -> tuple[np.ndarray, float, float]:
    """Upsampling and argmax (unless the graph did them), category lookup and atomic PNG
    writes of one frame (worker thread). ``output``: (C, h, w) logits, or (H', W') uint8
    class ids, over the ``padded`` input of the frame (cropped to its size).

    Returns the (256,) category pixel counts, postprocess and encode seconds.
    """
    start = time.perf_counter()
    size = (item.size[1], item.size[0])
    classes = (np.ascontiguousarray(output[:size[0], :size[1]]) if output.ndim == 2
               else classes_from_logits(output, padded, size))
    mask = categories.to_categories(classes)
    counts = pixel_counts(mask)
    encoded = time.perf_counter()
    for path, image in ((item.mask, mask), (item.classes, classes)):
        if path is not None:
            ok, data = cv2.imencode(".png", image)
            if not ok:
                raise GeoprepError("PNG encoding failed", path)
            atomic_write_bytes(path, data.tobytes())
    return counts, encoded - start, time.perf_counter() - encoded


def plan_items(dataset: Dataset, workdir: Path, options: SegmentOptions) -> list[Item]:
    """Every image of the chosen cameras (each to be checked against its ``S_rect``)."""
    items = []
    for drive in dataset.drives():
        calib = dataset.calibration(drive)
        for camera in options.cameras:
            size = calib.camera(camera).S_rect
            for frame in drive.frames(f"image_0{camera}").tolist():
                item = Item(drive=drive.name, camera=camera, frame=frame,
                            image=drive.sensor_file(f"image_0{camera}", frame),
                            mask=mask_path(workdir, drive.name, camera, frame),
                            classes=mask_path(workdir, drive.name, camera, frame, True)
                            if options.save_classes else None, size=size)
                items.append(item)
    return items


def _same_size_runs(loaded: list[tuple[Item, np.ndarray]]):
    """Split a batch into runs of equal input size (frames of one camera of a drive
    match), each with its (n, 3, H', W') input stacked."""
    run: list[tuple[Item, np.ndarray]] = []
    for entry in loaded + [None]:
        if run and (entry is None or entry[1].shape != run[0][1].shape):
            yield run, np.stack([t for _, t in run])
            run = []
        if entry is not None:
            run.append(entry)


@dataclass(frozen=True)
class SegmentChunk:
    """A runner task's payload: frames of one drive and camera, and how to segment them
    (``sha256``: the model's, checked where the task runs)."""

    items: tuple[Item, ...]
    model: ModelSpec
    sha256: str
    batch: int
    fixed_mode: FixedMode
    io_workers: int
    force: bool
    io_overlap: IoOverlap = "auto"
    runs: int = 0


def _mask_counts(item: Item) -> np.ndarray | None:
    """(256,) category pixel counts of a finished mask (None: unreadable, redo it)."""
    mask = cv2.imread(str(item.mask), cv2.IMREAD_UNCHANGED)
    return None if mask is None or mask.ndim != 2 or mask.dtype != np.uint8 \
        else pixel_counts(mask)


def segment_task(chunk: SegmentChunk, policy: Policy) -> dict:
    """Segment a chunk's frames with this process's session (finished masks are read for
    their counts, unless ``force``); bad images go to ``policy``.

    Returns:
        ``{"written": n, "existing": m, "pixels": {drive: (256,) counts}, "seconds":
        {stage: s}}``.
    """
    model, layout = worker_model(chunk.model, requested_runs(chunk.runs, chunk.io_overlap))
    if model.sha256 != chunk.sha256:
        raise GeoprepError("the model file changed during the run", model.path)
    todo, pixels, existing = [], {}, 0
    for item in chunk.items:
        counts = None
        if not chunk.force and (item.classes is None or item.classes.exists()):
            counts = _mask_counts(item) if item.mask.exists() else None
        if counts is None:
            todo.append(item)
        else:
            pixels[item.drive] = pixels.get(item.drive, 0) + counts
            existing += 1
    tally = process(todo, model, chunk, policy, overlaps_io(chunk.io_overlap), layout.runs)
    for drive, counts in tally.pixels.items():
        pixels[drive] = pixels.get(drive, 0) + counts
    return {"written": tally.frames, "existing": existing, "seconds": tally.seconds,
            "pixels": {d: c.tolist() for d, c in pixels.items()}}


PREFETCH = 2
"""Batches decoded ahead of the one ``session.run`` works on."""
IO_NICENESS = 10
"""How much lower (Linux ``nice``) the decode and write threads run than the model's:
on a busy machine the scheduler gives the cores to ``session.run`` first, and the I/O
threads the time its threads leave idle (they sleep between ops)."""


def overlaps_io(mode: IoOverlap) -> bool:
    """Whether decoding and writing run beside ``session.run`` (``on``, and ``auto``),
    else between runs, on every core (``off``). Beside the model, an I/O thread takes
    a core from a run; with concurrent runs of one thread each
    (:mod:`geoprep.segment.concurrency`) that run alone waits, where a run split over
    every core would wait at each parallel section. Between runs that work is spread
    over the cores, but every batch waits for starting and joining it. The demo
    segmenter on 2 cores runs faster beside the model (``benchmarks/bench_segment.py
    --io-overlap-arm``; figures in docs/benchmarks.md); ``off`` is for I/O heavier than
    the model's time hides."""
    return mode != "off"


def requested_runs(runs: int, mode: IoOverlap) -> int:
    """The concurrent runs to lay the session out for (0 = choose;
    :func:`~geoprep.segment.sessions.worker_model`): ``runs`` where the I/O runs beside
    them, one on every thread where it runs between them (``off``)."""
    return runs if overlaps_io(mode) else 1


def _lower_priority() -> None:
    """Thread initializer: this thread's niceness up by :data:`IO_NICENESS` (Linux
    only: elsewhere ``setpriority`` would renice the whole process)."""
    if sys.platform == "linux" and IO_NICENESS:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           os.getpriority(os.PRIO_PROCESS, 0) + IO_NICENESS)


class _BufferPool:
    """Float32 arrays kept across a process's tasks, of one shape (the last asked for).
    Fresh memory is faulted in by whoever first writes it, and NumPy asks for huge pages
    for large arrays, which the kernel zeroes: for the demo segmenter's 32-frame tasks
    that was ~0.7 ms of CPU a frame (``perf``: ``clear_page_erms`` under ``cv2.LUT``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._shape: tuple[int, ...] | None = None
        self._free: list[np.ndarray] = []

    def take(self, shape: tuple[int, ...], count: int) -> list[np.ndarray]:
        """``count`` (``shape``) float32 arrays, no other holder's (kept ones first)."""
        with self._lock:
            if shape != self._shape:
                self._shape, self._free = shape, []
            taken, self._free = self._free[:count], self._free[count:]
        return taken + [np.empty(shape, np.float32) for _ in range(count - len(taken))]

    def give(self, arrays: list[np.ndarray]) -> None:
        """Arrays no longer used, to keep (those of the kept shape)."""
        with self._lock:
            self._free.extend(a for a in arrays if a.shape == self._shape)


_BUFFERS = _BufferPool()


class _Inputs:
    """Preallocated (n, 3, H', W') float32 input batches that the decode threads fill in
    place, one per batch in flight (``in_flight``: those decoded ahead, the one being
    collected and the running ones), taken from :data:`_BUFFERS` and given back on
    leaving the ``with`` block.
    A buffer is refilled once its batch's run has returned: what the run returns never
    aliases its input (class ids are copied out of the binding; onnxruntime returns the
    logits in arrays of its own)."""

    def __init__(self, items: list[Item], batch: int, multiple: int, in_flight: int):
        sizes = {padded_size((i.size[1], i.size[0]), multiple) for i in items}
        shape = (min(batch, len(items)), 3, *next(iter(sizes))) if len(sizes) == 1 else None
        self.buffers = None if shape is None else _BUFFERS.take(shape, in_flight)

    def batch(self, index: int, count: int) -> np.ndarray | None:
        """Batch ``index``'s buffer for its ``count`` frames (None: frames of several sizes)."""
        return None if self.buffers is None else self.buffers[index % len(self.buffers)][:count]

    def __enter__(self) -> _Inputs:
        return self

    def __exit__(self, *exc) -> None:
        """Give the buffers back (entered before the thread pools: they have joined, so
        no run holds one)."""
        if self.buffers is not None:
            _BUFFERS.give(self.buffers)
            self.buffers = None


def _run_batch(model: SegModel, runs, fixed_mode: FixedMode) -> tuple[list, float]:
    """``session.run`` over a batch's same-size runs (a model thread): [(run, output,
    padded)] and the seconds it took."""
    start, done = time.perf_counter(), []
    for run, batch in runs:
        if model.class_ids:
            output = predict_classes(model, batch)
            done.append((run, output, output.shape[1:]))
        else:
            done.append((run, *predict_coarse(model, batch, fixed_mode)))
    return done, time.perf_counter() - start


def process(items: list[Item], model: SegModel, chunk: SegmentChunk, policy: Policy,
            overlap: bool, runs: int = 1) -> Tally:
    """Decode + preprocess into the batches' buffers (threads; one not started when its
    batch is due runs on this thread) -> ``session.run`` (``runs`` model threads, each
    batch on one) -> argmax + encode + write (threads of their own, so that a slow write
    never holds up decoding). ``overlap``: the decodes run :data:`PREFETCH` batches
    ahead, beside the runs, so that a model thread is never kept waiting; else
    (:func:`overlaps_io`; ``runs`` is then 1: :func:`requested_runs`) one batch runs at
    a time, decoded after the last run, beside
    that batch's writes, and both are done before the next run. Masks, their order and
    the errors are those of a serial loop."""
    tally = Tally()
    ahead, runs = (PREFETCH if overlap else 0), max(1, runs)
    chunks = [items[i:i + chunk.batch] for i in range(0, len(items), chunk.batch)]
    workers = max(1, chunk.io_workers)
    # in use at a decode's submission: `runs` batches running, one decoded, `ahead` ahead
    with _Inputs(items, chunk.batch, input_multiple(model), runs + ahead + 1) as inputs, \
            ThreadPoolExecutor(workers, initializer=_lower_priority) as loader, \
            ThreadPoolExecutor(workers, initializer=_lower_priority) as writer, \
            ThreadPoolExecutor(runs) as runner:
        def submit(index: int) -> list[tuple[Future, tuple]]:
            buffer = inputs.batch(index, len(chunks[index]))
            outs = [None] * len(chunks[index]) if buffer is None else list(buffer)
            return [(loader.submit(load_input, *args), args)
                    for args in ((item, model, out) for item, out in zip(chunks[index], outs))]

        def collect(future: Future, args: tuple):
            # a decode not yet started (its threads starved by other jobs) runs here, at
            # the model's priority, rather than keep a model thread waiting for it
            return load_input(*args) if future.cancel() else future.result()

        running: deque[Future] = deque()
        finishing: list[tuple[str, Future]] = []

        def retire() -> None:  # the oldest run's masks to the writers, in batch order
            done, seconds = running.popleft().result()
            tally.seconds["run"] += seconds
            for run, outputs, padded in done:
                finishing.extend((item.drive, writer.submit(finish, item, output, padded,
                                                            model.categories))
                                 for (item, _), output in zip(run, outputs))
                tally.frames += len(run)

        pending: deque[list[tuple[Future, tuple]]] = deque(
            submit(i) for i in range(min(ahead, len(chunks))))
        for index, batch_items in enumerate(chunks):
            if not pending:  # no overlap: decoded now, beside the last batch's writes
                pending.append(submit(index))
            results = [collect(*entry) for entry in pending.popleft()]
            if ahead and index + ahead < len(chunks):
                pending.append(submit(index + ahead))
            loaded = []
            for item, result in zip(batch_items, results):
                if isinstance(result, GeoprepError):
                    policy.reject(result)
                    continue
                loaded.append((item, result[0]))
                tally.seconds["decode"] += result[1]
                tally.seconds["preprocess"] += result[2]
            buffer = inputs.batch(index, len(batch_items))
            same = ([(loaded, buffer)] if buffer is not None and len(loaded) == len(buffer)
                    else list(_same_size_runs(loaded)))
            if not overlap:
                wait([future for _, future in finishing])
            while len(running) >= runs:
                retire()
            running.append(runner.submit(_run_batch, model, same, chunk.fixed_mode))
            if not overlap:
                retire()
        while running:
            retire()
        for drive, future in finishing:
            counts, post, encode = future.result()
            tally.pixels[drive] = tally.pixels.get(drive, 0) + counts
            tally.seconds["postprocess"] += post
            tally.seconds["encode"] += encode
    return tally


PALETTE = np.array([[128, 64, 128], [60, 20, 220], [142, 0, 0], [70, 70, 70],
                    [0, 220, 220], [35, 142, 107], [180, 130, 70], [0, 0, 255],
                    [255, 0, 255], [0, 255, 0]], dtype=np.uint8)
"""BGR colours of category ids 0.. (Cityscapes' colours for flat, human, vehicle,
construction, object, nature, sky; then extra for longer maps); void is black."""


def colour_overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Half-transparent category colours over a (H, W, 3) BGR image."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[:len(PALETTE)] = PALETTE
    colours = lut[mask]
    out = ((image.astype(np.uint16) + colours) // 2).astype(np.uint8)
    out[mask == VOID] = image[mask == VOID] // 3
    return out


def _previews(items: list[Item], workdir: Path, count: int) -> list[str]:
    """Overlays for ``count`` evenly spread frames per drive and camera."""
    groups: dict[tuple[str, int], list[Item]] = {}
    for item in items:
        groups.setdefault((item.drive, item.camera), []).append(item)
    written = []
    for (drive, camera), group in groups.items():
        picks = np.unique(np.linspace(0, len(group) - 1, min(count, len(group))).round())
        for index in picks.astype(int):
            item = group[index]
            image, mask = cv2.imread(str(item.image)), cv2.imread(str(item.mask), -1)
            if image is None or mask is None:
                continue
            path = (preview_dir(workdir, "segment") / drive / f"image_0{camera}"
                    / f"{item.frame:010d}.png")
            write_png(path, colour_overlay(image, mask))
            written.append(str(path))
    return written


@dataclass(frozen=True)
class SegmentSummary:
    """Outcome of a segment run (``pipeline_seconds``: decode to written masks, without
    loading the model)."""

    root: Path
    written: int
    existing: int
    seconds: float
    pipeline_seconds: float
    stage_seconds: dict[str, float]
    fractions: dict[str, dict[str, float]]
    skipped: list[dict]
    previews: list[str]
    providers: list[str]
    layout: RunLayout
    report: Path


def fractions(results: list[TaskResult], categories: CategoryMap) -> dict[str, dict]:
    """Per drive: the fraction of pixels in each category (and void), over every frame of
    the plan (the report merges across resumed runs)."""
    pixels: dict[str, np.ndarray] = {}
    for result in results:
        for drive, counts in result.value.get("pixels", {}).items():
            pixels[drive] = pixels.get(drive, 0) + np.asarray(counts, dtype=np.int64)
    out = {}
    for drive, counts in pixels.items():
        total = max(int(counts.sum()), 1)
        out[drive] = {name: float(counts[i]) / total for i, name in enumerate(categories.categories)}
        out[drive]["void"] = float(counts[VOID]) / total
    return out


def segment_tasks(items: list[Item], model: SegModel, options: SegmentOptions) -> list[Task]:
    """The items as runner tasks: blocks of ``options.chunk`` frames of one drive and
    camera, fingerprinted by the model, the options and the block's frames."""
    groups: dict[tuple[str, int, int], list[Item]] = {}
    for item in items:
        block = item.frame // max(1, options.chunk)
        groups.setdefault((item.drive, item.camera, block), []).append(item)
    tasks = []
    for (drive, camera, block), group in groups.items():
        content = [model.sha256, options.fixed_mode, options.save_classes, asdict(model.preprocess),
                   [(i.frame, str(i.mask)) for i in group]]
        tasks.append(Task(
            key=f"{drive}-image_0{camera}-{block:06d}", units=len(group),
            payload=SegmentChunk(tuple(group), options.spec, model.sha256, options.batch,
                                 options.fixed_mode, options.io_workers, options.force,
                                 options.io_overlap, options.runs),
            fingerprint=hashlib.sha256(json.dumps(content).encode()).hexdigest()))
    return tasks


def _outputs_exist(task: Task, record: dict) -> bool:
    return all(i.mask.exists() and (i.classes is None or i.classes.exists())
               for i in task.payload.items)


def run_segment(raw_root: Path, workdir: Path, options: SegmentOptions, progress: bool = True,
                dataset: Dataset | None = None) -> SegmentSummary:
    """Segment every image of the chosen cameras (of ``dataset``, default the KITTI raw
    tree at ``raw_root``); masks are atomic and resumable.

    Raises:
        GeoprepError: a model that breaks the contract, or (``fail``) a bad image; masks
            written before the error stay and a re-run resumes after them.
    """
    started = time.perf_counter()
    model, layout = worker_model(options.spec,
                                 requested_runs(options.runs, options.io_overlap))
    remove_temp_files(workdir / MASK_DIR)  # of a killed run
    check_options_record(masks_options_path(workdir), {
        "model_sha256": model.sha256, "category_map": model.categories.name,
        "preprocess": asdict(model.preprocess), "fixed_mode": options.fixed_mode},
        options.force, "masks (another model or options)")
    items = plan_items(dataset or KittiRaw(raw_root), workdir, options)
    pipeline_start = time.perf_counter()
    records = TaskRecords(workdir / MASK_DIR / ".tasks", valid=_outputs_exist,
                          reuse_skips=False)
    results = run_tasks(segment_task, segment_tasks(items, model, options), options.on_error,
                        Backend(options.workers, options.scheduler), records=records,
                        resume=not options.force, progress=progress, desc="segment",
                        unit="frame")
    pipeline_seconds = time.perf_counter() - pipeline_start
    fresh = [r for r in results if not r.reused]
    seconds = {stage: sum(r.value.get("seconds", {}).get(stage, 0.0) for r in fresh)
               for stage in STAGES}
    written = sum(r.value.get("written", 0) for r in fresh)
    existing = sum(r.value.get("existing", 0) + r.value.get("written", 0) * r.reused
                   for r in results)
    done = [i for i in items if i.mask.exists()]
    previews = _previews(done, workdir, options.preview) if options.preview else []
    skipped = [s.to_json() for r in results for s in r.skipped]
    summary = SegmentSummary(
        root=workdir / MASK_DIR, written=written, existing=existing,
        seconds=time.perf_counter() - started, pipeline_seconds=pipeline_seconds,
        stage_seconds=seconds, fractions=fractions(results, model.categories),
        skipped=skipped, previews=previews, providers=model.providers, layout=layout,
        report=report_path(workdir, MASK_DIR))
    atomic_write_text(summary.report, json.dumps({
        "geoprep_version": __version__, "raw_root": str(raw_root), "model": str(model.path),
        "model_sha256": model.sha256, "providers": model.providers,
        "concurrent_runs": layout.runs, "threads_per_run": layout.threads,
        "category_map": model.categories.name, "categories": list(model.categories.categories),
        "preprocess": asdict(model.preprocess), "written": summary.written,
        "existing": existing, "stage_seconds": seconds,
        "category_fractions": summary.fractions, "skipped": summary.skipped}, indent=2) + "\n")
    return summary


def format_summary(summary: SegmentSummary) -> str:
    """A one-screen human summary of a segment run."""
    per = max(summary.written, 1)
    stages = ", ".join(f"{k} {1000 * v / per:.1f}" for k, v in summary.stage_seconds.items())
    lines = [f"segment: wrote {summary.written} mask(s), {summary.existing} already done, in "
             f"{summary.seconds:.1f} s ({summary.written / max(summary.seconds, 1e-9):.1f} "
             f"frames/s) on {', '.join(summary.providers)} ({summary.layout.runs} "
             f"concurrent run(s), {summary.layout.threads or 'default'} thread(s) each) -> "
             f"{summary.root}",
             f"  ms/frame by stage: {stages}"]
    for drive, fr in summary.fractions.items():
        parts = ", ".join(f"{k} {100 * v:.1f}%" for k, v in fr.items() if v > 0)
        lines.append(f"  {drive}: {parts}")
    lines += tail_lines(summary.previews, summary.skipped, "image", summary.report)
    return "\n".join(lines)
