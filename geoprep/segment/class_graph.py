"""Edits of the model's graph at load. On a GPU (and for CPU models that do not upsample
themselves): bilinear upsampling to the input size and the argmax over channels
appended, so that onnxruntime returns (N, H, W) uint8 class ids instead of (N, C, h, w)
float logits (the logits never leave the device). On CPU, a model that ends in its own
bilinear upsampling is cut before it (:func:`trailing_resize`, :func:`cut_before`): the
ids are decided at the coarse resolution (:mod:`geoprep.segment.upsample`), which costs
a fraction of upsampling 19 channels at full size.

The appended nodes reproduce the CPU path of :mod:`geoprep.segment.inference`: for a
probability output ``log(max(p, 1e-12))`` first, then ``Resize`` (linear, half-pixel
centres, as ``cv2.resize(INTER_LINEAR)``; skipped by an ``If`` where the output already
has the input's size), then ``ArgMax`` (first index on ties, as
:func:`~geoprep.segment.inference.argmax_channels`), then a cast to uint8.
"""

from __future__ import annotations


CLASS_OUTPUT = "geoprep_class_ids"
NONFINITE_OUTPUT = "geoprep_nonfinite"
"""Scalar float32: 1 if the sum of the model's outputs (or of the tensor its trailing
upsampling interpolates, :func:`finite_source`) is NaN or infinite, else 0: where an
output is NaN or inf (a broken model), or where finite values overflow the sum (the
caller tells the two apart on the plain model)."""
MIN_OPSET = 13
"""Resize with ``sizes``, ArgMax with ``select_last_index`` and Slice with tensor inputs."""


FINITE_RESIZE_MODES = (b"nearest", b"linear")
"""Resize modes whose every output is a convex combination of inputs (non-negative
weights summing to 1): finite inputs give finite outputs (cubic overshoots)."""
MOVING_OPS = frozenset({"Identity", "Slice", "Reshape", "Transpose", "Squeeze", "Unsqueeze",
                        "Flatten"})
"""Ops whose output values are some of their first input's values (PSPNet crops its
upsampled logits with Slice)."""


def finite_source(graph, output_name: str) -> str:
    """The tensor whose NaN/inf check covers ``output_name``: walking back from it through
    the trailing ``Resize`` nodes (nearest or linear, no crop-and-resize extrapolation)
    that only interpolate their input and :data:`MOVING_OPS` that only move values, so
    that the output is finite wherever that tensor is. The demo segmenter's logits are
    a x4 upsampling: its check reads 1/16 of them.

    Shape: ``graph`` an ONNX GraphProto; returns a tensor name of it.
    """
    from onnx import helper

    producers = {out: node for node in graph.node for out in node.output}
    name = output_name
    while (node := producers.get(name)) is not None and node.op_type in MOVING_OPS | {"Resize"}:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "Resize" and (
                attrs.get("mode", b"nearest") not in FINITE_RESIZE_MODES
                or attrs.get("coordinate_transformation_mode") == b"tf_crop_and_resize"):
            break
        name = node.input[0]
    return name


CUT_RESIZE_MODES = (b"half_pixel", b"pytorch_half_pixel")
"""Coordinate modes of a trailing linear ``Resize`` that
:func:`~geoprep.segment.upsample.upsampled_argmax` reproduces (``pytorch_half_pixel``
differs only for an output of size 1)."""


def trailing_resize(graph, output_name: str) -> str | None:
    """The tensor that a trailing ``Resize`` (linear, half-pixel centres, no antialias)
    upsamples into ``output_name``, or None where another node makes the output. The
    demo segmenter ends in one (its logits are a x4 upsampling).

    Shape: ``graph`` an ONNX GraphProto; returns a tensor name of it.
    """
    from onnx import helper

    node = next((n for n in graph.node if output_name in n.output), None)
    if node is None or node.op_type != "Resize" or len(node.input) < 3:  # opset >= 11
        return None
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    if (attrs.get("mode") != b"linear" or attrs.get("antialias", 0)
            or attrs.get("coordinate_transformation_mode", b"half_pixel") not in CUT_RESIZE_MODES
            or attrs.get("keep_aspect_ratio_policy", b"stretch") != b"stretch"):
        return None
    return node.input[0]


def cut_before(model, tensor: str) -> bytes:
    """The ONNX ``model`` (a ModelProto, left as it was) with ``tensor`` as its one
    output (what only fed the old output is dropped by onnxruntime), serialized."""
    from onnx import TensorProto, helper

    outputs = list(model.graph.output)
    del model.graph.output[:]
    model.graph.output.append(helper.make_tensor_value_info(tensor, TensorProto.FLOAT, None))
    try:
        return model.SerializeToString()
    finally:
        del model.graph.output[:]
        model.graph.output.extend(outputs)


