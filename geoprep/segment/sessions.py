"""One onnxruntime session per process, opened on first use and kept: a pool or Dask
worker loads the model once for all the tasks it runs (providers are chosen in the
worker, so each uses the CUDA/TensorRT it has)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from geoprep.runner import usable_cores
from geoprep.segment.concurrency import RunLayout, run_layout
from geoprep.segment.model import SegModel, default_providers, load_model

_SESSIONS: dict[ModelSpec, SegModel] = {}
_LOCK = threading.Lock()


@dataclass(frozen=True)
class ModelSpec:
    """How to open a model (picklable, hashable: the cache key).

    Attributes:
        path: the ONNX file. providers: onnxruntime providers (None: the fastest this
        process has). threads: intra-op threads (0 = all cores). overrides: sorted
        (name, value) preprocessing overrides. io_binding: bind I/O where the provider
        allows (:mod:`geoprep.segment.binding`; the masks are the same either way).
    """

    path: str
    providers: tuple[str, ...] | None = None
    threads: int = 0
    overrides: tuple[tuple[str, Any], ...] = ()
    io_binding: bool = True

    @classmethod
    def of(cls, path: str | Path, providers: tuple[str, ...] | None, threads: int,
           overrides: dict[str, Any], io_binding: bool = True) -> ModelSpec:
        return cls(str(Path(path).resolve()), providers, threads, tuple(sorted(
            (k, tuple(v) if isinstance(v, list) else v) for k, v in overrides.items())),
            io_binding)


def cached_model(spec: ModelSpec) -> SegModel:
    """This process's session for ``spec``, loaded (and checked) on the first call."""
    with _LOCK:
        model = _SESSIONS.get(spec)
        if model is None:
            model = _SESSIONS[spec] = load_model(
                spec.path, list(spec.providers) if spec.providers else None, spec.threads,
                dict(spec.overrides), spec.io_binding)
    return model


def worker_model(spec: ModelSpec, runs: int) -> tuple[SegModel, RunLayout]:
    """This process's session for ``spec`` with its threads laid out for ``runs``
    concurrent runs (0 = choose) on this machine's cores and first provider
    (:func:`~geoprep.segment.concurrency.run_layout`), and that layout."""
    provider = (spec.providers or default_providers() or ("CPUExecutionProvider",))[0]
    layout = run_layout(runs, spec.threads, provider, usable_cores())
    return cached_model(replace(spec, threads=layout.threads)), layout
