"""The segment stage's pipeline around ``session.run``: frames decoded and preprocessed
into reused batch buffers, masks written by threads of their own, the non-finite check
on the tensor the model's own upsampling interpolates. Same bytes as a frame-by-frame
reference, same errors."""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time

import cv2
import numpy as np
import onnx
import pytest
from onnx import helper

from geoprep.errors import GeoprepError
from geoprep.models import model_path
from geoprep.segment.categories import category_map
from geoprep.segment.class_graph import finite_source
from geoprep.segment.inference import predict_classes
from geoprep.segment.model import load_model
from geoprep.segment.preprocess import Preprocess, frame_to_input, pad_to_multiple
from geoprep.stages.oracle import synth_workdir
from geoprep.stages import segment as segment_stage
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.workdir import mask_path
from tests.onnx_models import DYNAMIC, colour_classes, save, tensor


@pytest.mark.parametrize("order,multiple", [("RGB", 1), ("RGB", 16), ("BGR", 8)])
def test_frame_to_input_is_the_formula_then_edge_padding(order, multiple):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    prep = Preprocess(color_order=order, mean=(0.3, 0.5, 0.1), std=(0.2, 0.25, 0.3))
    source = [2, 1, 0] if order == "RGB" else [0, 1, 2]
    formula = ((image[..., source].astype(np.float32) * np.float32(prep.scale)
                - np.array(prep.mean, np.float32)) / np.array(prep.std, np.float32))
    expected = pad_to_multiple(formula.transpose(2, 0, 1)[None], multiple)[0]
    out = np.full((2, *expected.shape), np.nan, np.float32)
    got = frame_to_input(image, prep, multiple, out=out[1])
    assert got.shape == expected.shape and np.array_equal(got, expected)
    assert np.array_equal(out[1], expected) and np.isnan(out[0]).all()  # written in place
    with pytest.raises(ValueError, match="C-contiguous"):
        frame_to_input(image, prep, multiple, out=np.empty_like(out[1]).transpose(0, 2, 1))


def test_category_lookup_equals_indexing_the_table():
    categories = category_map("cityscapes19")
    classes = np.random.default_rng(0).integers(0, 256, (41, 67), dtype=np.uint8)
    assert np.array_equal(categories.to_categories(classes), categories.lut[classes])
    stacked = np.stack([classes, classes[::-1]]).astype(np.int64)
    assert np.array_equal(categories.to_categories(stacked), categories.lut[stacked])


def _upsampling_model(path, mode: str = "linear"):
    """Average-pools the input by 2, upsamples x2 (``mode``) and crops one row: logits =
    the normalised channels, so that an inf in the input reaches the pooled tensor."""
    scales = helper.make_tensor("scales", onnx.TensorProto.FLOAT, [4], [1, 1, 2, 2])
    starts = helper.make_tensor("starts", onnx.TensorProto.INT64, [1], [1])
    ends = helper.make_tensor("ends", onnx.TensorProto.INT64, [1], [1 << 30])
    axes = helper.make_tensor("axes", onnx.TensorProto.INT64, [1], [2])
    nodes = [helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[2, 2],
                              strides=[2, 2]),
             helper.make_node("Resize", ["pooled", "", "scales"], ["up"], mode=mode),
             helper.make_node("Slice", ["up", "starts", "ends", "axes"], ["logits"])]
    return save(nodes, [tensor("image", DYNAMIC)], [tensor("logits", DYNAMIC)], path,
                [scales, starts, ends, axes], {"geoprep.pad_multiple": "2"})


def test_the_nonfinite_check_reads_what_the_trailing_upsampling_interpolates(tmp_path):
    linear = onnx.load(_upsampling_model(tmp_path / "linear.onnx"))
    assert finite_source(linear.graph, "logits") == "pooled"  # through Slice and Resize
    cubic = onnx.load(_upsampling_model(tmp_path / "cubic.onnx", "cubic"))
    assert finite_source(cubic.graph, "logits") == "up"  # cubic weights overshoot
    demo = onnx.load(str(model_path("demo")))
    assert finite_source(demo.graph, "logits") == demo.graph.node[-1].input[0]

    model = load_model(tmp_path / "linear.onnx", threads=1)
    assert model.class_ids
    batch = np.zeros((2, 3, 8, 8), np.float32)
    batch[1, 0, 0, 0] = np.inf  # checked before the upsampling that spreads it
    with pytest.raises(GeoprepError, match="NaN or inf"):
        predict_classes(model, batch)
    batch[1, 0, 0, 0] = 0.0
    assert predict_classes(model, batch).shape == (2, 8, 8)


