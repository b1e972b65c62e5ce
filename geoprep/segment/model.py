"""Loading a segmentation ONNX model with onnxruntime and checking its contract.

Contract: one float32 input (N, 3, H, W) -- H and W fixed (read from the graph) or
symbolic -- and an output (N, C, h, w) of logits or probabilities with h <= H, w <= W,
C covered by the category map.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geoprep.errors import GeoprepError
from geoprep.segment.binding import Binder, make_binder
from geoprep.segment.categories import CategoryMap, category_map
from geoprep.segment.class_graph import cut_before, trailing_resize, with_class_ids
from geoprep.segment.preprocess import Preprocess

PREFERRED_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider",
                       "CPUExecutionProvider")


@dataclass(frozen=True)
class SegModel:
    """A loaded, checked model.

    Attributes:
        path, sha256: the file and its digest. session: the onnxruntime session.
        input_name, output_name: graph I/O. fixed_size: (H, W) of a fixed-size model,
        else None. fixed_batch: N if the graph fixes it, else None. num_classes: C if the
        graph fixes it, else None (checked on first run). preprocess, categories: what
        the input needs and how classes group. class_ids: whether the session also
        returns class ids at input size (:mod:`geoprep.segment.class_graph`; dynamic-size
        models). binder: runs that graph with I/O binding (:mod:`geoprep.segment.binding`;
        None: ``session.run``). coarse_output: on CPU, the tensor the model's trailing
        bilinear upsampling reads, which the session returns instead of ``output_name``
        (:func:`~geoprep.segment.class_graph.cut_before`; None: not cut).
    """

    path: Path
    sha256: str
    session: Any
    input_name: str
    output_name: str
    fixed_size: tuple[int, int] | None
    fixed_batch: int | None
    num_classes: int | None
    preprocess: Preprocess
    categories: CategoryMap
    class_ids: bool = False
    binder: Binder | None = None
    coarse_output: str | None = None

    @property
    def run_output(self) -> str:
        """The output ``session.run`` is asked for (before any class ids)."""
        return self.coarse_output or self.output_name

    @property
    def providers(self) -> list[str]:
        return list(self.session.get_providers())


def default_providers() -> list[str]:
    """The available onnxruntime providers, fastest first (TensorRT, CUDA, CPU)."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    return [p for p in PREFERRED_PROVIDERS if p in available]


