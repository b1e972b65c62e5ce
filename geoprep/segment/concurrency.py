"""How a process spreads ``session.run`` over its cores: concurrent runs of one session,
each with its own intra-op threads.

On CPU the default is one run per core the model may use (up to :data:`MAX_AUTO_RUNS`),
each on one intra-op thread (more where there are more cores than runs). A run on one
thread has no parallel sections, so the decode and write threads beside it slow it by
their own CPU time only, where a run split over every core waits at each op for the
thread they preempted (``benchmarks/bench_segment.py`` times both). GPU providers run
one batch at a time (concurrent runs there only contend for the device).
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_AUTO_RUNS = 4
"""Most concurrent runs chosen by default (each holds a batch's activations)."""


@dataclass(frozen=True)
class RunLayout:
    """``runs`` concurrent ``session.run`` calls, each with ``threads`` intra-op threads
    (0 = onnxruntime's default, all cores)."""

    runs: int
    threads: int


def run_layout(runs: int, threads: int, provider: str, cores: int) -> RunLayout:
    """The layout for requested ``runs`` and ``threads`` (0 = choose) on ``provider`` (the
    session's first) with ``cores`` usable cores. On CPU ``threads`` are the cores the
    model uses in all (0 = ``cores``), split over ``runs`` runs (0 = ``min(threads, 4)``);
    on other providers one run (unless ``runs``) of ``threads`` intra-op threads."""
    if provider != "CPUExecutionProvider":
        return RunLayout(runs or 1, threads)
    total = threads or cores
    runs = runs or max(1, min(total, MAX_AUTO_RUNS))
    return RunLayout(runs, max(1, total // runs))
