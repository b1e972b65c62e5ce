"""geoprep segment with models whose output is known."""

import json
import re

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.segment.categories import VOID, category_map, map_names
from geoprep.segment.inference import (argmax_channels, classes_from_logits, predict_coarse,
                                       predict_logits, resize_maps)
from geoprep.segment.model import load_model
from geoprep.segment.preprocess import Preprocess, to_input
from geoprep.workdir import mask_path
from geoprep.stages.synth import run_synth
from tests import onnx_models

PAPER = {"flat": ["road", "sidewalk"], "human": ["person", "rider"],
         "vehicle": ["car", "truck", "bus", "train", "motorcycle", "bicycle"],
         "construction": ["building", "wall", "fence"],
         "object": ["pole", "traffic light", "traffic sign"],
         "nature": ["vegetation", "terrain"], "sky": ["sky"]}


def test_cityscapes_map_is_the_papers_grouping_class_by_class():
    cmap = category_map("cityscapes19")
    assert cmap.categories == tuple(PAPER)
    assert cmap.num_classes == 19
    for index, name in enumerate(cmap.class_names):
        expected = [c for c, members in PAPER.items() if name in members]
        assert len(expected) == 1, name
        assert cmap.categories[cmap.lut[index]] == expected[0]
    assert (cmap.lut[19:] == VOID).all()
    twenty = category_map("cityscapes20")
    assert twenty.lut[19] == VOID and (twenty.lut[:19] == cmap.lut[:19]).all()
    ade = category_map("ade20k")
    assert ade.categories == ("floor", "ceiling", "wall", "window", "door", "building",
                              "chair", "cabinet", "desk", "table")
    assert ade.num_classes == 150 and ade.class_names[3] == "floor"
    assert ade.categories[ade.lut[ade.class_names.index("windowpane")]] == "window"
    assert ade.lut[ade.class_names.index("sky")] == VOID
    assert set(map_names()) == {"cityscapes19", "cityscapes20", "ade20k"}


