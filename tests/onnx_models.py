"""Tiny ONNX models with known outputs, built with onnx.helper, for segmentation tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

DYNAMIC = ["n", 3, "h", "w"]


def save(nodes, inputs, outputs, path: Path, initializers=(), metadata=None) -> Path:
    graph = helper.make_graph(nodes, "test", inputs, outputs, initializer=list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def tensor(name: str, shape, kind=TensorProto.FLOAT):
    return helper.make_tensor_value_info(name, kind, shape)


def identity(path: Path, shape=DYNAMIC, metadata=None) -> Path:
    """Returns its input: 3 'classes' (the normalised channels)."""
    return save([helper.make_node("Identity", ["image"], ["logits"])],
                [tensor("image", shape)], [tensor("logits", shape)], path, metadata=metadata)


def colour_classes(path: Path, classes=(13, 8, 10), num_classes=19, pool: int = 1,
                   shape=DYNAMIC) -> Path:
    """1x1 conv: logit of class classes[c] = channel c (RGB after preprocessing), all
    others -10; optionally average-pooled by ``pool`` first (output h = H / pool)."""
    weight = np.zeros((num_classes, 3, 1, 1), dtype=np.float32)
    bias = np.full(num_classes, -10.0, dtype=np.float32)
    for channel, cls in enumerate(classes):
        weight[cls, channel] = 1.0
        bias[cls] = 0.0
    nodes, source = [], "image"
    if pool > 1:
        nodes.append(helper.make_node("AveragePool", ["image"], ["pooled"],
                                      kernel_shape=[pool, pool], strides=[pool, pool]))
        source = "pooled"
    nodes.append(helper.make_node("Conv", [source, "W", "B"], ["logits"]))
    out_shape = [shape[0], num_classes, None, None]
    return save(nodes, [tensor("image", shape)], [tensor("logits", out_shape)], path,
                [numpy_helper.from_array(weight, "W"), numpy_helper.from_array(bias, "B")])


def flat_output(path: Path) -> Path:
    """A model whose output is 3-D (N, C, H*W): breaks the contract."""
    shape = helper.make_tensor("shape", TensorProto.INT64, [3], [0, 3, -1])
    return save([helper.make_node("Reshape", ["image", "shape"], ["logits"])],
                [tensor("image", DYNAMIC)], [tensor("logits", ["n", 3, "hw"])], path, [shape])
