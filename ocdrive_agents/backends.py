"""Where the package's independent tasks run: this host's process pool, or a Ray cluster.

Collection shards, DAgger shards and closed-loop rollouts are independent tasks, each fully
decided by its own seed. :func:`map_unordered` runs a list of them and yields their results as
they finish:

* ``local`` (the default): the process pool of :func:`ocdrive_agents.workers.start_pool`
  (collection keeps its own queue-fed workers, :mod:`ocdrive_agents.data.collect`);
* ``ray``: one Ray task per job (``num_cpus=1``), at most ``workers`` in flight, in a Ray
  instance started here (``address=None``, ``workers`` CPUs, even where a cluster runs on this
  machine or ``RAY_ADDRESS`` is set) or the running cluster at ``address`` (``auto``,
  ``host:port`` or ``ray://host:port``). The tasks are the same functions on the same jobs, so
  the files are those of the local backend, byte for byte (timing fields aside). Jobs name
  their files by absolute paths: a Ray worker does not work in the driver's folder (on a
  cluster, each node's workers work where its ``ray start`` ran). :func:`placements` says on
  which node and in which process each task ran.

Workers write their files (shards, rollout records, videos) to the output directory, which on a
cluster must be shared storage mounted at the same path on every node. Without one,
``results_to_driver`` makes each task write into a scratch folder on its node and return the files,
which the driver then writes into the output directory (temp file, then rename).

A task's exception is raised again here (with the remote traceback as a note); on the way out
(Ctrl-C, an error) the tasks still running are cancelled. A task whose worker dies (``kill -9``,
the out-of-memory killer, a lost node) is run again, once, with one warning line (tasks are pure
and seeded: the same result); losing a worker a second time stops the run with one line
(:class:`~ocdrive_agents.workers.WorkerError`), on both backends (the local pool's rule:
:mod:`ocdrive_agents.workers`). Ray is imported only when the ``ray`` backend is used; a Ray
instance started here is shut down when the process ends. :func:`from_args` connects at once, so
a cluster that does not answer is refused in one line before a command writes anything.

``python -m experiments.bench_backends`` (outside the library) measures collection and
evaluation throughput with both backends at 1 and 2 workers, and the cost of one task.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import socket
import sys
import tempfile
import traceback
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from ocdrive_env.errors import OCDriveError

from ocdrive_agents.files import TMP_SUFFIX, atomic_write
from ocdrive_agents.workers import RETRIES, lost_again, portable, retrying, sigint_held

KINDS: tuple[str, ...] = ("local", "ray")
"""The backends: this host's process pool, or Ray."""

CONNECT_TIMEOUT_S = 5.0
"""How long the driver waits for a cluster's address to answer before giving up (one line)."""

_ADDRESS = re.compile(r"^(auto|(ray://)?[A-Za-z0-9_.\-]+:\d{1,5})$")


class BackendError(OCDriveError):
    """The backend cannot run the tasks (Ray missing, a cluster that does not answer)."""


@dataclass(frozen=True)
class Backend:
    """Where tasks run: ``kind`` (:data:`KINDS`); for Ray the cluster ``address`` (``None``:
    start a local instance) and ``results_to_driver`` (tasks return their files, the driver
    writes them: for clusters without a shared file system)."""

    kind: str = "local"
    address: str | None = None
    results_to_driver: bool = False

    @property
    def is_ray(self) -> bool:
        return self.kind == "ray"

    def describe(self) -> str:
        if not self.is_ray:
            return "local process pool"
        where = "a local Ray instance" if self.address is None else f"the Ray cluster at {self.address}"
        return where + (", results written by the driver" if self.results_to_driver else "")


LOCAL = Backend()
_CURRENT: list[Backend] = [LOCAL]


def current() -> Backend:
    """The backend of this process (set by the commands' ``--backend`` through :func:`using`)."""
    return _CURRENT[-1]


@contextlib.contextmanager
def using(backend: Backend) -> Iterator[Backend]:
    """Run the block with ``backend`` as :func:`current` (the layers in between need not pass it)."""
    _CURRENT.append(backend)
    try:
        yield backend
    finally:
        _CURRENT.pop()