def test_preprocessing_flags_change_the_input_as_documented(tmp_path):
    model_path = onnx_models.identity(tmp_path / "id.onnx")
    image = np.zeros((1, 4, 6, 3), dtype=np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 10, 100, 200  # B, G, R
    for overrides, expected in [
        ({}, [(200 / 255 - 0.485) / 0.229, (100 / 255 - 0.456) / 0.224,
              (10 / 255 - 0.406) / 0.225]),
        ({"color_order": "BGR", "scale": 1.0, "mean": (0, 0, 0), "std": (1, 1, 1)},
         [10, 100, 200]),
        ({"scale": 2.0, "mean": (1, 2, 3), "std": (2, 4, 8)},
         [(400 - 1) / 2, (200 - 2) / 4, (20 - 3) / 8]),
    ]:
        model = load_model(model_path, overrides=overrides)
        out = predict_logits(model, to_input(image, model.preprocess))
        assert out.shape == (1, 3, 4, 6)
        np.testing.assert_allclose(out[0, :, 2, 3], expected, rtol=1e-6)


def test_metadata_preprocessing_travels_with_the_model(tmp_path):
    meta = {"geoprep.color_order": '"BGR"', "geoprep.scale": "1.0", "geoprep.mean": "[0,0,0]",
            "geoprep.std": "[1,1,1]", "geoprep.category_map": '"cityscapes20"'}
    model = load_model(onnx_models.identity(tmp_path / "m.onnx", metadata=meta))
    assert model.preprocess == Preprocess(color_order="BGR", scale=1.0, mean=(0, 0, 0),
                                          std=(1, 1, 1), category_map="cityscapes20")
    flag = load_model(tmp_path / "m.onnx", overrides={"scale": 0.5})
    assert flag.preprocess.scale == 0.5 and flag.preprocess.color_order == "BGR"


def _regions(height=64, width=96):
    """Red left third, green middle, blue right (BGR image) and the expected classes."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[:, :32] = (0, 0, 255)
    image[:, 32:64] = (0, 255, 0)
    image[:, 64:] = (255, 0, 0)
    classes = np.zeros((height, width), dtype=np.uint8)
    classes[:, :32], classes[:, 32:64], classes[:, 64:] = 13, 8, 10  # car, vegetation, sky
    return image, classes


@pytest.mark.parametrize("pool", [1, 4])
def test_masks_of_a_known_model_are_exact(tmp_path, pool):
    """Direct and downsampled (bilinearly upsampled) outputs give the exact regions."""
    model = load_model(onnx_models.colour_classes(tmp_path / "c.onnx", pool=pool))
    image, expected = _regions()
    classes = predict_logits(model, to_input(image[None], model.preprocess)).argmax(1)[0]
    np.testing.assert_array_equal(classes, expected)
    categories = model.categories.to_categories(classes.astype(np.uint8))
    assert set(np.unique(categories)) == {2, 5, 6}  # vehicle, nature, sky


def test_argmax_channels_equals_numpy_including_ties():
    rng = np.random.default_rng(3)
    logits = rng.integers(0, 4, (19, 37, 53)).astype(np.float32)  # many ties
    np.testing.assert_array_equal(argmax_channels(logits), logits.argmax(0))
    logits = rng.standard_normal((7, 20, 30)).astype(np.float32)
    np.testing.assert_array_equal(argmax_channels(logits), logits.argmax(0))


def test_coarse_logits_upsampled_in_the_workers_give_the_direct_classes(tmp_path):
    """What ``geoprep segment`` does in its threads equals argmax of the full logits."""
    model = load_model(onnx_models.colour_classes(tmp_path / "c.onnx", pool=8),
                       overrides={"pad_multiple": 8})
    image, _ = _regions(height=61, width=93)
    batch = to_input(image[None], model.preprocess)
    coarse, padded = predict_coarse(model, batch)
    assert padded == (64, 96) and coarse.shape == (1, 19, 8, 12)
    np.testing.assert_array_equal(classes_from_logits(coarse[0], padded, (61, 93)),
                                  predict_logits(model, batch).argmax(1)[0])


def test_fixed_size_model_slide_and_resize_paths_agree_with_a_direct_reference(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (1, 150, 200, 3), dtype=np.uint8)
    fixed = load_model(onnx_models.identity(tmp_path / "fixed.onnx", shape=[1, 3, 64, 96]))
    assert fixed.fixed_size == (64, 96) and fixed.fixed_batch == 1
    batch = to_input(np.concatenate([image, image[:, ::-1]]), fixed.preprocess)
    np.testing.assert_allclose(predict_logits(fixed, batch, "slide"), batch, atol=1e-6)
    reference = np.stack([resize_maps(resize_maps(b, (64, 96)), (150, 200)) for b in batch])
    np.testing.assert_allclose(predict_logits(fixed, batch, "resize"), reference, atol=1e-6)
    small = batch[:, :, :40, :50]  # smaller than the model: padded, then cropped back
    np.testing.assert_allclose(predict_logits(fixed, small, "slide"), small, atol=1e-6)


def test_dynamic_models_are_padded_to_the_multiple(tmp_path):
    model = load_model(onnx_models.colour_classes(tmp_path / "c.onnx", pool=8),
                       overrides={"pad_multiple": 8})
    image, expected = _regions(height=61, width=93)
    logits = predict_logits(model, to_input(image[None], model.preprocess))
    assert logits.shape == (1, 19, 61, 93)
    assert (logits.argmax(1)[0] == expected[:61, :93]).mean() > 0.95


def _not_onnx(path):
    path.write_bytes(b"not a model")
    return path


@pytest.mark.parametrize("build, message", [
    (_not_onnx, "not a loadable ONNX model"),
    (onnx_models.flat_output, "must be (N, C, h, w)"),
    (lambda p: onnx_models.colour_classes(p, num_classes=25), "outputs 25 classes but "
                                                                "category map 'cityscapes19'"),
])
def test_models_that_break_the_contract_are_refused(tmp_path, build, message):
    path = build(tmp_path / "bad.onnx")
    with pytest.raises(GeoprepError, match=re.escape(message)) as info:
        load_model(path)
    assert str(path) in str(info.value)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return run_synth(tmp_path_factory.mktemp("seg") / "raw", frames=4, size=(128, 64), seed=2,
                     progress=False)


def _segment(raw, workdir, model, *extra):
    return CliRunner().invoke(app, ["segment", str(raw), "--model", str(model), "-w",
                                    str(workdir), "-q", "--batch", "3", *extra])


def test_stage_writes_masks_resumes_and_records_fractions(drive, tmp_path):
    model = onnx_models.colour_classes(tmp_path / "c.onnx")
    result = _segment(drive.root, tmp_path / "w", model, "--camera", "both", "--save-classes",
                      "--preview", "1")
    assert result.exit_code == 0, result.output
    name = drive.drive_dir.name
    mask = cv2.imread(str(mask_path(tmp_path / "w", name, 3, 2)), cv2.IMREAD_UNCHANGED)
    classes = cv2.imread(str(mask_path(tmp_path / "w", name, 3, 2, classes=True)),
                         cv2.IMREAD_UNCHANGED)
    assert mask.shape == (64, 128) and mask.dtype == np.uint8
    np.testing.assert_array_equal(mask, category_map("cityscapes19").to_categories(classes))
    image = cv2.imread(str(drive.drive_dir / "image_03" / "data" / "0000000002.png"))
    model_obj = load_model(model)
    direct = predict_logits(model_obj, to_input(image[None], model_obj.preprocess)).argmax(1)[0]
    np.testing.assert_array_equal(classes, direct)
    report = json.loads((tmp_path / "w" / "masks" / "report.json").read_text())
    fractions = report["category_fractions"][name]
    assert abs(sum(fractions.values()) - 1) < 1e-9 and report["written"] == 8
    again = _segment(drive.root, tmp_path / "w", model, "--camera", "both", "--save-classes")
    assert "wrote 0 mask(s), 8 already done" in again.output
    other = onnx_models.colour_classes(tmp_path / "o.onnx", classes=(0, 1, 2))
    refused = _segment(drive.root, tmp_path / "w", other)
    assert refused.exit_code == 1 and "--force" in refused.output


def test_corrupt_image_fails_or_is_skipped(drive, tmp_path):
    import shutil

    raw = tmp_path / "raw"
    shutil.copytree(drive.root, raw)
    bad = next((raw / drive.date_dir.name).glob("*/image_02/data/0000000001.png"))
    bad.write_bytes(b"\x89PNG broken")
    model = onnx_models.colour_classes(tmp_path / "c.onnx")
    failed = _segment(raw, tmp_path / "w", model)
    assert failed.exit_code == 1 and f"{bad}: not a PNG file" in failed.output
    skipped = _segment(raw, tmp_path / "w", model, "--on-error", "skip")
    assert skipped.exit_code == 0 and "skipped 1 image(s)" in skipped.output
    report = json.loads((tmp_path / "w" / "masks" / "report.json").read_text())
    assert [s["path"] for s in report["skipped"]] == [str(bad)]
    name = drive.drive_dir.name
    assert mask_path(tmp_path / "w", name, 2, 0).exists()
    assert not mask_path(tmp_path / "w", name, 2, 1).exists()
