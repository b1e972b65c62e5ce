"""The committed demo segmenter (geoprep/models/demo_segmenter.onnx, made by
pipelines/train_demo_segmenter.py): its ONNX interface, its metadata, and its accuracy
on a fresh synthetic drive at full resolution, run through ``geoprep segment``."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest

from geoprep.models import DEMO_SEGMENTER as MODEL
from geoprep.schemas import load_schema
from geoprep.segment.categories import VOID, category_map
from geoprep.segment.onnx_export import METADATA_PREFIX
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.workdir import mask_path
from geoprep.stages.synth import run_synth

HELDOUT_SEEDS = (4242, 5000, 5001, 5002)
"""Drives the training script never renders (its training seeds 1-16, held-out 1000-1005)."""
MIN_ACCURACY = 0.95


@pytest.fixture(scope="module")
def session() -> ort.InferenceSession:
    return ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])


def preprocessing(session: ort.InferenceSession) -> dict:
    """The model's ``geoprep.*`` metadata, prefix removed, values parsed from JSON."""
    meta = session.get_modelmeta().custom_metadata_map
    return {key.removeprefix(METADATA_PREFIX): json.loads(value) for key, value in meta.items()}


def test_model_file_interface(session: ort.InferenceSession) -> None:
    assert MODEL.stat().st_size < 2 * 1024 * 1024
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert inp.name == "image" and inp.type == "tensor(float)"
    assert inp.shape[1] == 3 and all(isinstance(d, str) for d in inp.shape[2:])
    assert out.name == "logits" and out.shape[1] == 19
    logits = session.run(["logits"], {"image": np.zeros((1, 3, 64, 96), np.float32)})[0]
    assert logits.shape == (1, 19, 64, 96)


def test_metadata_keys_match_the_schema(session: ort.InferenceSession) -> None:
    meta = preprocessing(session)
    assert set(meta) == {k["name"] for k in load_schema("segmentation_model")["keys"]}
    assert meta["category_map"] == "cityscapes19" and meta["output"] == "logits"
    assert meta["color_order"] in ("RGB", "BGR")


def accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    """Share of the non-void ``truth`` pixels that ``pred`` gets right."""
    valid = truth != VOID
    return float(np.count_nonzero(pred[valid] == truth[valid]) / np.count_nonzero(valid))


def read_png(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_accuracy_on_heldout_synthetic_drives(tmp_path: Path) -> None:
    """Pixel accuracy over 2 frames of each held-out drive, through ``geoprep segment``."""
    categories = category_map("cityscapes19")
    truth, classes, masks = [], [], []
    for seed in HELDOUT_SEEDS:
        drive = run_synth(tmp_path / f"raw{seed}", frames=2, size=(1242, 375), seed=seed,
                          progress=False)
        work = tmp_path / f"work{seed}"
        run_segment(drive.root, work, SegmentOptions(model=MODEL, save_classes=True),
                    progress=False)
        for frame in range(drive.frames):
            truth.append(read_png(drive.truth_dir / "labels_02" / f"{frame:010d}.png"))
            classes.append(read_png(mask_path(work, drive.drive_dir.name, 2, frame, True)))
            masks.append(read_png(mask_path(work, drive.drive_dir.name, 2, frame)))
    truth, classes, masks = np.stack(truth), np.stack(classes), np.stack(masks)
    assert classes.shape == masks.shape == truth.shape == (8, 375, 1242)
    assert accuracy(classes, truth) >= MIN_ACCURACY
    assert accuracy(masks, categories.to_categories(truth)) >= MIN_ACCURACY