def with_class_ids(model, input_name: str, output_name: str, probabilities: bool,
                   classes: int) -> bytes | None:
    """The ONNX ``model`` (a ModelProto, edited in place) with :data:`CLASS_OUTPUT`
    (N, H, W) uint8 and :data:`NONFINITE_OUTPUT` appended, as serialized ONNX; None
    where the graph cannot take it (opset < 13, or more classes than uint8 holds), so
    that the caller keeps the CPU path.

    Shape: input (N, 3, H, W) float32 -> ``output_name`` (N, C, h, w) ->
    :data:`CLASS_OUTPUT` (N, H, W).
    """
    from onnx import TensorProto, helper, numpy_helper
    import numpy as np

    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")),
                default=0)
    if opset < MIN_OPSET or classes > 256:
        return None
    graph = model.graph
    names = {n for node in graph.node for n in node.output} | {i.name for i in graph.input}
    prefix = "geoprep_post"
    while any(n.startswith(prefix) for n in names):
        prefix += "_"

    def name(suffix: str) -> str:
        return f"{prefix}_{suffix}"

    graph.initializer.extend([
        numpy_helper.from_array(np.array([0], np.int64), name("zero")),
        numpy_helper.from_array(np.array([2], np.int64), name("two")),
        numpy_helper.from_array(np.array([4], np.int64), name("four"))])
    logits = output_name
    # one pass: a sum is NaN or inf if a term is (or, for absurd logits, if it overflows)
    nodes = [helper.make_node("ReduceSum", [finite_source(graph, output_name)], [name("sum")],
                              keepdims=0),
             helper.make_node("IsNaN", [name("sum")], [name("nan")]),
             helper.make_node("IsInf", [name("sum")], [name("inf")]),
             helper.make_node("Or", [name("nan"), name("inf")], [name("bad")]),
             helper.make_node("Cast", [name("bad")], [NONFINITE_OUTPUT], to=TensorProto.FLOAT)]
    if probabilities:
        graph.initializer.append(numpy_helper.from_array(np.array(1e-12, np.float32),
                                                         name("floor")))
        nodes += [helper.make_node("Max", [output_name, name("floor")], [name("clamped")]),
                  helper.make_node("Log", [name("clamped")], [name("logits")])]
        logits = name("logits")

    def argmax_of(source: str, tag: str) -> list:
        return [helper.make_node("ArgMax", [source], [name(f"ids_{tag}")], axis=1,
                                 keepdims=0, select_last_index=0)]

    def branch(tag: str, body: list) -> object:
        return helper.make_graph(body, name(tag), [], [helper.make_tensor_value_info(
            name(f"ids_{tag}"), TensorProto.INT64, [None, None, None])])

    resize = [helper.make_node("Resize", [logits, "", "", name("sizes")], [name("resized")],
                               mode="linear", coordinate_transformation_mode="half_pixel")]
    nodes += [
        helper.make_node("Shape", [input_name], [name("in_shape")]),
        helper.make_node("Shape", [logits], [name("out_shape")]),
        helper.make_node("Slice", [name("out_shape"), name("zero"), name("two")], [name("nc")]),
        helper.make_node("Slice", [name("in_shape"), name("two"), name("four")], [name("hw")]),
        helper.make_node("Slice", [name("out_shape"), name("two"), name("four")],
                         [name("out_hw")]),
        helper.make_node("Concat", [name("nc"), name("hw")], [name("sizes")], axis=0),
        helper.make_node("Equal", [name("hw"), name("out_hw")], [name("same_hw")]),
        helper.make_node("Cast", [name("same_hw")], [name("same_int")], to=TensorProto.INT64),
        helper.make_node("ReduceMin", [name("same_int")], [name("same_min")], keepdims=0),
        helper.make_node("Cast", [name("same_min")], [name("same")], to=TensorProto.BOOL),
        # output at input size already (PSPNet): no Resize, which would copy the logits
        helper.make_node("If", [name("same")], [name("ids")],
                         then_branch=branch("full", argmax_of(logits, "full")),
                         else_branch=branch("up", resize + argmax_of(name("resized"), "up"))),
        helper.make_node("Cast", [name("ids")], [CLASS_OUTPUT], to=TensorProto.UINT8)]
    graph.node.extend(nodes)
    graph.output.extend([
        helper.make_tensor_value_info(CLASS_OUTPUT, TensorProto.UINT8, [None, None, None]),
        helper.make_tensor_value_info(NONFINITE_OUTPUT, TensorProto.FLOAT, [])])
    return model.SerializeToString()