def test_a_bad_frame_inside_a_batch_leaves_every_other_mask_byte_identical(tmp_path):
    raw, _ = synth_workdir(tmp_path, frames=7, size=(96, 40))
    model = colour_classes(tmp_path / "c.onnx", pool=4)
    clean = SegmentOptions(model=model, cameras=(2, 3), batch=3, threads=1, force=True)
    run_segment(raw, tmp_path / "clean", clean, progress=False)
    drive = next(raw.glob("*/*_sync"))
    broken = tmp_path / "broken"
    shutil.copytree(raw, broken / "raw", symlinks=True)
    bad = broken / "raw" / drive.relative_to(raw) / "image_02" / "data" / "0000000004.png"
    bad.write_bytes(bad.read_bytes()[:-40])  # truncated: the middle frame of batch 2
    skip = SegmentOptions(model=model, cameras=(2, 3), batch=3, threads=1, force=True,
                          on_error="skip", io_workers=3)
    summary = run_segment(broken / "raw", broken / "work", skip, progress=False)
    assert [s["path"] for s in summary.skipped] == [str(bad)]
    for camera in (2, 3):
        for frame in range(7):
            ours = mask_path(broken / "work", drive.name, camera, frame)
            if (camera, frame) == (2, 4):
                assert not ours.exists()
                continue
            reference = mask_path(tmp_path / "clean", drive.name, camera, frame)
            assert ours.read_bytes() == reference.read_bytes()
            assert cv2.imread(str(ours), cv2.IMREAD_UNCHANGED).shape == (40, 96)


def test_input_buffers_are_kept_across_tasks_and_never_held_twice():
    pool = segment_stage._BufferPool()
    shape = (2, 3, 8, 8)
    held = pool.take(shape, 3)
    assert len({id(a) for a in held}) == 3 and all(a.shape == shape for a in held)
    other = pool.take(shape, 2)  # while the first three are held: new arrays
    assert not {id(a) for a in other} & {id(a) for a in held}
    pool.give(held)
    again = pool.take(shape, 4)  # the kept three first, then one new
    assert {id(a) for a in again[:3]} == {id(a) for a in held}
    assert id(again[3]) not in {id(a) for a in held + other}
    pool.give(again)
    smaller = pool.take((1, 3, 8, 8), 1)  # another shape: the kept ones are dropped
    pool.give(smaller + other)  # arrays of a shape no longer kept are not kept
    assert pool.take((1, 3, 8, 8), 2)[0] is smaller[0]
    assert not {id(a) for a in pool.take(shape, 4)} & {id(a) for a in held + other}


def test_kept_input_buffers_never_leak_a_previous_task_into_a_mask(tmp_path, monkeypatch):
    model = colour_classes(tmp_path / "c.onnx", pool=4)
    first, _ = synth_workdir(tmp_path / "first", frames=6, size=(96, 40), seed=5)
    second, _ = synth_workdir(tmp_path / "second", frames=6, size=(96, 40), seed=9)
    drive = next(second.glob("*/*_sync"))
    bad = drive / "image_02" / "data" / "0000000001.png"
    bad.write_bytes(bad.read_bytes()[:-40])  # truncated: its buffer slot keeps old pixels
    options = SegmentOptions(model=model, batch=3, threads=1, force=True, on_error="skip")
    monkeypatch.setattr(segment_stage, "_BUFFERS", segment_stage._BufferPool())
    run_segment(second, tmp_path / "fresh", options, progress=False)  # fresh buffers
    run_segment(first, tmp_path / "other", options, progress=False)  # fills the kept ones
    run_segment(second, tmp_path / "kept", options, progress=False)
    for frame in (0, 2, 3, 4, 5):
        kept, fresh = (mask_path(tmp_path / w, drive.name, 2, frame) for w in ("kept", "fresh"))
        assert kept.read_bytes() == fresh.read_bytes()
    assert not mask_path(tmp_path / "kept", drive.name, 2, 1).exists()