# ------------------------------------------------------------------------------ the flags
def ray_address(text: str) -> str:
    """argparse type of ``--ray-address``: ``auto``, ``host:port`` or ``ray://host:port``."""
    text = text.strip()
    if not _ADDRESS.match(text):
        raise argparse.ArgumentTypeError(f"{text!r} is no Ray address; give auto, host:port or ray://host:port")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--backend``, ``--ray-address`` and ``--ray-results-to-driver`` to a command."""
    g = parser.add_argument_group("where the tasks run")
    g.add_argument("--backend", choices=KINDS, default="local",
                   help="local: worker processes on this host (default); ray: one Ray task per episode shard or "
                        "rollout (pip install 'ocdrive[ray]'), same results")
    g.add_argument("--ray-address", type=ray_address, default=None, metavar="ADDR",
                   help="with --backend ray: auto joins the running Ray cluster, host:port or ray://host:port a given "
                        "one (default: start a local Ray instance with --workers CPUs). --workers is then the "
                        "number of tasks in flight; the output folder must be on storage every node shares")
    g.add_argument("--ray-results-to-driver", action="store_true",
                   help="with --backend ray on a cluster without shared storage: tasks return their files and this "
                        "process writes them")


def from_args(args: argparse.Namespace) -> Backend:
    """The :class:`Backend` the flags of :func:`add_arguments` ask for (a misuse is one line).
    With ``--backend ray`` it connects now (:func:`connect`, ``args.workers`` CPUs for a local
    instance), so that a cluster that does not answer is refused, in one line, before the
    command writes anything."""
    from ocdrive_agents.cli import UsageError

    if args.backend != "ray" and (args.ray_address is not None or args.ray_results_to_driver):
        raise UsageError("--ray-address and --ray-results-to-driver need --backend ray")
    backend = Backend(args.backend, args.ray_address, bool(args.ray_results_to_driver))
    if backend.is_ray:
        connect(backend, int(getattr(args, "workers", None) or 1))
    return backend


# ------------------------------------------------------------------------------ Ray
def _check_reachable(address: str) -> None:
    """Refuse, in one line and within :data:`CONNECT_TIMEOUT_S`, a ``host:port`` nobody answers at."""
    if address == "auto":
        return
    host, port = address.removeprefix("ray://").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise BackendError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); start it with "
                           "`ray start --head` or fix --ray-address") from None


def connect(backend: Backend, workers: int) -> Any:
    """The ``ray`` module, initialised: a local instance of ``workers`` CPUs, or ``backend.address``'s
    cluster (once per process; later calls reuse it). Raises :class:`BackendError`."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise BackendError("--backend ray needs Ray: pip install 'ocdrive[ray]' (or 'ray>=2.9,<3')") from None
    if ray.is_initialized():
        return ray
    kwargs: dict = {"include_dashboard": False, "logging_level": logging.WARNING}
    if backend.address is None:
        # "local": a new instance even where a `ray start` cluster runs on this machine or RAY_ADDRESS
        # is set (ray.init() alone joins those, and then refuses num_cpus)
        kwargs.update(address="local", num_cpus=max(1, int(workers)))
    else:
        _check_reachable(backend.address)
        kwargs["address"] = backend.address
    try:
        with sigint_held():                # Ray's processes start with Ctrl-C held back, as the local pool's
            ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = "start a local Ray instance" if backend.address is None else f"join the Ray cluster at {backend.address}"
        raise BackendError(f"cannot {where}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return ray


_INITIALISED: list = [None]


def _initialise_once(initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    """Run a pool-style ``initializer`` once per Ray worker process and arguments (workers are reused)."""
    if initializer is None:
        return
    key = (getattr(initializer, "__module__", ""), getattr(initializer, "__qualname__", repr(initializer)), initargs)
    if _INITIALISED[0] != key:
        initializer(*initargs)
        _INITIALISED[0] = key


def _read_files(root: Path) -> dict[str, bytes]:
    """Every finished file under ``root`` (by path relative to it)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.endswith(TMP_SUFFIX)}


@dataclass(frozen=True)
class Placement:
    """Where one Ray task ran: the function (``module.name``), its node (Ray's node id and the
    node's IP address) and worker process."""

    task: str
    node_id: str
    ip: str
    pid: int


_PLACEMENTS: list[Placement] = []


def placements() -> list[Placement]:
    """Where the Ray tasks of this process ran, in the order they finished (every finished task of
    every :func:`map_unordered` call on the ``ray`` backend; empty on the local one)."""
    return list(_PLACEMENTS)


def _here(fn: Callable) -> Placement:
    import ray

    return Placement(f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}",
                     ray.get_runtime_context().get_node_id(), ray.util.get_node_ip_address(), os.getpid())


def _remote_call(spec: tuple, job: Any) -> tuple[str, Any, dict | None, Placement | None]:
    """The body of every Ray task: ``("ok", fn(job), files, where)`` or ``("error", exception,
    traceback, where)``. With a ``relocate`` in ``spec`` the job writes into a scratch folder
    whose files come back."""
    fn, initializer, initargs, relocate = spec
    where = None
    try:
        where = _here(fn)
        _initialise_once(initializer, initargs)
        if relocate is None:
            return "ok", fn(job), None, where
        with tempfile.TemporaryDirectory(prefix="ocdrive-task-") as tmp:
            value = fn(relocate(job, Path(tmp)))
            return "ok", value, _read_files(Path(tmp)), where
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the driver
        return "error", portable(exc), traceback.format_exc(), where


def _write_files(out: Path, files: dict[str, bytes]) -> None:
    """Write a task's returned files under ``out`` (each temp-then-rename)."""
    for rel, data in files.items():
        dest = out / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(dest, lambda tmp, data=data: tmp.write_bytes(data))


def _result(reply: tuple, out: Path | None) -> Any:
    status, value, extra, where = reply
    if where is not None:
        _PLACEMENTS.append(where)
    if status == "error":
        if hasattr(value, "add_note"):
            value.add_note(f"in a Ray task:\n{extra}")
        raise value
    if extra:
        _write_files(out, extra)
    return value


def _worker_lost(ray) -> tuple[type, ...]:
    """Ray's errors for a task whose worker process (or node) died under it."""
    ex = ray.exceptions
    return tuple(getattr(ex, name) for name in ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError",
                                                "ObjectLostError") if hasattr(ex, name))


def _ray_map(fn: Callable, jobs: Sequence, backend: Backend, workers: int, initializer, initargs: tuple,
             relocate, out: Path | None) -> Iterator:
    ray = connect(backend, workers)
    task = ray.remote(num_cpus=1, max_retries=0)(_remote_call)     # retried here, once, with a line
    ship = backend.results_to_driver and relocate is not None
    spec = ray.put((fn, initializer, tuple(initargs), relocate if ship else None))
    pending, running, held = deque(enumerate(jobs)), [], {}
    deaths: dict[int, int] = {}
    n_done, log = 0, None
    try:
        while True:
            while pending and len(running) < max(1, workers):
                k, job = pending.popleft()
                ref = task.remote(spec, job)
                running.append(ref)
                held[ref] = (k, job)
            if not running:
                return
            ready, running = ray.wait(running, num_returns=1)
            for ref in ready:
                k, job = held.pop(ref)
                try:
                    reply = ray.get(ref)
                except _worker_lost(ray) as exc:
                    how = type(exc).__name__
                    deaths[k] = deaths.get(k, 0) + 1
                    if deaths[k] > RETRIES:
                        raise lost_again(f"a Ray worker died ({how})", n_done, len(jobs)) from None
                    from ocdrive_agents import console

                    log = log or console.get_logger("workers")
                    log.warning(retrying(f"a Ray worker died ({how})"))
                    pending.appendleft((k, job))
                    continue
                except ray.exceptions.RayError as exc:
                    line = (str(exc).strip().splitlines() or [""])[0]
                    raise BackendError(f"Ray could not run a task ({type(exc).__name__}: {line}); "
                                       "run the command again") from None
                n_done += 1
                yield _result(reply, out)
    finally:
        for ref in running:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)


