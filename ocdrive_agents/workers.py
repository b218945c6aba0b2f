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
  parent stops the pool (:meth:`WorkerPool.terminate`) and says what was kept;
* ``multiprocessing``'s resource tracker, which frees the pool's semaphores once the parent is
  gone, does so without its "leaked semaphore objects" warning (expected after a ``kill -9``).

``PR_SET_PDEATHSIG`` fires when the *thread* that started the worker ends, so start pools from a
thread that outlives them (the main thread, as every command of the package does).

The pool (:class:`WorkerPool`) hands each worker one task at a time over a pipe of its own, so it
always knows which task a worker holds, and it waits on the workers' process sentinels as well as
on their results. A worker that dies (``kill -9``, the out-of-memory killer, a crash in native
code) is noticed at once, not waited for forever as ``multiprocessing.Pool`` does (its
``imap_unordered`` loses that task and never ends): it is replaced, and the task it held is run
again, once, in a new worker (the package's tasks are pure and seeded, so the result is the same),
with one warning line that says so. A task that loses a worker a second time stops the run with
one line (:class:`WorkerError`). Nothing is shared between the workers (no queue lock a killed
worker could leave held), so the others drive on undisturbed. A task may tell the parent how far
it has got while it runs (:func:`report`, over the same pipe: a progress bar by frame, say).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections import deque
from multiprocessing.pool import RemoteTraceback
from typing import Any, Callable, Iterable, Iterator, Sequence

from ocdrive_env.errors import OCDriveError

START_METHOD = "spawn"
"""How the package starts worker processes (a fresh interpreter: no forked torch or locks)."""

POLL_S = 0.5
"""How often a worker checks that its parent is alive (where the kernel does not tell it)."""

RETRIES = 1
"""How many times a task whose worker died is run again in a new worker (then :class:`WorkerError`)."""

STOP_S = 5.0
"""How long :meth:`WorkerPool.terminate` waits for a worker to end on ``SIGTERM`` before ``SIGKILL``."""

_PR_SET_PDEATHSIG = 1


class WorkerError(OCDriveError):
    """A worker process died while running a task that had already lost a worker once (made by
    :func:`lost_again`, whose arguments it keeps as ``what``, ``n_done`` and ``n_jobs``)."""

    what: str = "a worker process died"
    n_done: int = 0
    n_jobs: int = 0


def retrying(what: str) -> str:
    """The warning line for a task run again after its worker died (``what``: who died, how)."""
    return f"{what} running a task; running it again in a new worker (tasks are seeded: the same result)"


def lost_again(what: str, n_done: int, n_jobs: int, rerun: str = "run the command again") -> WorkerError:
    """The one-line error for a task whose worker died again after its retry (``what`` as for
    :func:`retrying`; ``rerun``: how to go on, for a command whose plain rerun is not it)."""
    exc = WorkerError(f"{what} running a task that had already lost a worker (out of memory?); stopped with "
                      f"{n_done} of {n_jobs} task(s) finished: fix the cause and {rerun} (what it finished is kept)")
    exc.what, exc.n_done, exc.n_jobs = what, n_done, n_jobs
    return exc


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
    discards one pending there, and unblocks it).

    Blocking covers the calling thread only: a process-directed ``SIGINT`` is delivered to any
    thread that does not block it (a progress bar's monitor thread, say), and Python then runs
    its handler in the main thread at once. So the Python handler is deferred too: a ``SIGINT``
    that arrives through another thread is recorded and raised again on leaving the window. A
    no-op off the main thread or where the platform has no ``pthread_sigmask``."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    arrived: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: arrived.append(signum))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})   # one pending here is delivered now
        if arrived:
            signal.raise_signal(signal.SIGINT)      # one that came through another thread, delivered now


def portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (to go from a worker to the parent), else a
    :class:`RuntimeError` of its line."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any pickling failure
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _initialize(parent: int, initializer: Callable[..., Any] | None, initargs: Sequence[Any]) -> None:
    watch_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def _failure(exc: BaseException) -> tuple[str, BaseException, str]:
    return "error", portable(exc), traceback.format_exc()


_TASK_CONN: list = [None]
"""The pipe to the parent while this worker of :class:`WorkerPool` runs a task (else None)."""


def report(message: Any) -> None:
    """From a task that a :class:`WorkerPool` worker runs: send ``message`` (anything that pickles,
    not None) to the parent at once, where the ``progress`` callback of
    :meth:`WorkerPool.imap_unordered` gets it while the task runs. A no-op anywhere else (a task
    run in the calling process, or by Ray). A worker whose parent is gone, or stopped it, exits
    here at once and quietly (as :func:`watch_parent` makes it)."""
    conn = _TASK_CONN[0]
    if conn is None:
        return
    try:
        conn.send(("progress", message))
    except (OSError, EOFError):           # BrokenPipeError: the parent is gone or closed this worker's pipe
        os._exit(0)


def _serve(conn, parent: int, initializer: Callable[..., Any] | None, initargs: Sequence[Any]) -> None:
    """A worker of :class:`WorkerPool`: run ``(fn, job)`` tasks from ``conn`` until ``None`` (or the
    pipe closes), answering ``("ok", fn(job))`` or ``("error", exception, traceback)``. A failing
    ``initializer`` is answered to the first task (the parent raises it) instead of crashing the
    worker, which would only be started again to fail again."""
    try:
        _initialize(parent, initializer, initargs)
        broken = None
    except BaseException as exc:  # noqa: BLE001 - the parent raises it
        broken = _failure(exc)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        if broken is not None:
            reply = broken
        else:
            fn, job = task
            _TASK_CONN[0] = conn
            try:
                reply = ("ok", fn(job))
            except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
                reply = _failure(exc)
            finally:
                _TASK_CONN[0] = None
        try:
            conn.send(reply)
        except (BrokenPipeError, EOFError):
            return
        except Exception as exc:  # noqa: BLE001 - a result that does not pickle
            conn.send(_failure(exc))


def _how(exitcode: int | None) -> str:
    """How a process ended, in words (``killed by SIGKILL``, ``exit code 1``)."""
    if exitcode is None:
        return "its pipe closed"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


class _Worker:
    """One worker process of a :class:`WorkerPool`, its end of the pipe, and the task it holds."""

    __slots__ = ("process", "conn", "task")

    def __init__(self, process, conn) -> None:
        self.process, self.conn, self.task = process, conn, None

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """Send ``sig`` to the process, if it still runs."""
        if self.process.exitcode is None:
            with contextlib.suppress(OSError):
                os.kill(self.process.pid, sig)

    def reap(self, timeout: float = STOP_S) -> int | None:
        """Wait for the process to end (``SIGKILL`` after ``timeout``); its exit code."""
        self.process.join(timeout)
        if self.process.exitcode is None:
            self.stop(signal.SIGKILL)
            self.process.join()
        self.conn.close()
        return self.process.exitcode


class WorkerPool:
    """``processes`` worker processes (:func:`start_pool`) that run tasks one at a time and whose
    deaths are noticed (see the module docstring). ``imap_unordered`` and ``map`` as with
    ``multiprocessing.Pool``; ``terminate`` (also on leaving a ``with`` block) stops them at once.
    Use it from the thread that made it (the main thread: see ``PR_SET_PDEATHSIG`` above)."""

    def __init__(self, processes: int, initializer: Callable[..., Any] | None = None, initargs: Sequence[Any] = (),
                 retries: int = RETRIES) -> None:
        if processes < 1:
            raise ValueError(f"a pool needs at least one worker, not {processes}")
        self.processes, self.retries = int(processes), int(retries)
        self._initializer, self._initargs = initializer, tuple(initargs)
        self._workers: list[_Worker] = []
        self._closed = False
        _quiet_resource_tracker()
        self._top_up()

    # ------------------------------------------------------------------ the processes
    @property
    def pids(self) -> list[int]:
        """The process ids of the workers."""
        return [w.process.pid for w in self._workers]

    def _top_up(self) -> None:
        """Start workers until there are :attr:`processes` (with ``SIGINT`` held, :func:`sigint_held`)."""
        if self._closed:
            raise ValueError("the worker pool is stopped")
        missing = self.processes - len(self._workers)
        if missing <= 0:
            return
        ctx = context()
        with sigint_held():
            for _ in range(missing):
                mine, theirs = ctx.Pipe(duplex=True)
                process = ctx.Process(target=_serve, args=(theirs, os.getpid(), self._initializer, self._initargs),
                                      name="ocdrive-worker", daemon=True)
                process.start()
                theirs.close()
                self._workers.append(_Worker(process, mine))

    def _drop(self, worker: _Worker, sig: int | None = None) -> int | None:
        """Remove ``worker`` (stopped with ``sig`` first, if given); its exit code."""
        self._workers.remove(worker)
        if sig is not None:
            worker.stop(sig)
        return worker.reap()

    def terminate(self) -> None:
        """Stop every worker now (``SIGTERM``, then ``SIGKILL`` after :data:`STOP_S`)."""
        self._closed = True
        workers, self._workers = self._workers, []
        for w in workers:
            w.stop()
        for w in workers:
            w.reap()

    def close(self) -> None:
        """Let the workers end once idle (``join`` waits for them)."""
        self._closed = True
        for w in self._workers:
            with contextlib.suppress(OSError):
                w.conn.send(None)

    def join(self) -> None:
        """Wait for the workers of a closed or terminated pool to end."""
        workers, self._workers = self._workers, []
        for w in workers:
            w.reap(timeout=None)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.terminate()

    # ------------------------------------------------------------------ running tasks
    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Any], chunksize: int = 1,
                       progress: Callable[[int, Any], Any] | None = None) -> Iterator[Any]:
        """Yield ``fn(job)`` for every job as each finishes (``chunksize`` is accepted and ignored:
        one task at a time). A task's exception is raised here, with the worker's traceback as
        its cause; leaving the loop early stops the tasks still running.

        ``progress(k, message)`` is called here, between the results, for each ``message`` that
        the task of job ``k`` (its index in ``jobs``) sends with :func:`report`, in the order sent
        and before its result; and with ``message`` None when that task lost its worker and
        starts again in a new one (what it reported so far no longer counts)."""
        for _, value in self._run(fn, jobs, progress):
            yield value

    def map(self, fn: Callable[[Any], Any], jobs: Iterable[Any], chunksize: int = 1,
            progress: Callable[[int, Any], Any] | None = None) -> list[Any]:
        """``[fn(job) for job in jobs]``, run in the workers (``progress`` as for :meth:`imap_unordered`)."""
        jobs = list(jobs)
        out: list[Any] = [None] * len(jobs)
        for k, value in self._run(fn, jobs, progress):
            out[k] = value
        return out

    def _run(self, fn: Callable[[Any], Any], jobs: Iterable[Any],
             progress: Callable[[int, Any], Any] | None = None) -> Iterator[tuple[int, Any]]:
        from ocdrive_agents import console

        todo = deque(enumerate(jobs))
        deaths: dict[int, int] = {}
        n_jobs, n_done = len(todo), 0
        try:
            while True:
                self._top_up()
                for w in self._workers:
                    if w.task is None and todo:
                        w.task = todo.popleft()
                        try:
                            w.conn.send((fn, w.task[1]))
                        except (BrokenPipeError, ConnectionResetError):
                            pass                         # it died: its sentinel says so below
                busy = [w for w in self._workers if w.task is not None]
                if not busy:
                    return
                ready = set(mp.connection.wait([w.conn for w in busy] + [w.process.sentinel for w in self._workers]))
                for w in list(self._workers):
                    reply = None
                    if w.task is not None and w.conn in ready:
                        with contextlib.suppress(EOFError, OSError):
                            reply = w.conn.recv()
                    if reply is not None and reply[0] == "progress":
                        if progress is not None:
                            progress(w.task[0], reply[1])
                        continue                         # the task runs on
                    if reply is not None:
                        (k, _), w.task = w.task, None
                        status, value, *remote = reply
                        if status == "error":
                            if isinstance(value, BaseException):
                                value.__cause__ = RemoteTraceback(remote[0])
                            raise value
                        n_done += 1
                        yield k, value
                    elif w.conn in ready or w.process.sentinel in ready:
                        task, pid = w.task, w.process.pid
                        how = _how(self._drop(w, signal.SIGKILL))      # a dead worker, or a closed pipe
                        if task is None:
                            console.get_logger("workers").warning(
                                f"worker process {pid} died ({how}) while idle; starting a new one")
                            continue
                        k = task[0]
                        deaths[k] = deaths.get(k, 0) + 1
                        if deaths[k] > self.retries:
                            raise lost_again(f"worker process {pid} died ({how})", n_done, n_jobs)
                        console.get_logger("workers").warning(retrying(f"worker process {pid} died ({how})"))
                        todo.appendleft(task)
                        if progress is not None:
                            progress(k, None)
        finally:
            for w in [w for w in self._workers if w.task is not None]:
                self._drop(w, signal.SIGTERM)            # cut off (Ctrl-C, an error, a consumer that left)


def start_pool(processes: int, initializer: Callable[..., Any] | None = None,
               initargs: Sequence[Any] = ()) -> WorkerPool:
    """A :class:`WorkerPool` of ``processes`` workers (:func:`context`) that exit with this process
    (see the module docstring); ``initializer(*initargs)`` then runs in each worker, as with
    ``multiprocessing.Pool``. Use it as a context manager (``terminate`` on the way out)."""
    return WorkerPool(processes, initializer, initargs)


__all__ = ["START_METHOD", "POLL_S", "RETRIES", "STOP_S", "WorkerError", "WorkerPool", "context", "watch_parent",
           "sigint_held", "portable", "report", "retrying", "lost_again", "start_pool"]
