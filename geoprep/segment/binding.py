"""onnxruntime I/O binding for the class-ids graph (:mod:`geoprep.segment.class_graph`).

The input is bound from the preprocessed NumPy batch and the two outputs (class ids,
the non-finite flag) to buffers preallocated once per input shape and reused by every
batch of that shape. Where the buffers live follows the session's first provider
(:func:`binding_device`): on CUDA (and TensorRT) the input is copied into a reused device
buffer and the class ids stay on the device until they are copied to the host, once
per batch; on CPU onnxruntime writes them into the preallocated host buffer, and the
input is read where NumPy holds it. Any other provider (or a session that refuses the
binding) runs through ``session.run`` instead.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from geoprep.segment.class_graph import CLASS_OUTPUT, NONFINITE_OUTPUT

Device = Literal["cuda", "cpu"]
DEVICE_OF_PROVIDER: dict[str, Device] = {
    "TensorrtExecutionProvider": "cuda", "CUDAExecutionProvider": "cuda",
    "CPUExecutionProvider": "cpu"}
"""The memory each provider's outputs live in; providers not named here are not bound."""
MAX_SHAPES = 4
"""Input shapes whose buffers one thread keeps (a drive has one size per camera)."""

log = logging.getLogger(__name__)


def binding_device(providers: Sequence[str]) -> Device | None:
    """Where to bind for a session whose providers are ``providers`` (in its order):
    the first provider's memory, or None (no binding: ``session.run``)."""
    return DEVICE_OF_PROVIDER.get(providers[0]) if providers else None


@dataclass
class _Slot:
    """One input shape's binding and buffers (``ids`` / ``flag``: OrtValues on the
    device; ``host``: the CPU buffer ``ids`` wraps, None on CUDA)."""

    binding: Any
    inputs: Any
    ids: Any
    flag: Any
    host: np.ndarray | None


class Binder:
    """Runs a class-ids session with I/O binding; buffers per thread and input shape
    (a session is shared by the threads of a process; a binding is not)."""

    def __init__(self, session: Any, input_name: str, device: Device):
        self.session, self.input_name, self.device = session, input_name, device
        self.disabled = False
        self._local = threading.local()

    def _slot(self, shape: tuple[int, ...]) -> _Slot:
        import onnxruntime as ort

        slots: dict[tuple[int, ...], _Slot] = self._local.__dict__.setdefault("slots", {})
        slot = slots.get(shape)
        if slot is None:
            if len(slots) >= MAX_SHAPES:
                slots.clear()
            ids_shape = (shape[0], *shape[2:])
            binding = self.session.io_binding()
            if self.device == "cpu":
                host = np.empty(ids_shape, np.uint8)
                ids = ort.OrtValue.ortvalue_from_numpy(host)
                flag = ort.OrtValue.ortvalue_from_numpy(np.empty((), np.float32))
                inputs = None
            else:
                host = None
                ids = ort.OrtValue.ortvalue_from_shape_and_type(ids_shape, np.uint8, "cuda", 0)
                flag = ort.OrtValue.ortvalue_from_shape_and_type((), np.float32, "cuda", 0)
                inputs = ort.OrtValue.ortvalue_from_shape_and_type(shape, np.float32, "cuda", 0)
                binding.bind_ortvalue_input(self.input_name, inputs)
            binding.bind_ortvalue_output(CLASS_OUTPUT, ids)
            binding.bind_ortvalue_output(NONFINITE_OUTPUT, flag)
            slot = slots[shape] = _Slot(binding, inputs, ids, flag, host)
        return slot

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, bool]:
        """(N, 3, H, W) float32 -> (N, H, W) uint8 class ids (a new array: the bound
        buffer is reused by the next batch) and the graph's non-finite flag
        (:data:`~geoprep.segment.class_graph.NONFINITE_OUTPUT`)."""
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        slot = self._slot(batch.shape)
        if slot.host is not None:
            slot.binding.bind_cpu_input(self.input_name, batch)
        else:
            slot.inputs.update_inplace(batch)  # host -> the reused device buffer
        self.session.run_with_iobinding(slot.binding)
        if slot.host is not None:
            return slot.host.copy(), bool(slot.flag.numpy())
        return slot.ids.numpy(), bool(slot.flag.numpy())  # the one device -> host copy


def make_binder(session: Any, input_name: str, providers: Sequence[str]) -> Binder | None:
    """A :class:`Binder` for ``session`` where its first provider is bindable, else None."""
    device = binding_device(providers)
    if device is None:
        log.debug("no I/O binding for provider %s: session.run", providers[:1])
        return None
    return Binder(session, input_name, device)
