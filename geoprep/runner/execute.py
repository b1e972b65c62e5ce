"""Executing a stage's tasks: inline, in a local process pool, or on a Dask cluster."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass

from tqdm import tqdm

from geoprep.errors import GeoprepError, OnError
from geoprep.runner.lifetime import die_with_parent
from geoprep.runner.records import TaskRecords
from geoprep.runner.task import Task, TaskFn, TaskResult, run_one

RESUME_HINT = "; outputs finished so far are kept and a re-run resumes after them"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@dataclass(frozen=True)
class Backend:
    """Where tasks run: ``scheduler`` (a Dask address, ``tcp://host:8786``) if given, else
    ``workers`` local processes (0 = one per usable CPU core; 1 = inline, in this
    process)."""

    workers: int = 0
    scheduler: str | None = None

    @property
    def processes(self) -> int:
        return self.workers or usable_cores()


def run_tasks(fn: TaskFn, tasks: list[Task], on_error: OnError, backend: Backend = Backend(),
              *, records: TaskRecords | None = None, resume: bool = True,
              progress: bool = True,
              desc: str = "tasks", unit: str = "item",
              initializer: Callable[[], object] | None = None) -> list[TaskResult]:
    """Run every task not finished before (``records`` of a matching earlier run, unless
    not ``resume``); all their results, reused ones included, in task order.

    Bad inputs are the task function's to reject (``policy``: raised under ``fail``,
    recorded under ``skip``); an error that escapes a task (under ``fail`` a rejected
    input, under either policy what no policy skips: a broken model, a full disk) stops
    the run: tasks in flight finish and keep their outputs, and the first error in task
    order is raised as one GeoprepError. ``initializer`` runs once in each local process (inline: this one); Dask
    workers are left as their cluster configured them.

    Raises:
        GeoprepError: the first failed task's error (in task order); or ``--scheduler``
            without Dask installed.
    """
    order = {task.key: i for i, task in enumerate(tasks)}
    by_key = {task.key: task for task in tasks}
    results: dict[str, TaskResult] = {}
    todo: list[Task] = []
    for task in tasks:
        earlier = records.load(task) if records is not None and resume else None
        if earlier is None:
            todo.append(task)
        else:
            results[task.key] = earlier
    failed: list[TaskResult] = []
    bar = tqdm(total=sum(t.units for t in tasks), initial=sum(r.units for r in results.values()),
               disable=not progress, desc=desc, unit=unit)

    def collect(result: TaskResult) -> bool:
        """Keep one result; whether to go on."""
        bar.update(result.units)
        if result.error is not None:
            failed.append(result)
            return False
        if records is not None:
            records.save(by_key[result.key], result)
        results[result.key] = result
        return True

    task_fn = functools.partial(run_one, fn, on_error=on_error)
    try:
        if backend.scheduler:
            _on_dask(backend.scheduler, task_fn, todo, collect)
        elif backend.processes <= 1 or len(todo) <= 1:
            if initializer is not None and todo:
                initializer()
            for task in todo:
                if not collect(task_fn(task)):
                    break
        else:
            _in_pool(backend.processes, task_fn, todo, collect, initializer)
    finally:
        bar.close()
    if failed:
        first = min(failed, key=lambda r: order[r.key]).error
        assert first is not None
        raise GeoprepError(first.reason + (RESUME_HINT if len(tasks) > 1 else ""),
                           first.path, first.line)
    return [results[t.key] for t in tasks if t.key in results]


def _in_pool(processes: int, task_fn: Callable[[Task], TaskResult], tasks: list[Task],
             collect: Callable[[TaskResult], bool],
             initializer: Callable[[], object] | None) -> None:
    """At most ``2 * processes`` tasks in flight; after a stop, those in flight finish."""
    init = functools.partial(die_with_parent, os.getpid(), initializer)
    with ProcessPoolExecutor(processes, initializer=init) as pool:
        pending: set[Future] = set()
        queue: Iterator[Task] = iter(tasks)
        going = True
        for task in queue:
            pending.add(pool.submit(task_fn, task))
            if len(pending) >= 2 * processes:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                going = all([collect(f.result()) for f in done])
                if not going:
                    break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                collect(future.result())


def _on_dask(address: str, task_fn: Callable[[Task], TaskResult], tasks: list[Task],
             collect: Callable[[TaskResult], bool]) -> None:
    """Run the tasks on the Dask cluster at ``address`` (its workers must see the same
    paths: a shared file system); after a stop, tasks not started are cancelled."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise GeoprepError("--scheduler needs Dask distributed: pip install 'geoprep[dask]'") \
            from None
    if not tasks:
        return
    with Client(address) as client:
        futures = client.map(task_fn, tasks, pure=False)
        for future in as_completed(futures):
            if not collect(future.result()):
                client.cancel(futures)
                break
