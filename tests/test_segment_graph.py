"""Segmentation fit for cluster and GPU workers: class ids computed in the model's graph
(masks identical to the CPU path except at exact logit ties), one onnxruntime session per
worker process, providers chosen per worker."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import onnxruntime
import pytest
from onnx import helper, numpy_helper

from geoprep.errors import GeoprepError, Policy
from geoprep.runner import Backend, Task, run_tasks
from geoprep.segment.inference import (classes_from_logits, predict_classes, run_model,
                                       upsample_logits)
from geoprep.segment.model import default_providers, load_model
from geoprep.segment.preprocess import pad_to_multiple, to_input
from geoprep.segment.sessions import ModelSpec, cached_model
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.workdir import mask_path
from tests.onnx_models import DYNAMIC, save, tensor

DEMO = Path(__file__).resolve().parents[1] / "geoprep" / "models" / "demo_segmenter.onnx"


def random_net(path: Path, stride: int, probabilities: bool, nan: bool = False) -> Path:
    """A 3x3 conv to 19 classes with seeded random weights at ``stride`` (coarse logits,
    so that the graph's Resize really upsamples); softmax probabilities if asked; every
    output NaN if ``nan``."""
    rng = np.random.default_rng(stride)
    weight = rng.normal(size=(19, 3, 3, 3)).astype(np.float32)
    nodes = [helper.make_node("Conv", ["image", "W"], ["conv"], strides=[stride, stride],
                              pads=[1, 1, 1, 1])]
    inits = [numpy_helper.from_array(weight, "W")]
    last = "conv"
    if probabilities:
        nodes.append(helper.make_node("Softmax", [last], ["probs"], axis=1))
        last = "probs"
    if nan:
        inits.append(numpy_helper.from_array(np.array(np.nan, np.float32), "nan"))
        nodes.append(helper.make_node("Mul", [last, "nan"], ["poisoned"]))
        last = "poisoned"
    nodes.append(helper.make_node("Identity", [last], ["logits"]))
    metadata = {"geoprep.pad_multiple": str(stride),
                "geoprep.output": '"probabilities"' if probabilities else '"logits"'}
    return save(nodes, [tensor("image", DYNAMIC)], [tensor("logits", ["n", 19, None, None])],
                path, inits, metadata)


@pytest.mark.parametrize("stride,probabilities", [(1, False), (4, False), (4, True), (8, True)])
def test_graph_class_ids_equal_the_cpu_path_except_at_exact_ties(tmp_path, stride,
                                                                  probabilities):
    model = load_model(random_net(tmp_path / "net.onnx", stride, probabilities), threads=1)
    assert model.class_ids
    batch = np.random.default_rng(0).normal(size=(2, 3, 93, 250)).astype(np.float32)
    graph = predict_classes(model, batch)
    padded = pad_to_multiple(batch, model.preprocess.pad_multiple)
    assert graph.dtype == np.uint8 and graph.shape == (2, *padded.shape[2:])
    for ids, logits in zip(graph, run_model(model, padded)):
        cpu = classes_from_logits(logits, padded.shape[2:], batch.shape[2:])
        up = upsample_logits(logits, padded.shape[2:], batch.shape[2:])
        top = np.sort(up, axis=0)
        tie = top[-1] == top[-2]
        differ = ids[:93, :250] != cpu
        assert not (differ & ~tie).any(), f"{int((differ & ~tie).sum())} pixels differ"
        assert len(np.unique(cpu)) > 5  # a real test: many classes win somewhere


def test_demo_model_masks_from_the_graph_equal_the_cpu_path(tmp_path):
    raw, _ = synth_workdir(tmp_path, frames=2, size=(320, 96))
    work = tmp_path / "masks"
    run_segment(raw, work, SegmentOptions(model=DEMO, threads=1, save_classes=True),
                progress=False)
    model = load_model(DEMO, threads=1)
    (drive,) = (raw / "2011_01_01").glob("*_sync")
    for frame in range(2):
        image = cv2.imread(str(drive / "image_02" / "data" / f"{frame:010d}.png"))
        padded = pad_to_multiple(to_input(image[None], model.preprocess),
                                 model.preprocess.pad_multiple)
        (logits,) = run_model(model, padded)
        cpu = classes_from_logits(logits, padded.shape[2:], image.shape[:2])
        written = cv2.imread(str(mask_path(work, drive.name, 2, frame, classes=True)),
                             cv2.IMREAD_UNCHANGED)
        assert np.array_equal(written, cpu)


def test_nonfinite_model_output_is_an_error_naming_the_model(tmp_path):
    path = random_net(tmp_path / "nan.onnx", 4, False, nan=True)
    raw, _ = synth_workdir(tmp_path, frames=1, size=(64, 32))
    with pytest.raises(GeoprepError, match="NaN or inf") as failed:
        run_segment(raw, tmp_path / "work", SegmentOptions(model=path, threads=1, force=True),
                    progress=False)
    assert failed.value.path == path


def _session_of(spec: ModelSpec, policy: Policy) -> dict:
    return {"pid": os.getpid(), "session": id(cached_model(spec).session)}


def test_each_worker_process_opens_the_model_once(tmp_path):
    spec = ModelSpec.of(DEMO, None, 1, {})
    tasks = [Task(key=f"t{i}", units=1, payload=spec) for i in range(8)]
    results = run_tasks(_session_of, tasks, "fail", Backend(workers=2), progress=False)
    sessions: dict[int, set[int]] = {}
    for result in results:
        sessions.setdefault(result.value["pid"], set()).add(result.value["session"])
    assert os.getpid() not in sessions
    assert all(len(ids) == 1 for ids in sessions.values())
    assert cached_model(spec) is cached_model(spec)


def test_providers_fastest_available_first_and_overridable(tmp_path, monkeypatch):
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: [
        "CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider"])
    assert default_providers() == ["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                   "CPUExecutionProvider"]
    monkeypatch.undo()
    raw, _ = synth_workdir(tmp_path, frames=1, size=(64, 32))
    summary = run_segment(raw, tmp_path / "work", SegmentOptions(
        model=DEMO, threads=1, providers=("CPUExecutionProvider",)), progress=False)
    assert summary.providers == ["CPUExecutionProvider"]
