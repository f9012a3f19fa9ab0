r"""Tasks in worker processes that stop with their parent: the one pool of ``zoo build-data``
and ``zoo reproduce``.

A stop (Ctrl-C, SIGTERM, an error in a task or in the caller) stops the pool at once: every
worker ends its task through its own clean-up (:func:`~zoo.core.interrupt.run_in_worker`), is
killed if it has not within :data:`~zoo.core.interrupt.STOP_SECONDS`, and the caller learns the
workers' process ids to remove their partial files.
"""

__all__ = ["task_pool"]

import multiprocessing
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from typing import Any, TypeVar

from zoo.core.interrupt import init_worker, run_in_worker, stop_pool

Task = TypeVar("Task")
Result = TypeVar("Result")


def _start_worker(setup: Callable[..., None] | None, setup_args: tuple[Any, ...]) -> None:
    init_worker()
    if setup is not None:
        setup(*setup_args)


@contextmanager
def task_pool(
    function: Callable[[Task], Result],
    tasks: Sequence[Task],
    workers: int,
    *,
    setup: Callable[..., None] | None = None,
    setup_args: tuple[Any, ...] = (),
    fork: bool = False,
    fresh_workers: bool = False,
    on_stop: Callable[[list[int]], None] | None = None,
) -> Iterator[Iterator[tuple[Task, Result]]]:
    r"""Runs ``function`` on every task; the block iterates over ``(task, result)`` pairs in the
    order the tasks finish.

    With one worker or one task, the tasks run in this process, one by one as the block asks
    for them, after ``setup(*setup_args)``. Otherwise ``min(workers, len(tasks))`` processes run
    them, each after :func:`~zoo.core.interrupt.init_worker` and ``setup``, and all of them are
    started before the block runs (so that a progress bar's thread starts after a fork).

    Arguments:
        function: What to run on each task; a module-level function, since workers unpickle it.
        tasks: The tasks.
        workers: The most processes to run at once.
        setup: Sets a worker's state from ``setup_args`` once, instead of with every task.
        setup_args: Passed once to each worker; forked workers inherit them unpickled.
        fork: Fork the workers where the platform can (Linux), else spawn them.
        fresh_workers: A new process for every task, so that none inherits another's state.
        on_stop: Called with the workers' process ids once a stopped pool has ended.

    Example:
        >>> with task_pool(run_job, jobs, workers=2) as finished:  # doctest: +SKIP
        ...     for job, result in finished:
        ...         bar.advance(task)
    """
    if workers == 1 or len(tasks) <= 1:
        if setup is not None:
            setup(*setup_args)
        yield ((task, function(task)) for task in tasks)
        return
    method = "fork" if fork and sys.platform == "linux" else "spawn"
    pool = ProcessPoolExecutor(
        min(workers, len(tasks)),
        mp_context=multiprocessing.get_context(method),
        initializer=_start_worker,
        initargs=(setup, setup_args),
        max_tasks_per_child=1 if fresh_workers else None,
    )
    try:
        futures = {pool.submit(run_in_worker, function, task): task for task in tasks}
        yield ((futures[future], future.result()) for future in as_completed(futures))
    except BaseException:
        stopped = stop_pool(pool)
        if on_stop is not None:
            on_stop(stopped)
        raise
    pool.shutdown()
