"""Tasks, their results, and running one task under the ``--on-error`` policy."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from geoprep.errors import GeoprepError, OnError, Policy, Skipped

T = TypeVar("T")

TaskFn = Callable[[Any, Policy], dict]
"""A task function: ``fn(payload, policy) -> value`` (a JSON-able dict). It writes its
outputs atomically, records bad inputs with ``policy.reject`` and raises GeoprepError for
what stops the task (under ``fail``, ``policy.reject`` raises)."""


@dataclass(frozen=True)
class Task:
    """One unit of work (picklable).

    Attributes:
        key: unique within the stage's plan; names the completion record.
        units: what the progress bar counts for it (frames, samples).
        payload: the task function's argument.
        fingerprint: what determines the task's outputs; a completion record with
            another one is stale.
    """

    key: str
    units: int
    payload: Any
    fingerprint: str = ""


@dataclass(frozen=True)
class TaskResult:
    """What one task returned (``value``), the inputs it skipped, or the error that stopped
    it; ``reused``: taken from a completion record of an earlier run."""

    key: str
    units: int
    value: dict = field(default_factory=dict)
    skipped: tuple[Skipped, ...] = ()
    error: Skipped | None = None
    reused: bool = False


def run_one(fn: TaskFn, task: Task, on_error: OnError) -> TaskResult:
    """Run ``fn`` on one task (in whatever process): its value, or the error as data."""
    policy = Policy(on_error)
    try:
        value = fn(task.payload, policy)
    except GeoprepError as error:
        return TaskResult(task.key, task.units, error=Skipped.from_error(error))
    return TaskResult(task.key, task.units, value, tuple(policy.skipped))


def chunked(items: Sequence[T], size: int) -> list[tuple[T, ...]]:
    """``items`` in consecutive chunks of at most ``size``."""
    return [tuple(items[i:i + size]) for i in range(0, len(items), max(1, size))]