# ------------------------------------------------------------------------------ the one entry point
def _local_map(fn: Callable, jobs: Sequence, workers: int, initializer, initargs: tuple) -> Iterator:
    from ocdrive_agents.workers import start_pool

    if workers > 1 and len(jobs) > 1:
        with start_pool(min(workers, len(jobs)), initializer=initializer, initargs=initargs) as pool:
            yield from pool.imap_unordered(fn, jobs)
        return
    if initializer is not None:
        initializer(*initargs)
    yield from map(fn, jobs)


def map_unordered(fn: Callable[[Any], Any], jobs: Iterable[Any], backend: Backend | None = None, workers: int = 1,
                  *, initializer: Callable[..., Any] | None = None, initargs: Sequence[Any] = (),
                  relocate: Callable[[Any, Path], Any] | None = None, out: Path | None = None) -> Iterator[Any]:
    """Yield ``fn(job)`` for every job of ``jobs`` as each finishes, on ``backend`` (default
    :func:`current`) with ``workers`` processes (Ray: tasks in flight). ``fn``, ``initializer``
    and the jobs must pickle (module-level functions, plain data).

    ``relocate(job, folder) -> job`` (with ``out``) says how a job writes into another folder
    than ``out``: with ``backend.results_to_driver`` each Ray task writes into a scratch folder
    and its files are written under ``out`` here before its result is yielded. A task's
    exception is raised here; leaving the loop early cancels the tasks still running.
    """
    backend = backend or current()
    jobs = list(jobs)
    if backend.is_ray:
        if backend.results_to_driver and relocate is not None and out is None:
            raise ValueError("relocate needs out, the folder the returned files go to")
        return _ray_map(fn, jobs, backend, workers, initializer, tuple(initargs), relocate, out)
    return _local_map(fn, jobs, workers, initializer, tuple(initargs))


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.backends``, once the benchmark's command: says where it went."""
    print("error: the backends' benchmark moved out of the library: python -m experiments.bench_backends "
          "(from a clone of the repository)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["KINDS", "Backend", "BackendError", "LOCAL", "current", "using", "add_arguments", "from_args",
           "ray_address", "connect", "map_unordered", "Placement", "placements"]
