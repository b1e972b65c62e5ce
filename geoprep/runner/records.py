"""Per-task completion records: ``<folder>/<key>.json`` written after a task's outputs,
holding its fingerprint, value and skips; a re-run reuses a matching record instead of
running the task, and the stage's report merges the values of all of them."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from geoprep.errors import Skipped
from geoprep.io.atomic import atomic_write_text
from geoprep.runner.task import Task, TaskResult


@dataclass(frozen=True)
class TaskRecords:
    """Where a stage keeps its tasks' completion records, and when one is still good.

    Attributes:
        folder: the records' folder.
        valid: extra check of a task's record (e.g. that the files it lists exist with
            their sizes); None: the fingerprint decides alone.
        reuse_skips: whether a task that skipped inputs counts as done (False: it runs
            again, so that inputs fixed since are picked up).
    """

    folder: Path
    valid: Callable[[Task, dict], bool] | None = None
    reuse_skips: bool = True

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def load(self, task: Task) -> TaskResult | None:
        """The earlier result of ``task`` if its record matches (None otherwise; an
        unreadable or damaged record reads as unfinished)."""
        try:
            record = json.loads(self.path(task.key).read_text(encoding="utf-8"))
        except (FileNotFoundError, ValueError):  # ValueError: not UTF-8 or not JSON
            return None
        if not isinstance(record, dict) or record.get("fingerprint") != task.fingerprint:
            return None
        skipped = tuple(Skipped(**s) for s in record.get("skipped", []))
        if (skipped and not self.reuse_skips) or (self.valid and not self.valid(task, record)):
            return None
        value = {k: v for k, v in record.items() if k not in ("fingerprint", "skipped")}
        return TaskResult(task.key, task.units, value, skipped, reused=True)

    def save(self, task: Task, result: TaskResult) -> None:
        """Record a finished task (not fsynced: a record lost or emptied by a power loss
        reads as unfinished, and the task runs again)."""
        record = {**result.value, "skipped": [s.to_json() for s in result.skipped],
                  "fingerprint": task.fingerprint}
        atomic_write_text(self.path(task.key), json.dumps(record, indent=1, sort_keys=True)
                          + "\n", durable=False)
