"""Worker processes that never outlive their parent: the one place where the package starts a pool.

Every pool of the package (closed-loop rollouts, and any other room that runs jobs in worker
processes) is started by :func:`start_pool`, with the one start method of the package
(:func:`context`: ``spawn``, a fresh interpreter per worker, safe with torch's threads). Each
worker runs :func:`watch_parent` before the caller's own initializer, so that

* when the parent dies, even by ``kill -9``, the worker exits at once and quietly: on Linux the
  kernel sends it ``SIGKILL`` (``PR_SET_PDEATHSIG``); elsewhere, and as a fallback, a daemon
  thread sees ``os.getppid()`` change within :data:`POLL_S` and calls ``os._exit(0)``. No worker
  is left running, and none prints a ``BrokenPipeError`` traceback when it finds the parent gone;
* Ctrl-C in a terminal (which reaches the whole process group) is the parent's to handle: the
  workers ignore ``SIGINT`` from their first instruction (they are started with it blocked), the
  parent stops the pool (``Pool.terminate``) and says what was kept;
* ``multiprocessing``'s resource tracker, which frees the pool's semaphores once the parent is
  gone, does so without its "leaked semaphore objects" warning (expected after a ``kill -9``).

``PR_SET_PDEATHSIG`` fires when the *thread* that started the worker ends, so start pools from a
thread that outlives them (the main thread, as every command of the package does).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.pool
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Sequence

START_METHOD = "spawn"
"""How the package starts worker processes (a fresh interpreter: no forked torch or locks)."""

POLL_S = 0.5
"""How often a worker checks that its parent is alive (where the kernel does not tell it)."""

_PR_SET_PDEATHSIG = 1


def context() -> mp.context.BaseContext:
    """The ``multiprocessing`` context of every worker process of the package."""
    return mp.get_context(START_METHOD)


def _kill_with_parent() -> None:
    """Ask Linux to ``SIGKILL`` this process when its parent dies (a no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):      # no libc with prctl: the polling thread still watches
        pass


def _poll_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(0)
        time.sleep(POLL_S)


def watch_parent(parent: int) -> None:
    """Make this process exit, quietly, as soon as process ``parent`` (its parent) is gone; and
    leave ``SIGINT`` to the parent. Called first in every worker of :func:`start_pool`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})     # held while it started (start_pool)
    _kill_with_parent()
    if os.getppid() != parent:              # the parent died before the kernel was asked to tell us
        os._exit(0)
    threading.Thread(target=_poll_parent, args=(parent,), name="watch-parent", daemon=True).start()


def _quiet_resource_tracker() -> None:
    """Start ``multiprocessing``'s resource tracker, if it is not running yet, with its warnings
    about leaked semaphores off (it gets the parent's ``-W`` flags when it starts)."""
    from multiprocessing import resource_tracker

    saved = list(sys.warnoptions)
    sys.warnoptions.append("ignore::UserWarning:multiprocessing.resource_tracker")
    try:
        resource_tracker.ensure_running()
    finally:
        sys.warnoptions[:] = saved


@contextlib.contextmanager
def sigint_held():
    """Hold ``SIGINT`` back here while child processes start (this module's pool, Ray's
    processes): it is *blocked*, not ignored, so a Ctrl-C in that window stays pending and
    reaches this process (as ``KeyboardInterrupt``) the moment they are up, instead of being
    lost. A process starts with its parent's signal mask (across ``fork`` and ``exec``), so the
    children start with ``SIGINT`` blocked too: a Ctrl-C while one is still importing prints no
    traceback from it (a pool worker's :func:`watch_parent` then ignores it for good, which
    discards one pending there, and unblocks it). A no-op off the main thread or where the
    platform has no ``pthread_sigmask``."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _initialize(parent: int, initializer: Callable[..., Any] | None, initargs: Sequence[Any]) -> None:
    watch_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def start_pool(processes: int, initializer: Callable[..., Any] | None = None,
               initargs: Sequence[Any] = ()) -> multiprocessing.pool.Pool:
    """A pool of ``processes`` workers (:func:`context`) that exit with this process (see the
    module docstring); ``initializer(*initargs)`` then runs in each worker, as with
    ``multiprocessing.Pool``. Use it as a context manager (``terminate`` on the way out)."""
    if processes < 1:
        raise ValueError(f"a pool needs at least one worker, not {processes}")
    _quiet_resource_tracker()
    with sigint_held():
        return context().Pool(processes, initializer=_initialize,
                              initargs=(os.getpid(), initializer, tuple(initargs)))


__all__ = ["START_METHOD", "POLL_S", "context", "watch_parent", "sigint_held", "start_pool"]
