"""Class ids of bilinearly upsampled logits decided at the coarse resolution
(geoprep/segment/upsample.py) equal the argmax of onnxruntime's own ``Resize`` of the
logits, and a model ending in that ``Resize`` is cut before it on CPU with masks equal
to the argmax of the whole model's output."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import helper, numpy_helper

from geoprep.segment import upsample
from geoprep.segment.class_graph import trailing_resize
from geoprep.segment.inference import argmax_channels, classes_from_logits, predict_coarse
from geoprep.segment.model import load_model
from geoprep.segment.preprocess import pad_to_multiple, to_input
from geoprep.segment.upsample import distinct_classes, linear_taps, top_two, upsampled_argmax
from geoprep.stages.synth import run_synth
from tests.onnx_models import DYNAMIC, save, tensor

DEMO = Path(__file__).resolve().parents[1] / "geoprep" / "models" / "demo_segmenter.onnx"


def ort_resize_argmax(logits: np.ndarray, padded: tuple[int, int], size: tuple[int, int]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The reference: onnxruntime's Resize (linear, half-pixel) of (C, h, w) logits to
    ``padded``, cropped to ``size``; its argmax (first on ties) and a tie mask (top two
    equal to float precision)."""
    sizes = numpy_helper.from_array(np.array([1, logits.shape[0], *padded], np.int64), "sizes")
    node = helper.make_node("Resize", ["x", "", "", "sizes"], ["y"], mode="linear",
                            coordinate_transformation_mode="half_pixel")
    graph = helper.make_graph([node], "r", [tensor("x", [1, None, None, None])],
                              [tensor("y", [1, None, None, None])], initializer=[sizes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    session = onnxruntime.InferenceSession(model.SerializeToString(),
                                           providers=["CPUExecutionProvider"])
    up = session.run(["y"], {"x": logits[None]})[0][0][:, :size[0], :size[1]]
    top = np.sort(up, axis=0)
    return argmax_channels(up), top[-1] - top[-2] <= 1e-6 * (np.abs(top[-1]) + 1)


def regions(channels: int, height: int, width: int, seed: int) -> np.ndarray:
    """Smooth coarse logits with many class regions (a segmenter's, not noise)."""
    rng = np.random.default_rng(seed)
    coarse = rng.normal(size=(channels, max(2, height // 6), max(2, width // 6)))
    return np.stack([cv2.resize(c.astype(np.float32), (width, height),
                                interpolation=cv2.INTER_CUBIC) for c in coarse]) * 4


@pytest.mark.parametrize("shape,padded,size", [
    ((19, 24, 78), (96, 312), (94, 310)),      # x4, cropped (the demo segmenter)
    ((19, 12, 20), (96, 160), (96, 160)),      # x8
    ((7, 13, 17), (40, 61), (37, 60)),         # a fractional scale
    ((5, 1, 9), (4, 27), (4, 27)),             # one source row
])
def test_ids_equal_the_argmax_of_onnxruntimes_resize(shape, padded, size, monkeypatch):
    monkeypatch.setattr(upsample, "BORDER_LIMIT", 1.0)  # small maps: mostly borders
    logits = regions(*shape, seed=sum(shape))
    expected, tie = ort_resize_argmax(logits, padded, size)
    got = upsampled_argmax(logits, padded, size)
    assert got is not None and got.dtype == np.uint8 and got.shape == size
    assert not ((got != expected) & ~tie).any()
    assert len(np.unique(expected)) >= 2  # region borders really crossed


@settings(max_examples=60, deadline=None)
@given(channels=st.integers(2, 9), height=st.integers(1, 14), width=st.integers(1, 14),
       scale=st.tuples(st.floats(1.0, 9.0), st.floats(1.0, 9.0)),
       crop=st.tuples(st.floats(0.3, 1.0), st.floats(0.3, 1.0)), seed=st.integers(0, 10 ** 6),
       quantised=st.booleans())
def test_any_geometry_gives_the_argmax_of_onnxruntimes_resize(channels, height, width, scale,
                                                              crop, seed, quantised):
    """Blocks of every size (edges, fractional scales, crops) and taps of 2-4 distinct
    classes; quantised logits tie exactly (the first class wins, as argmax's)."""
    padded = (max(height, round(height * scale[0])), max(width, round(width * scale[1])))
    size = (max(1, round(padded[0] * crop[0])), max(1, round(padded[1] * crop[1])))
    logits = regions(channels, height, width, seed)
    if quantised:
        logits = np.round(logits)
    expected, tie = ort_resize_argmax(logits, padded, size)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(upsample, "BORDER_LIMIT", 1.0)  # small maps: mostly borders
        got = upsampled_argmax(logits, padded, size)
    assert got is not None and got.shape == size
    assert not ((got != expected) & ~tie).any()


def test_distinct_classes_ascending_then_the_largest_repeated():
    classes = np.array([[3, 1, 3, 1], [0, 0, 0, 5], [2, 7, 4, 9], [255, 255, 0, 0]], np.uint8)
    ordered, count = distinct_classes(classes)
    np.testing.assert_array_equal(count, [2, 2, 4, 2])
    np.testing.assert_array_equal(ordered, [[1, 3, 3, 3], [0, 5, 5, 5], [2, 4, 7, 9],
                                            [0, 255, 255, 255]])


def test_a_class_that_wins_no_tap_still_wins_between_them(monkeypatch):
    """Taps of classes 0 and 1 with class 2 a close second at both: halfway, 2 wins."""
    monkeypatch.setattr(upsample, "BORDER_LIMIT", 1.0)
    logits = np.full((3, 2, 2), -5.0, np.float32)
    logits[0, :, 0], logits[1, :, 1] = 10.0, 10.0   # left column class 0, right class 1
    logits[1, :, 0], logits[0, :, 1] = 0.0, 0.0
    logits[2] = 9.0                                  # never the largest at a tap
    expected, _ = ort_resize_argmax(logits, (8, 8), (8, 8))
    assert (expected == 2).any()
    np.testing.assert_array_equal(upsampled_argmax(logits, (8, 8), (8, 8)), expected)


def test_exact_ties_take_the_first_class_as_argmax_does(monkeypatch):
    monkeypatch.setattr(upsample, "BORDER_LIMIT", 1.0)
    rng = np.random.default_rng(5)
    logits = rng.integers(0, 3, (6, 10, 14)).astype(np.float32)  # ties everywhere
    got = upsampled_argmax(logits, (40, 56), (40, 56))
    expected, _ = ort_resize_argmax(logits, (40, 56), (40, 56))
    np.testing.assert_array_equal(got, expected)


def test_noisy_logits_are_left_to_the_whole_upsampling():
    logits = np.random.default_rng(1).normal(size=(19, 30, 40)).astype(np.float32)
    assert upsampled_argmax(logits, (120, 160), (120, 160)) is None  # BORDER_LIMIT
    expected, tie = ort_resize_argmax(logits, (120, 160), (120, 160))
    assert not ((classes_from_logits(logits, (120, 160), (120, 160)) != expected) & ~tie).any()


def test_taps_and_top_two_on_hand_cases():
    i0, i1, w0, w1 = linear_taps(8, 2, 8)  # x4: output 0, 1 clamp to source 0
    np.testing.assert_array_equal(i0, [0, 0, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(i1, [1, 1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(w1, [0, 0, 0.125, 0.375, 0.625, 0.875, 0.5, 0.5])
    np.testing.assert_allclose(w0 + w1, np.where(i0 == i1, 1.0, 1.0))
    index, second = top_two(np.array([[[1.0, 3.0]], [[3.0, 3.0]], [[2.0, -1.0]]], np.float32))
    np.testing.assert_array_equal(index, [[1, 0]])
    np.testing.assert_array_equal(second, [[2.0, 3.0]])


def _resize_model(path: Path, mode: bytes, factor: int) -> Path:
    """A 1x1 conv to 5 classes at 1/4 resolution, then its own Resize by ``factor``."""
    weight = np.random.default_rng(0).normal(size=(5, 3, 1, 1)).astype(np.float32)
    scales = numpy_helper.from_array(np.array([1, 1, factor, factor], np.float32), "scales")
    nodes = [helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[4, 4],
                              strides=[4, 4]),
             helper.make_node("Conv", ["pooled", "W"], ["coarse"]),
             helper.make_node("Resize", ["coarse", "", "scales"], ["logits"], mode="linear",
                              coordinate_transformation_mode=mode)]
    return save(nodes, [tensor("image", DYNAMIC)], [tensor("logits", ["n", 5, None, None])],
                path, [numpy_helper.from_array(weight, "W"), scales],
                {"geoprep.pad_multiple": "4"})


@pytest.mark.parametrize("mode,factor,cut", [(b"half_pixel", 4, True),
                                             (b"align_corners", 4, False),
                                             (b"half_pixel", 2, False)])  # not to input size
def test_only_an_upsampling_to_the_input_that_the_numpy_path_reproduces_is_cut(
        tmp_path, mode, factor, cut):
    path = _resize_model(tmp_path / "m.onnx", mode, factor)
    model = load_model(path, threads=1)
    assert (model.coarse_output == "coarse") == cut
    assert trailing_resize(onnx.load(str(path)).graph, "logits") == (
        "coarse" if mode == b"half_pixel" else None)
    assert model.class_ids != cut  # not cut: the class-ids graph, as before
    batch = np.random.default_rng(2).normal(size=(1, 3, 40, 64)).astype(np.float32)
    whole = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    if cut:
        coarse, padded = predict_coarse(model, batch)
        assert coarse.shape == (1, 5, 10, 16) and padded == (40, 64)
        expected = argmax_channels(whole.run(["logits"], {"image": batch})[0][0])
        np.testing.assert_array_equal(classes_from_logits(coarse[0], padded, (40, 64)),
                                      expected)


def test_demo_masks_equal_the_argmax_of_the_whole_models_output(tmp_path):
    """The demo segmenter is cut on CPU; its class ids on synthetic street frames equal
    the argmax of the uncut model's full-size logits except at float ties."""
    model = load_model(DEMO, threads=1)
    assert model.coarse_output is not None and not model.class_ids
    synth = run_synth(tmp_path / "raw", frames=2, size=(1242, 375), seed=7, progress=False)
    images = np.stack([cv2.imread(str(p)) for p in
                       sorted((synth.drive_dir / "image_02" / "data").glob("*.png"))])
    batch = to_input(images, model.preprocess)
    padded = pad_to_multiple(batch, model.preprocess.pad_multiple)
    whole = onnxruntime.InferenceSession(str(DEMO), providers=["CPUExecutionProvider"])
    full = whole.run([model.output_name], {model.input_name: padded})[0]
    coarse, target = predict_coarse(model, batch)
    for logits, small in zip(full, coarse):
        expected = argmax_channels(logits)[:375, :1242]
        top = np.sort(logits[:, :375, :1242], axis=0)
        tie = top[-1] - top[-2] <= 1e-6 * (np.abs(top[-1]) + 1)
        got = upsample.upsampled_argmax(small, target, (375, 1242))
        assert got is not None  # a real segmenter: decided at the coarse resolution
        assert not ((got != expected) & ~tie).any()
        assert len(np.unique(expected)) >= 5


@pytest.mark.parametrize("coarse,padded,size,shared", [
    ((24, 78), (96, 312), (94, 310), True),     # x4: a first, inner and last kind an axis
    ((37, 41), (96, 160), (96, 160), False),    # no integer scale: a kind for most rows
])
def test_cells_of_one_kind_have_the_same_block_of_weights(coarse, padded, size, shared):
    grid = upsample.geometry(coarse, padded, size)
    assert grid.shared == shared
    weights = [w.reshape(size) for w in grid.weights]
    for axis, (kind, start, count) in enumerate(((grid.row_kind, grid.row_start, grid.row_count),
                                                 (grid.col_kind, grid.col_start, grid.col_count))):
        assert len(np.unique(kind)) == grid.kinds[axis]
        for k in np.unique(kind):
            blocks = {(int(count[i]), *(np.take(w, np.arange(start[i], start[i] + count[i]),
                                                axis=axis).tobytes() for w in weights))
                      for i in np.nonzero(kind == k)[0]}
            assert len(blocks) == 1  # one count and one set of weights per kind