@pytest.mark.skipif(sys.platform != "linux", reason="per-thread niceness is Linux's")
def test_decode_and_write_threads_run_below_the_model(tmp_path, monkeypatch):
    import geoprep.stages.segment as stage

    seen: dict[str, set[int]] = {"decode": set(), "write": set()}
    stage_thread = threading.get_native_id()

    def spy(kind, function):
        def wrapped(*args):
            thread = threading.get_native_id()
            # a decode the threads have not started when its batch is due runs on the
            # stage's thread, at the model's priority (the next test): not counted here
            if thread != stage_thread:
                seen[kind].add(os.getpriority(os.PRIO_PROCESS, thread))
            return function(*args)
        return wrapped

    monkeypatch.setattr(stage, "read_camera_image", spy("decode", stage.read_camera_image))
    monkeypatch.setattr(stage, "atomic_write_bytes", spy("write", stage.atomic_write_bytes))
    raw, _ = synth_workdir(tmp_path, frames=3, size=(64, 32))
    main = os.getpriority(os.PRIO_PROCESS, stage_thread)
    run_segment(raw, tmp_path / "w", SegmentOptions(model=colour_classes(tmp_path / "c.onnx"),
                                                    threads=1, force=True), progress=False)
    expected = {min(19, main + stage.IO_NICENESS)}
    assert seen["write"] == expected  # masks are always written by the write threads
    assert seen["decode"] <= expected
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main


def test_decodes_the_threads_have_not_started_run_on_the_stages_thread(tmp_path,
                                                                        monkeypatch):
    import geoprep.stages.segment as stage

    raw, _ = synth_workdir(tmp_path, frames=6, size=(64, 32))
    options = SegmentOptions(model=colour_classes(tmp_path / "c.onnx", pool=2), batch=2,
                             threads=1, force=True)
    run_segment(raw, tmp_path / "normal", options, progress=False)
    decoders: set[int] = set()
    read = stage.read_camera_image

    def spy(*args):
        decoders.add(threading.get_ident())
        return read(*args)

    monkeypatch.setattr(stage, "read_camera_image", spy)
    monkeypatch.setattr(stage, "_lower_priority", lambda: time.sleep(0.5))  # starved threads
    run_segment(raw, tmp_path / "starved", options, progress=False)
    assert threading.get_ident() in decoders
    drive = next(raw.glob("*/*_sync")).name
    for frame in range(6):
        assert (mask_path(tmp_path / "starved", drive, 2, frame).read_bytes()
                == mask_path(tmp_path / "normal", drive, 2, frame).read_bytes())


def _runs_and_io(monkeypatch, stage) -> list[tuple[str, bool]]:
    """Spies on the stage: each decode and mask write records whether a (slowed)
    ``session.run`` was in progress."""
    running, seen = threading.Event(), []

    def slow(function):
        def run(*args, **kwargs):
            running.set()
            try:
                time.sleep(0.15)  # the decodes due ahead have time to start beside it
                return function(*args, **kwargs)
            finally:
                running.clear()
        return run

    def spy(kind, function):
        def wrapped(*args):
            seen.append((kind, running.is_set()))
            return function(*args)
        return wrapped

    for name in ("predict_classes", "predict_coarse"):
        monkeypatch.setattr(stage, name, slow(getattr(stage, name)))
    monkeypatch.setattr(stage, "read_camera_image", spy("decode", stage.read_camera_image))
    monkeypatch.setattr(stage, "atomic_write_bytes", spy("write", stage.atomic_write_bytes))
    return seen


def _nine_frames_one_truncated(tmp_path):
    """A 9-frame synthetic drive whose image_02 frame 4 is truncated (skipped under
    ``--on-error skip``), and a 2x-pooling colour model: (raw root, drive, bad, model)."""
    raw, _ = synth_workdir(tmp_path, frames=9, size=(64, 32))
    drive = next(raw.glob("*/*_sync"))
    bad = drive / "image_02" / "data" / "0000000004.png"
    bad.write_bytes(bad.read_bytes()[:-40])
    return raw, drive, bad, colour_classes(tmp_path / "c.onnx", pool=2)


