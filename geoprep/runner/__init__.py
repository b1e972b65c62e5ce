"""The stage runner: one way to run a stage's tasks inline, in a local process pool or on
a Dask cluster, with one ``--on-error`` policy, one skip record, one progress bar, resume
by per-task completion records, and a report that merges every task of the plan (those
finished by earlier, interrupted runs included).

A stage describes its work as :class:`Task`\\ s (a chunk of frames of one drive, or one
shard) and one pure, picklable task function ``fn(payload, policy) -> dict`` (JSON-able
value) that writes its outputs atomically; :func:`run_tasks` does the rest.
"""

from geoprep.runner.execute import Backend, run_tasks, usable_cores
from geoprep.runner.records import TaskRecords
from geoprep.runner.task import Task, TaskResult, chunked
from geoprep.runner.temp import remove_temp_files

__all__ = ["Backend", "Task", "TaskRecords", "TaskResult", "chunked", "remove_temp_files",
           "run_tasks", "usable_cores"]
