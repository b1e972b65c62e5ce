"""pipelines/export_pspnet.py and pipelines/pspnet.py: PSPNet in the authors' release layout,
its checkpoints, and the checked single-file ONNX export (small inputs, ResNet-50)."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from geoprep.errors import GeoprepError
from geoprep.segment.onnx_export import max_abs_difference
from geoprep.stages.synth import run_synth
from tests.test_segment_binding import segment_variants

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
sys.path.insert(0, str(PIPELINES))
import export_pspnet  # noqa: E402
import pspnet  # noqa: E402

EXAMPLE = (65, 97)
"""Export example (height, width): 8k+1 like the release's crops, and not square."""
EXPECTED_METADATA = {
    "geoprep.color_order": "RGB", "geoprep.scale": 1 / 255,
    "geoprep.mean": [0.485, 0.456, 0.406], "geoprep.std": [0.229, 0.224, 0.225],
    "geoprep.category_map": "cityscapes19", "geoprep.pad_multiple": 8,
    "geoprep.output": "logits"}


def run_main(argv: list[str]) -> tuple[int, str, str]:
    """``export_pspnet.main(argv)`` in-process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = export_pspnet.main(argv)
    return status, out.getvalue(), err.getvalue()


def dims(value_info: onnx.ValueInfoProto) -> list[str | int]:
    """An ONNX input's / output's dims: names where symbolic, else sizes."""
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


def release_checkpoint(model: torch.nn.Module, path: Path) -> Path:
    """Save ``model`` as the release's train.py does: DataParallel keys, epoch, optimizer,
    in the pre-zip format of the PyTorch versions it was trained with (1.0-1.4)."""
    wrapped = torch.nn.DataParallel(model)
    optimizer = torch.optim.SGD(wrapped.parameters(), lr=0.01, momentum=0.9, weight_decay=1e-4)
    torch.save({"epoch": 200, "state_dict": wrapped.state_dict(),
                "optimizer": optimizer.state_dict()}, path, _use_new_zipfile_serialization=False)
    return path


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Run torch single-threaded here: these tensors are tiny, and where the second core is
    busy, torch's two-thread pool waits milliseconds per op (a forward: 1.2 s, not 0.07 s)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model() -> pspnet.PSPNet:
    """The CLI's untrained ResNet-50 model for ``--seed 0`` (eval mode)."""
    return export_pspnet.untrained_model(50, 19, seed=0)


@pytest.fixture(scope="module")
def other_model() -> pspnet.PSPNet:
    """Different weights (seed 1): a trained checkpoint's stand-in."""
    return export_pspnet.untrained_model(50, 19, seed=1)


@pytest.fixture(scope="module")
def checkpoint(other_model, tmp_path_factory) -> Path:
    """``other_model`` saved in the release's layout."""
    return release_checkpoint(other_model, tmp_path_factory.mktemp("ckpt") / "train_epoch_200.pth")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, int, str, str]:
    """The CLI's default (dynamic) export of random weights: (path, status, stdout, stderr)."""
    path = tmp_path_factory.mktemp("export") / "pspnet.onnx"
    status, out, err = run_main([str(path), "--layers", "50", "--height", str(EXAMPLE[0]),
                                 "--width", str(EXAMPLE[1]), "--seed", "0"])
    return path, status, out, err


@pytest.fixture(scope="module")
def fixed_export(checkpoint, tmp_path_factory) -> tuple[Path, int, str, str]:
    """The CLI's fixed-size export of ``checkpoint``: (path, status, stdout, stderr)."""
    path = tmp_path_factory.mktemp("fixed") / "fixed.onnx"
    status, out, err = run_main([str(path), "--checkpoint", str(checkpoint), "--layers", "50",
                                 "--height", "41", "--width", "49", "--fixed-size"])
    return path, status, out, err


