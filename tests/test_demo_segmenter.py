"""The committed demo segmenter (geoprep/models/demo_segmenter.onnx, made by
pipelines/train_demo_segmenter.py): its ONNX interface, its metadata, and its accuracy
on a fresh synthetic drive at full resolution, run the way ``geoprep segment`` runs it
(preprocessing read from the model's metadata_props)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest

from geoprep.schemas import load_schema
from geoprep.segment.categories import VOID
from geoprep.segment.onnx_export import METADATA_PREFIX
from geoprep.stages.synth import run_synth

MODEL = Path(__file__).resolve().parents[1] / "geoprep" / "models" / "demo_segmenter.onnx"
HELDOUT_SEED = 4242
"""Never rendered by the training script (training seeds 1-6, its held-out seed 1000)."""
MIN_ACCURACY = 0.95


@pytest.fixture(scope="module")
def session() -> ort.InferenceSession:
    return ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])


def preprocessing(session: ort.InferenceSession) -> dict:
    """The model's ``geoprep.*`` metadata, prefix removed, values parsed from JSON."""
    meta = session.get_modelmeta().custom_metadata_map
    return {key.removeprefix(METADATA_PREFIX): json.loads(value) for key, value in meta.items()}


def segment(session: ort.InferenceSession, bgr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR (as cv2 reads it) -> (H, W) uint8 argmax class ids."""
    meta = preprocessing(session)
    image = bgr[..., ::-1] if meta["color_order"] == "RGB" else bgr
    x = (image.astype(np.float32) * meta["scale"] - np.float32(meta["mean"])) \
        / np.float32(meta["std"])
    h, w = x.shape[:2]
    multiple = meta["pad_multiple"]
    x = np.pad(x, ((0, -h % multiple), (0, -w % multiple), (0, 0)), mode="edge")
    logits = session.run(["logits"], {"image": x.transpose(2, 0, 1)[None]})[0]
    return logits[0, :, :h, :w].argmax(0).astype(np.uint8)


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


def test_accuracy_on_a_heldout_synthetic_drive(session: ort.InferenceSession,
                                               tmp_path: Path) -> None:
    drive = run_synth(tmp_path, frames=3, size=(1242, 375), seed=HELDOUT_SEED, progress=False)
    correct = total = 0
    for frame in range(drive.frames):
        name = f"{frame:010d}.png"
        bgr = cv2.imread(str(drive.drive_dir / "image_02" / "data" / name), cv2.IMREAD_COLOR)
        truth = cv2.imread(str(drive.truth_dir / "labels_02" / name), cv2.IMREAD_UNCHANGED)
        pred = segment(session, bgr)
        assert pred.shape == truth.shape == (375, 1242)
        valid = truth != VOID
        correct += int(np.count_nonzero(pred[valid] == truth[valid]))
        total += int(np.count_nonzero(valid))
    assert correct / total >= MIN_ACCURACY
