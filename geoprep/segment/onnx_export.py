"""Export torch segmentation models to single-file ONNX with geoprep's metadata.

Needs the ``export`` extra (``onnx``, ``onnxscript``: torch's default exporter). The
model must map (N, 3, H, W) float32 ``image`` to (N, C, h, w) ``logits``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_path
from geoprep.schemas import load_schema
from geoprep.segment.preprocess import METADATA_PREFIX

INPUT_NAME, OUTPUT_NAME = "image", "logits"


def metadata_props(preprocess: dict[str, Any]) -> dict[str, str]:
    """``metadata_props`` entries (JSON values) for ``preprocess``; unknown keys raise.

    Keys are those of ``schemas/segmentation_model.json``; missing ones get defaults.
    """
    keys = {k["name"]: k["default"] for k in load_schema("segmentation_model")["keys"]}
    unknown = set(preprocess) - set(keys)
    if unknown:
        raise GeoprepError(f"unknown preprocessing keys {sorted(unknown)}; known: {sorted(keys)}")
    return {METADATA_PREFIX + k: json.dumps(preprocess.get(k, default))
            for k, default in keys.items()}


def export_onnx(model, example, path: str | Path, preprocess: dict[str, Any],
                dynamic_hw: bool = True) -> Path:
    """Export ``model`` (a torch.nn.Module) to one self-contained ONNX file at ``path``.

    Args:
        model: maps (N, 3, H, W) float32 to (N, C, h, w) logits; exported in eval mode.
        example: a (1, 3, H, W) torch tensor to trace with.
        path: the ``.onnx`` output (written atomically; no ``.onnx.data`` sidecar).
        preprocess: preprocessing written to ``metadata_props`` (see :func:`metadata_props`).
        dynamic_hw: leave N, H and W symbolic (else the example's H, W are baked in).
    """
    import onnx
    import torch

    path = Path(path)
    model = model.eval()
    dims = None
    if dynamic_hw:
        dims = ({0: torch.export.Dim("batch"), 2: torch.export.Dim("height"),
                 3: torch.export.Dim("width")},)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "model.onnx"
        with torch.no_grad():
            torch.onnx.export(model, (example,), str(raw), dynamo=True, external_data=False,
                              input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                              dynamic_shapes=dims, verbose=False)
        proto = onnx.load(str(raw))
    del proto.metadata_props[:]
    for key, value in sorted(metadata_props(preprocess).items()):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    with atomic_path(path) as tmp_path:
        onnx.save(proto, str(tmp_path))
    return path


def max_abs_difference(path: str | Path, model, inputs) -> float:
    """Largest |onnxruntime - torch| over the logits of ``inputs`` ((N, 3, H, W) tensor)."""
    import onnxruntime as ort
    import torch

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        expected = model.eval()(inputs).numpy()
    got = session.run([OUTPUT_NAME], {INPUT_NAME: inputs.numpy().astype(np.float32)})[0]
    if got.shape != expected.shape:
        raise GeoprepError(f"ONNX output shape {got.shape} differs from torch {expected.shape}",
                           path)
    return float(np.abs(got - expected).max())