# --- the model -------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 3, 17, 31), (2, 3, 24, 18)])
def test_logits_have_the_input_size_at_output_stride_8(model, shape):
    features = []
    hook = model.layer4.register_forward_hook(lambda m, i, o: features.append(o.shape))
    try:
        with torch.no_grad():
            logits = model(torch.randn(shape))
    finally:
        hook.remove()
    n, _, h, w = shape
    assert logits.shape == (n, 19, h, w)
    # the input is padded to 8k+1 first: 17 -> 17, 31 -> 33, 24 -> 25, 18 -> 25
    assert features == [(n, 2048, -(-(h - 1) // 8) + 1, -(-(w - 1) // 8) + 1)]


def test_other_sizes_are_the_release_on_the_mean_padded_8k1_image(model):
    assert [pspnet.padding_to_8k1(n) for n in (17, 18, 24, 25)] == [0, 7, 1, 0]
    image = torch.randn(1, 3, 18, 24)
    with torch.no_grad():
        padded = model(F.pad(image, (0, 1, 0, 7)))  # zeros: the mean colour once normalized
        torch.testing.assert_close(model(image), padded[..., :18, :24], rtol=0, atol=0)


def test_state_dict_has_the_release_layout(model):
    shapes = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    assert {
        "layer0.0.weight": (64, 3, 3, 3), "layer0.1.running_var": (64,),
        "layer0.3.weight": (64, 64, 3, 3), "layer0.6.weight": (128, 64, 3, 3),
        "layer0.7.num_batches_tracked": (),
        "layer1.0.conv1.weight": (64, 128, 1, 1), "layer1.0.downsample.0.weight": (256, 128, 1, 1),
        "layer2.0.conv2.weight": (128, 128, 3, 3), "layer3.5.bn3.weight": (1024,),
        "layer4.0.downsample.1.running_mean": (2048,), "layer4.2.conv3.weight": (2048, 512, 1, 1),
        "ppm.features.0.1.weight": (512, 2048, 1, 1), "ppm.features.3.2.bias": (512,),
        "cls.0.weight": (512, 4096, 3, 3), "cls.1.running_mean": (512,),
        "cls.4.weight": (19, 512, 1, 1), "cls.4.bias": (19,),
        "aux.0.weight": (256, 1024, 3, 3), "aux.4.weight": (19, 256, 1, 1), "aux.4.bias": (19,),
    }.items() <= shapes.items()
    assert not any(key.startswith(("layer3.6.", "layer4.3.", "ppm.features.4.")) for key in shapes)
    assert {k.split(".")[0] for k in shapes} == {"layer0", "layer1", "layer2", "layer3",
                                                  "layer4", "ppm", "cls", "aux"}


def test_resnet101_depth_and_the_dilations():
    deep = pspnet.PSPNet(101)
    assert len(deep.layer3) == 23 and "layer3.22.conv2.weight" in deep.state_dict()
    for stage, dilation in ((deep.layer3, 2), (deep.layer4, 4)):
        for block in stage:
            assert block.conv2.dilation == (dilation, dilation) and block.conv2.stride == (1, 1)
        assert stage[0].downsample[0].stride == (1, 1)
    assert deep.layer2[0].conv2.stride == (2, 2)
    with pytest.raises(GeoprepError, match="50, 101"):
        pspnet.PSPNet(34)


def test_pooling_equals_adaptive_average_pooling():
    for height, width in ((1, 1), (5, 7), (9, 13), (12, 12), (23, 30)):
        x = torch.randn(2, 4, height, width)
        for bins in pspnet.BINS:
            torch.testing.assert_close(pspnet.AdaptiveAvgPool(bins)(x),
                                       F.adaptive_avg_pool2d(x, bins))


# --- checkpoints -----------------------------------------------------------------------

def test_release_checkpoint_loads_strictly(checkpoint, other_model):
    raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    assert next(iter(raw["state_dict"])) == "module.layer0.0.weight"
    loaded = pspnet.PSPNet(50)
    pspnet.load_checkpoint(loaded, checkpoint)
    expected = other_model.state_dict()
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, expected[key]), key


def test_a_bare_state_dict_loads_too(model, tmp_path):
    path = tmp_path / "bare.pth"
    torch.save(model.state_dict(), path)
    loaded = pspnet.PSPNet(50)
    pspnet.load_checkpoint(loaded, path)
    assert torch.equal(loaded.cls[4].weight, model.cls[4].weight)


def test_mismatched_checkpoint_names_the_keys(model, tmp_path):
    state = {"module." + key: value for key, value in model.state_dict().items()}
    del state["module.aux.4.bias"]
    state["module.layer3.6.conv1.weight"] = torch.zeros(256, 1024, 1, 1)
    state["module.cls.4.weight"] = torch.zeros(150, 512, 1, 1)
    path = tmp_path / "ade20k.pth"
    torch.save({"state_dict": state}, path)
    with pytest.raises(GeoprepError) as caught:
        pspnet.load_checkpoint(pspnet.PSPNet(50), path)
    message = str(caught.value)
    assert message.startswith(f"{path}: checkpoint does not fit PSPNet-50 with 19 classes")
    for part in ("--layers and --classes", "missing keys (1): aux.4.bias",
                 "unexpected keys (1): layer3.6.conv1.weight",
                 "checkpoint != model (1): cls.4.weight (150, 512, 1, 1) != (19, 512, 1, 1)"):
        assert part in message


def test_unreadable_checkpoints(tmp_path):
    garbage, listing = tmp_path / "garbage.pth", tmp_path / "list.pth"
    garbage.write_bytes(b"not a checkpoint")
    torch.save([1, 2, 3], listing)
    with pytest.raises(GeoprepError, match="cannot read the checkpoint"):
        pspnet.load_checkpoint(pspnet.PSPNet(50), garbage)
    with pytest.raises(GeoprepError, match="not a PSPNet checkpoint"):
        pspnet.load_checkpoint(pspnet.PSPNet(50), listing)


# --- the export ------------------------------------------------------------------------

def test_export_is_one_file_with_symbolic_sizes(exported):
    path, status, _, err = exported
    assert status == 0, err
    assert [p.name for p in path.parent.iterdir()] == ["pspnet.onnx"]
    graph = onnx.load(str(path), load_external_data=False).graph
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in graph.initializer)
    assert [i.name for i in graph.input] == ["image"]
    assert [o.name for o in graph.output] == ["logits"]
    image, logits = dims(graph.input[0]), dims(graph.output[0])
    assert image[1] == 3 and logits[1] == 19
    assert all(isinstance(d, str) and d for d in (image[0], image[2], image[3]))
    assert (logits[0], logits[2], logits[3]) == (image[0], image[2], image[3])
    assert not any("aux" in t.name for t in graph.initializer)


def test_metadata_carries_the_preprocessing(exported):
    session = ort.InferenceSession(str(exported[0]), providers=["CPUExecutionProvider"])
    metadata = session.get_modelmeta().custom_metadata_map
    assert {key: json.loads(value) for key, value in metadata.items()} == EXPECTED_METADATA


def test_onnx_equals_torch_at_another_size(exported, model):
    inputs = torch.randn(1, 3, 40, 56)  # neither the example's nor the CLI check's size
    assert max_abs_difference(exported[0], model, inputs) <= 1e-3


def test_segment_masks_are_byte_identical_with_and_without_binding_and_batching(
        exported, tmp_path):
    """geoprep segment with the exported PSPNet-50 (random weights, 96x64 frames): I/O
    binding on/off x batches of 1 and 4 frames give the same mask bytes."""
    raw = run_synth(tmp_path / "raw", frames=3, size=(96, 64), seed=5, progress=False).root
    masks = segment_variants(exported[0], raw, tmp_path, cameras=(2,))
    reference = masks[False, 1]
    assert len(reference) == 3 * 2
    classes = cv2.imread(str(next(p for p in (tmp_path / "work-False-1" / "masks").rglob(
        "*.png") if "classes" in str(p))), cv2.IMREAD_UNCHANGED)
    assert len(np.unique(classes)) > 1  # not a constant mask
    for variant, got in masks.items():
        assert got == reference, variant


def test_cli_prints_the_difference_and_warns_of_random_weights(exported):
    _, _, out, err = exported
    match = re.search(r"logit difference: (\S+) on a 2x3x73x100 input \(limit 0.001\)", out)
    assert match and 0 < float(match.group(1)) <= 1e-3, out
    assert "RANDOM" in err and "UNTRAINED" in err
    assert "wrote" in out and "MiB" in out


def test_fixed_size_export_of_a_checkpoint(fixed_export, other_model):
    path, status, out, err = fixed_export
    assert status == 0, err
    assert "RANDOM" not in err and "logit difference" in out and "1x3x41x49" in out
    graph = onnx.load(str(path)).graph
    assert dims(graph.input[0]) == [1, 3, 41, 49] and dims(graph.output[0]) == [1, 19, 41, 49]
    bias = next(t for t in graph.initializer if t.name == "cls.4.bias")  # no BN folded in
    np.testing.assert_array_equal(onnx.numpy_helper.to_array(bias),
                                  other_model.cls[4].bias.detach().numpy())


@pytest.mark.parametrize("source, complaint", [
    ("exported", r"logits differ by \S+ > 0.001"),  # the seed-0 weights for --seed 1
    ("fixed_export", r"onnxruntime cannot run the export on a 2x3x41x36 input"),  # 41x49 only
], ids=["wrong-weights", "unrunnable"])
def test_failed_check_exits_nonzero_and_writes_nothing(source, complaint, request, tmp_path,
                                                       monkeypatch):
    wrong = request.getfixturevalue(source)[0]
    monkeypatch.setattr(export_pspnet, "export_onnx",
                        lambda model, example, path, *args, **kwargs: shutil.copy(wrong, path))
    path = tmp_path / "pspnet.onnx"
    path.write_bytes(b"the previous model")
    status, _, err = run_main([str(path), "--layers", "50", "--height", "33", "--width", "33",
                               "--seed", "1"])
    assert status == 1
    assert re.search(f"error: {re.escape(str(path))}: ONNX check failed: {complaint}", err), err
    assert "nothing written" in err
    assert path.read_bytes() == b"the previous model"
    assert [p.name for p in tmp_path.iterdir()] == ["pspnet.onnx"]


# --- the command line ------------------------------------------------------------------

def test_help_names_every_option():
    result = subprocess.run([sys.executable, str(PIPELINES / "export_pspnet.py"), "--help"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for option in ("OUT.onnx", "--checkpoint", "--layers", "--classes", "--height", "--width",
                   "--fixed-size", "--seed", "cityscapes19", "713", "UNTRAINED"):
        assert option in result.stdout


@pytest.mark.parametrize("argv", [["x.onnx", "--layers", "34"], ["x.onnx", "--height", "8"],
                                  []])
def test_bad_usage_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as caught:
        export_pspnet.main(argv)
    assert caught.value.code == 2


def test_category_map_follows_the_class_count():
    assert export_pspnet.category_map_for(19) == "cityscapes19"
    assert export_pspnet.category_map_for(150) == "ade20k"
    with pytest.raises(GeoprepError, match="cityscapes20 \\(20\\)"):
        export_pspnet.category_map_for(21)


def test_unknown_class_count_fails_before_exporting(tmp_path):
    status, _, err = run_main([str(tmp_path / "x.onnx"), "--classes", "21"])
    assert status == 1 and "no single category map has 21 classes" in err
    assert not list(tmp_path.iterdir())