def test_io_between_runs_never_overlaps_a_run_and_writes_the_same_bytes(tmp_path,
                                                                         monkeypatch):
    import geoprep.stages.segment as stage

    raw, drive, bad, model = _nine_frames_one_truncated(tmp_path)  # frame 4: 3rd batch of 2
    seen = _runs_and_io(monkeypatch, stage)
    outcomes = {}
    for mode in ("on", "off"):
        seen.clear()
        summary = run_segment(raw, tmp_path / mode, SegmentOptions(
            model=model, batch=2, threads=1, force=True, on_error="skip", io_overlap=mode),
            progress=False)
        outcomes[mode] = (list(seen), summary.skipped)
    beside = outcomes["on"][0]
    assert ("decode", True) in beside  # decoded ahead, beside the run
    assert all(not during for _, during in outcomes["off"][0])
    assert len(outcomes["off"][0]) == len(beside) == 9 + 8  # 9 decodes, 8 masks
    assert outcomes["on"][1] == outcomes["off"][1] and len(outcomes["on"][1]) == 1
    for frame in range(9):
        on, off = (mask_path(tmp_path / m, drive.name, 2, frame) for m in ("on", "off"))
        assert on.exists() == off.exists() == (frame != 4)
        if frame != 4:
            assert on.read_bytes() == off.read_bytes()


def test_io_runs_beside_the_model_unless_off():
    from geoprep.stages.segment import overlaps_io

    assert overlaps_io("auto") and overlaps_io("on") and not overlaps_io("off")


def test_run_layout_splits_the_threads_over_concurrent_runs():
    from geoprep.segment.concurrency import RunLayout, run_layout

    cpu, cuda = "CPUExecutionProvider", "CUDAExecutionProvider"
    assert run_layout(0, 0, cpu, 2) == RunLayout(2, 1)  # one run per core
    assert run_layout(0, 0, cpu, 16) == RunLayout(4, 4)  # at most 4 runs, cores shared out
    assert run_layout(0, 1, cpu, 16) == RunLayout(1, 1)  # --threads 1: one core in all
    assert run_layout(3, 0, cpu, 8) == RunLayout(3, 2)
    assert run_layout(4, 2, cpu, 8) == RunLayout(4, 1)  # never fewer than one thread
    assert run_layout(0, 0, cuda, 16) == RunLayout(1, 0)  # GPU: one run, onnxruntime's threads
    assert run_layout(2, 3, cuda, 16) == RunLayout(2, 3)


def test_concurrent_runs_overlap_and_write_what_one_run_at_a_time_writes(tmp_path,
                                                                          monkeypatch):
    import geoprep.stages.segment as stage
    from geoprep.segment.concurrency import RunLayout

    raw, drive, bad, model = _nine_frames_one_truncated(tmp_path)  # frame 4: 3rd batch of 2
    lock, going, most = threading.Lock(), [0], [0]
    run_batch = stage._run_batch

    def counted(*args):
        with lock:
            going[0] += 1
            most[0] = max(most[0], going[0])
        try:
            time.sleep(0.1)  # the next batch is due before this one returns
            return run_batch(*args)
        finally:
            with lock:
                going[0] -= 1

    monkeypatch.setattr(stage, "_run_batch", counted)
    outcomes = {}
    for name, runs, overlap in (("two", 2, "on"), ("one", 1, "on"), ("off", 0, "off")):
        most[0] = 0
        summary = run_segment(raw, tmp_path / name, SegmentOptions(
            model=model, batch=2, threads=2, runs=runs, io_overlap=overlap, force=True,
            on_error="skip"), progress=False)
        outcomes[name] = (most[0], summary.layout, summary.skipped)
    assert outcomes["two"][:2] == (2, RunLayout(2, 1))
    assert outcomes["one"][:2] == (1, RunLayout(1, 2))
    assert outcomes["off"][:2] == (1, RunLayout(1, 2))  # off: one run on every thread
    assert outcomes["two"][2] == outcomes["one"][2] == outcomes["off"][2]
    assert [s["path"] for s in outcomes["two"][2]] == [str(bad)]
    for frame in range(9):
        paths = [mask_path(tmp_path / name, drive.name, 2, frame) for name in outcomes]
        assert all(p.exists() == (frame != 4) for p in paths)
        if frame != 4:
            assert len({p.read_bytes() for p in paths}) == 1
