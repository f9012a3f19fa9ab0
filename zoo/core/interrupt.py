r"""Clean stops: SIGINT and SIGTERM become one exception in the main process, writes that
belong together finish before it is raised, and worker processes leave with their parent.

A command of the command line runs inside :func:`stop_on_signals`, so Ctrl-C, ``kill`` and a
batch scheduler's time limit all end it with :class:`Interrupted`: one line, exit code
:math:`128 + \text{signal}` (130 for SIGINT, 143 for SIGTERM), as a shell reports a signal.
"""

__all__ = [
    "SIGNALS",
    "Interrupted",
    "deferred_signals",
    "init_worker",
    "run_in_worker",
    "stop_on_signals",
    "stop_pool",
]

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from types import FrameType
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)
PARENT_POLL_SECONDS = 0.2
RESEND_SECONDS = 0.01
STOP_SECONDS = 5.0
r"""How long stopped workers get to exit before they are killed."""


class Interrupted(BaseException):
    r"""The command was stopped by a signal; :attr:`exit_code` is what a shell reports.

    Like :class:`KeyboardInterrupt`, it is no :class:`Exception`, so that no handler of
    errors takes it for one.

    Arguments:
        signum: The signal, SIGINT or SIGTERM.
        message: What was finished, and how to continue.
    """

    def __init__(self, signum: int, message: str = "") -> None:
        super().__init__(message or "stopped")
        self.signum = signum

    @property
    def signal_name(self) -> str:
        r"""``SIGINT`` or ``SIGTERM``."""
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        r""":math:`128 + \text{signal}`: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum


def _raise(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


def _redeliver(hook: Callable[[Any], None]) -> Callable[[Any], None]:
    r"""An unraisable-exception hook that, for an :class:`Interrupted` raised where it cannot
    propagate (in a weakref callback or a finaliser, which Python reports and drops), sends
    the signal again to land in code that can, and hands anything else to ``hook``."""

    def handle(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, Interrupted):
            # From another thread, after a moment: sent from here, the signal's handler would
            # run inside this hook, where Python drops what it raises once more.
            resend = (os.getpid(), unraisable.exc_value.signum)
            threading.Timer(RESEND_SECONDS, os.kill, resend).start()
            return
        hook(unraisable)

    return handle


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    r"""SIGINT and SIGTERM raise :class:`Interrupted` in the main thread inside the block; the
    previous handlers come back after it. Elsewhere than the main thread it does nothing, as
    only that thread receives signals."""
    if not _in_main_thread():
        yield
        return
    previous = {signum: signal.getsignal(signum) for signum in SIGNALS}
    hook = sys.unraisablehook
    for signum in SIGNALS:
        signal.signal(signum, _raise)
    sys.unraisablehook = _redeliver(hook)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        sys.unraisablehook = hook


@contextmanager
def deferred_signals() -> Iterator[None]:
    r"""A SIGINT or SIGTERM that arrives inside the block is delivered when it ends, to the
    handler there was before: files that belong together (a checkpoint's weights, optimizer
    state and log line) are all written or none are."""
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []
    previous = {signum: signal.getsignal(signum) for signum in SIGNALS}
    for signum in SIGNALS:
        signal.signal(signum, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if pending:
        signal.raise_signal(pending[0])


def init_worker() -> None:
    r"""Run first in every worker process: SIGINT is ignored, since a terminal's Ctrl-C reaches
    the whole process group and the main process handles it once; SIGTERM (how the main
    process stops its workers) raises :class:`Interrupted`, so the worker's own clean-up
    runs; and the worker stops itself when its parent is gone, even after ``kill -9``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)
    sys.unraisablehook = _redeliver(sys.unraisablehook)
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()


_in_task = False
r"""Whether this worker process is running a task of :func:`run_in_worker`."""


def _stop_worker(signum: int, frame: FrameType | None) -> None:
    r"""In a task, the stop unwinds it through its clean-up; between tasks, the worker just
    exits."""
    if _in_task:
        raise Interrupted(signum)
    os._exit(128 + signum)


def run_in_worker(function: Callable[..., Any], *args: Any) -> Any:
    r"""Calls ``function`` in a worker process. Stopped (SIGTERM from the main process, or
    the parent gone), the worker exits once the function's own clean-up has run, instead of
    taking the pool's next task."""
    global _in_task
    _in_task = True
    try:
        return function(*args)
    except Interrupted as stop:
        os._exit(stop.exit_code)
    finally:
        _in_task = False


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_SECONDS)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(STOP_SECONDS)
    os._exit(1)


def stop_pool(pool: ProcessPoolExecutor) -> list[int]:
    r"""Stops a pool at once: no more work is handed out, its workers get SIGTERM and
    :data:`STOP_SECONDS` to exit, then SIGKILL. Returns the workers' process ids, whose
    partial files the caller removes."""
    # The executor has no public way to stop running workers before Python 3.14.
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    deadline = time.monotonic() + STOP_SECONDS
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()
    return [process.pid for process in processes if process.pid is not None]