def session_options(threads: int = 0) -> Any:
    """onnxruntime options of geoprep's sessions: every graph optimisation, ``threads``
    intra-op threads (0 = onnxruntime's default, all cores), and intra-op threads that
    sleep between parallel sections instead of spinning, so that the threads decoding
    and writing beside ``session.run`` (and other jobs) get the cores they leave idle."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_model(path: str | Path, providers: list[str] | None = None, threads: int = 0,
               overrides: dict[str, Any] | None = None, io_binding: bool = True) -> SegModel:
    """Open ``path`` with onnxruntime and check it against the contract.

    Args:
        providers: onnxruntime execution providers (default: :func:`default_providers`).
        threads: intra-op threads (0 = onnxruntime's default, all cores).
        overrides: preprocessing values that win over the model's metadata (flags).
        io_binding: run the class-ids graph with I/O binding where the provider allows.

    A dynamic-size model gets the upsampling and argmax appended to its graph
    (:mod:`geoprep.segment.class_graph`), so that it returns class ids.

    Raises:
        GeoprepError: unreadable or not ONNX, wrong input rank/channels/type, output not
            4-D, or more classes than the category map covers; names the file.
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise GeoprepError("model file not found", path)
    options = session_options(threads)
    try:
        session = ort.InferenceSession(str(path), options,
                                       providers=providers or default_providers())
    except Exception as exc:  # onnxruntime raises its own exception types
        raise GeoprepError(f"not a loadable ONNX model: {str(exc).splitlines()[0][:200]}",
                           path) from None
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise GeoprepError(f"model must have one input, has {len(inputs)}", path)
    shape, kind = inputs[0].shape, inputs[0].type
    if len(shape) != 4:
        raise GeoprepError(f"input {inputs[0].name!r} must be (N, 3, H, W), has shape {shape}",
                           path)
    if isinstance(shape[1], int) and shape[1] != 3:
        raise GeoprepError(f"input {inputs[0].name!r} must have 3 channels, has {shape[1]}",
                           path)
    if kind != "tensor(float)":
        raise GeoprepError(f"input {inputs[0].name!r} must be float32, is {kind}", path)
    out_shape = outputs[0].shape
    if not out_shape:  # rank unknown to onnxruntime (e.g. declared rank 4, graph rank 3)
        out_shape = [None] * 4  # the run checks the shape it produces (names it)
    if len(out_shape) != 4:
        raise GeoprepError(f"output {outputs[0].name!r} must be (N, C, h, w), has shape "
                           f"{out_shape}", path)
    preprocess = Preprocess.resolve(session.get_modelmeta().custom_metadata_map,
                                    overrides or {})
    categories = category_map(preprocess.category_map)
    num_classes = out_shape[1] if isinstance(out_shape[1], int) else None
    check_class_count(num_classes, categories, path)
    fixed = (shape[2], shape[3]) if all(isinstance(d, int) for d in shape[2:]) else None
    cut = edited = None
    if fixed is None:  # dynamic size: the graph is edited, read once here
        import onnx

        graph_model = onnx.load(str(path))
        if session.get_providers()[0] == "CPUExecutionProvider" \
                and preprocess.output == "logits":
            cut = _cut_upsampling(graph_model, session, inputs[0].name, outputs[0].name,
                                  options, preprocess.pad_multiple)
        if cut is None:
            edited = with_class_ids(graph_model, inputs[0].name, outputs[0].name,
                                    preprocess.output == "probabilities",
                                    num_classes or categories.num_classes)
    binder = None
    if cut is not None:
        session = cut[0]
    if edited is not None:
        session = ort.InferenceSession(edited, options, providers=session.get_providers())
        if io_binding:
            binder = make_binder(session, inputs[0].name, session.get_providers())
    return SegModel(path=path, sha256=file_sha256(path), session=session,
                    input_name=inputs[0].name, output_name=outputs[0].name, fixed_size=fixed,
                    fixed_batch=shape[0] if isinstance(shape[0], int) else None,
                    num_classes=num_classes, preprocess=preprocess, categories=categories,
                    class_ids=edited is not None, binder=binder,
                    coarse_output=None if cut is None else cut[1])


def _cut_upsampling(model: Any, session: Any, input_name: str, output_name: str,
                    options: Any, multiple: int) -> tuple[Any, str] | None:
    """A session of the ONNX ``model`` (a ModelProto, left as it was) cut before its
    trailing bilinear upsampling and the tensor it returns
    (:func:`~geoprep.segment.class_graph.trailing_resize`), where a probe frame shows
    that the upsampling goes to the input's size; else None."""
    import numpy as np
    import onnxruntime as ort

    tensor = trailing_resize(model.graph, output_name)
    if tensor is None:
        return None
    probe = np.zeros((1, 3, 2 * multiple, 3 * multiple), np.float32)
    try:
        cut = ort.InferenceSession(cut_before(model, tensor), options,
                                   providers=session.get_providers())
        full = session.run([output_name], {input_name: probe})[0]
        coarse = cut.run([tensor], {input_name: probe})[0]
    except Exception:  # onnxruntime's own types: keep the whole graph
        return None
    if full.shape[2:] != probe.shape[2:] or coarse.ndim != 4 or coarse.shape[:2] != full.shape[:2]:
        return None
    return cut, tensor


def check_class_count(num_classes: int | None, categories: CategoryMap, path: Path) -> None:
    """Raise if the model has more classes than the category map covers."""
    if num_classes is not None and num_classes > categories.num_classes:
        raise GeoprepError(f"model outputs {num_classes} classes but category map "
                           f"{categories.name!r} covers {categories.num_classes}; choose "
                           "another with --category-map", path)
