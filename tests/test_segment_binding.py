"""onnxruntime I/O binding and batching in ``geoprep segment``: masks byte-identical with
and without them, the provider decides where buffers live, and a session that refuses
the binding falls back to ``session.run``. (The CUDA branch runs here against a stand-in
for onnxruntime's OrtValue: no GPU on this machine.)"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnxruntime
import pytest

from geoprep.errors import GeoprepError
from geoprep.segment import binding
from geoprep.segment.binding import Binder, binding_device, make_binder
from geoprep.segment.inference import predict_classes
from geoprep.segment.model import load_model
from geoprep.segment.sessions import cached_model
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.stages.synth import run_synth
from tests.onnx_models import colour_classes, identity

DEMO = Path(__file__).resolve().parents[1] / "geoprep" / "models" / "demo_segmenter.onnx"


def mask_bytes(workdir: Path) -> dict[str, bytes]:
    """Every mask PNG under ``workdir/masks`` (category and class ids), by relative path."""
    root = workdir / "masks"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.png"))}


def segment_variants(model: Path, raw: Path, tmp_path: Path, cameras=(2, 3)
                     ) -> dict[tuple[bool, int], dict]:
    """The masks of ``raw`` with I/O binding on/off and batches of 1 and 4 frames."""
    masks = {}
    for io_binding in (True, False):
        for batch in (1, 4):
            options = SegmentOptions(model=model, threads=1, batch=batch, io_binding=io_binding,
                                     save_classes=True, cameras=cameras)
            work = tmp_path / f"work-{io_binding}-{batch}"
            run_segment(raw, work, options, progress=False)
            loaded = cached_model(options.spec)
            binder = loaded.binder  # none for a model cut before its upsampling (CPU)
            assert (binder is not None and binder.device == "cpu" and not binder.disabled) \
                == (io_binding and loaded.coarse_output is None)
            masks[io_binding, batch] = mask_bytes(work)
    return masks


def test_demo_masks_are_byte_identical_with_and_without_binding_and_batching(tmp_path):
    raw = run_synth(tmp_path / "raw", frames=5, size=(250, 94), seed=3, progress=False).root
    masks = segment_variants(DEMO, raw, tmp_path)
    reference = masks[False, 1]  # session.run, one frame at a time
    assert len(reference) == 5 * 2 * 2  # 5 frames x 2 cameras x (categories, class ids)
    for variant, got in masks.items():
        assert got == reference, variant


@pytest.mark.parametrize("providers,device", [
    (["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"], "cuda"),
    (["CUDAExecutionProvider", "CPUExecutionProvider"], "cuda"),
    (["CPUExecutionProvider"], "cpu"),
    (["DmlExecutionProvider", "CPUExecutionProvider"], None),
    (["OpenVINOExecutionProvider", "CPUExecutionProvider"], None),
    ([], None)])
def test_the_first_provider_decides_where_buffers_live(providers, device):
    assert binding_device(providers) == device
    binder = make_binder(object(), "image", providers)
    assert (binder.device if binder else None) == device


class FakeOrtValue:
    """Stands in for ``onnxruntime.OrtValue`` on a device: records allocations and
    copies, and holds the values as NumPy."""

    allocated: list[tuple] = []

    def __init__(self, value: np.ndarray, device: str):
        self.value, self.device, self.copies_to_host = value, device, 0

    @classmethod
    def ortvalue_from_shape_and_type(cls, shape, dtype, device, device_id):
        cls.allocated.append((tuple(shape), np.dtype(dtype), device, device_id))
        return cls(np.zeros(shape, dtype), device)

    def update_inplace(self, array: np.ndarray) -> None:
        assert array.shape == self.value.shape
        self.value[...] = array

    def numpy(self) -> np.ndarray:
        self.copies_to_host += 1
        return self.value.copy()


class FakeBinding:
    def __init__(self):
        self.inputs, self.outputs = {}, {}

    def bind_ortvalue_input(self, name, value):
        self.inputs[name] = value

    def bind_ortvalue_output(self, name, value):
        self.outputs[name] = value


class FakeCudaSession:
    """A 'model' whose class id is 1 where channel 0 > 0, run on fake device buffers."""

    def __init__(self):
        self.runs = 0

    def io_binding(self):
        return FakeBinding()

    def run_with_iobinding(self, bound: FakeBinding) -> None:
        self.runs += 1
        assert all(v.device == "cuda" for v in (*bound.inputs.values(), *bound.outputs.values()))
        image = bound.inputs["image"].value
        bound.outputs[binding.CLASS_OUTPUT].value[...] = image[:, 0] > 0
        bound.outputs[binding.NONFINITE_OUTPUT].value[...] = 0


def test_cuda_binding_keeps_buffers_on_the_device_and_reuses_them(monkeypatch):
    FakeOrtValue.allocated = []
    monkeypatch.setattr(onnxruntime, "OrtValue", FakeOrtValue)
    session = FakeCudaSession()
    binder = make_binder(session, "image", ["CUDAExecutionProvider", "CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    for shape in [(2, 3, 8, 16)] * 3 + [(1, 3, 4, 4)]:
        batch = rng.normal(size=shape).astype(np.float32)
        ids, nonfinite = binder.run(batch)
        assert ids.dtype == np.uint8 and np.array_equal(ids, batch[:, 0] > 0) and not nonfinite
    # input, ids and flag allocated on the GPU once per input shape, not per batch
    assert FakeOrtValue.allocated == [
        ((2, 8, 16), np.uint8, "cuda", 0), ((), np.float32, "cuda", 0),
        ((2, 3, 8, 16), np.float32, "cuda", 0),
        ((1, 4, 4), np.uint8, "cuda", 0), ((), np.float32, "cuda", 0),
        ((1, 3, 4, 4), np.float32, "cuda", 0)]
    assert session.runs == 4
    slot = binder._local.slots[(2, 3, 8, 16)]
    assert slot.ids.copies_to_host == 3 and slot.host is None  # one copy a batch


def test_cpu_binding_returns_a_copy_of_the_reused_buffer(tmp_path):
    model = load_model(colour_classes(tmp_path / "m.onnx"), threads=1)
    assert model.binder is not None and model.binder.device == "cpu"
    rng = np.random.default_rng(1)
    first_batch, second_batch = (rng.normal(size=(2, 3, 8, 8)).astype(np.float32)
                                 for _ in range(2))
    first = predict_classes(model, first_batch)
    kept = first.copy()
    second = predict_classes(model, second_batch)
    assert np.array_equal(first, kept)  # the second batch did not write into the first's ids
    assert not np.array_equal(first, second)
    plain = load_model(tmp_path / "m.onnx", threads=1, io_binding=False)
    assert plain.binder is None
    assert np.array_equal(predict_classes(plain, first_batch), first)


def test_a_session_refusing_the_binding_falls_back_to_session_run(tmp_path, monkeypatch,
                                                                  caplog):
    model = load_model(colour_classes(tmp_path / "m.onnx"), threads=1)
    batch = np.random.default_rng(2).normal(size=(3, 3, 8, 8)).astype(np.float32)
    expected = predict_classes(model, batch)

    def refuse(self, batch):
        raise RuntimeError("binding not supported by this provider")

    monkeypatch.setattr(Binder, "run", refuse)
    with caplog.at_level(logging.WARNING):
        assert np.array_equal(predict_classes(model, batch), expected)
    assert model.binder.disabled
    assert "I/O binding failed on m.onnx (binding not supported" in caplog.text


def test_fixed_batch_models_take_the_last_partial_batch(tmp_path):
    fixed = load_model(colour_classes(tmp_path / "b2.onnx", shape=[2, 3, "h", "w"]), threads=1)
    dynamic = load_model(colour_classes(tmp_path / "dyn.onnx"), threads=1)
    assert fixed.fixed_batch == 2 and dynamic.fixed_batch is None
    batch = np.random.default_rng(3).normal(size=(5, 3, 8, 8)).astype(np.float32)
    assert np.array_equal(predict_classes(fixed, batch), predict_classes(dynamic, batch))


def test_one_infinite_logit_is_an_error_and_huge_finite_ones_are_not(tmp_path):
    model = load_model(identity(tmp_path / "id.onnx"), threads=1)
    batch = np.zeros((2, 3, 8, 8), np.float32)
    batch[1, 2, 5, 5] = np.inf
    with pytest.raises(GeoprepError, match=r"NaN or inf \(1 of its values\)"):
        predict_classes(model, batch)
    huge = np.full((1, 3, 8, 8), 3e38, np.float32)  # the graph's sum overflows
    huge[0, 1] = 3.3e38
    assert (predict_classes(model, huge) == 1).all()


def test_cli_no_io_binding_reaches_the_session_and_changes_no_byte(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import geoprep.stages.segment as stage
    from geoprep.cli import app

    raw = run_synth(tmp_path / "raw", frames=2, size=(128, 64), seed=4, progress=False).root
    seen, real = [], stage.run_segment

    def recording(raw_root, workdir, options, **kwargs):
        seen.append(options.io_binding)
        summary = real(raw_root, workdir, options, **kwargs)
        loaded = cached_model(options.spec)
        assert options.spec.io_binding == options.io_binding
        assert (loaded.binder is not None) == (options.io_binding and not loaded.coarse_output)
        return summary

    monkeypatch.setattr(stage, "run_segment", recording)
    for flag, work in (([], "on"), (["--no-io-binding"], "off")):
        result = CliRunner().invoke(app, ["segment", str(raw), "--model", "demo", "-w",
                                          str(tmp_path / work), "--threads", "1", "-q", *flag])
        assert result.exit_code == 0, result.output
    assert seen == [True, False]
    assert mask_bytes(tmp_path / "on") == mask_bytes(tmp_path / "off") != {}
