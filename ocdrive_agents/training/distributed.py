"""Training on several processes with ``torchrun`` (DistributedDataParallel).

``torchrun --standalone --nproc_per_node=N -m ocdrive_agents.train ...`` (or the multi-node
arguments: ``--nnodes``, ``--node_rank``, ``--rdzv_endpoint``) starts N processes per machine;
each finds its place in the environment torchrun sets (``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``: :func:`world_from_env`), and ``python -m ocdrive_agents.train`` without them is
the single-process run, unchanged.

* **Backend and device**: gloo on the CPU (``--device cpu``), nccl on GPUs (``--device cuda``:
  each process trains on ``cuda:LOCAL_RANK``).
* **The batches**: ``--batch-size`` is the global batch. Every rank computes the same episode
  split and the same epoch order from ``--seed`` (the single-process order), and rank ``r`` of
  ``W`` takes rows ``r::W`` of each global batch (:func:`~ocdrive_agents.training.frames.shard_rows`),
  so the ranks together see exactly the batches a single process sees and their averaged
  gradient is the single-process gradient up to the order of float sums
  (:func:`shard_loss`). ``--batch-size`` must be a multiple of ``W`` (:func:`check_batch_size`).
  A streamed store reads only its rank's rows of each batch; an in-memory store holds all the
  training frames in each process (``--cache-gb`` is per process).
* **Rank 0 writes, the others write nothing**: the lock, ``--overwrite``, checkpoints, the
  resume state, ``metrics.csv``, TensorBoard and ``train.json``. Rank 0 also validates, alone,
  on the same frames and weights as a single process would. What rank 0 does for all goes
  through :func:`on_main`, which hands its result (or its error, in one line) to every rank,
  so a failure there stops every rank at once instead of leaving them waiting.
* **Resume**: rank 0 reads the resume state and every rank restores it (model, optimizer,
  torch's RNG, the position); the epoch orders are seeded by ``(seed, epoch)``, so a resumed
  run takes the same batches, with any world size.
* **Errors**: flag errors (a batch size not divisible by ``W``, a device torchrun cannot use)
  are found before the process group starts; rank 0 says them and the other ranks leave
  quietly with the same exit code (:func:`quiet_unless_main`). The process group has a
  timeout (``--dist-timeout``), so a rank that dies unseen (another machine) does not keep the
  others waiting forever; on one machine torchrun stops the others at once. A rank whose
  collective fails because another rank is gone (killed, out of memory) says so in one line
  (:func:`joined`, :func:`lost_peer`) instead of gloo's or nccl's traceback; the last resume
  state is kept, so ``--resume`` goes on from it.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import re
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, TypeVar

import torch
import torch.nn as nn

from ocdrive_env.errors import OCDriveError

from ocdrive_agents.cli import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_USAGE, UsageError
from ocdrive_agents.training.config import TrainError

ENV_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK")
"""What torchrun sets in every process it starts; all three or none."""
DEFAULT_TIMEOUT_S = 1800.0
"""How long a collective waits for the other ranks before the run fails (``--dist-timeout``)."""

T = TypeVar("T")


class PeerError(TrainError):
    """Rank 0 failed while doing something for every rank; it says why, the others stop quietly."""


@dataclass(frozen=True)
class World:
    """This process's place among torchrun's: ``rank`` of ``size`` (``local_rank`` on its
    machine), the backend and the device it trains on."""

    rank: int
    local_rank: int
    size: int
    backend: str                 #: "gloo" (CPU) or "nccl" (GPU)
    device: str                  #: "cpu" or "cuda:<local_rank>"

    @property
    def is_main(self) -> bool:
        """Whether this is rank 0, the one that writes."""
        return self.rank == 0

    def shard(self) -> tuple[int, int]:
        """``(rank, size)``: which rows of each global batch are this rank's."""
        return self.rank, self.size


def env_rank(environ: Mapping[str, str] = os.environ) -> int | None:
    """``RANK`` as torchrun set it, or None outside torchrun (or when it is not a number)."""
    try:
        return int(environ["RANK"])
    except (KeyError, ValueError):
        return None


def _env_int(environ: Mapping[str, str], name: str, low: int) -> int:
    try:
        value = int(environ[name])
    except ValueError:
        raise UsageError(f"{name}={environ[name]!r} is not a whole number; start the processes with torchrun") from None
    if value < low:
        raise UsageError(f"{name}={value} must be at least {low}; start the processes with torchrun")
    return value


def world_from_env(device: str, environ: Mapping[str, str] = os.environ) -> World | None:
    """This process's :class:`World` from torchrun's environment variables, or None when none of
    them is set (a plain single-process run). :class:`UsageError` in one line for a partial
    environment or a ``device`` the processes cannot share."""
    present = [v for v in ENV_VARS if v in environ]
    if not present:
        return None
    if len(present) != len(ENV_VARS):
        missing = ", ".join(v for v in ENV_VARS if v not in environ)
        raise UsageError(f"{', '.join(present)} set but not {missing}: start distributed training with torchrun "
                         "(it sets all three), or unset them for a single-process run")
    size, rank, local = (_env_int(environ, "WORLD_SIZE", 1), _env_int(environ, "RANK", 0),
                         _env_int(environ, "LOCAL_RANK", 0))
    if rank >= size:
        raise UsageError(f"RANK={rank} is not below WORLD_SIZE={size}; start the processes with torchrun")
    if device == "cpu":
        return World(rank, local, size, "gloo", "cpu")
    if device != "cuda":
        raise UsageError(f"--device {device} under torchrun: pass --device cpu (gloo) or --device cuda (nccl; "
                         "each process trains on cuda:LOCAL_RANK)")
    if not torch.cuda.is_available() or local >= torch.cuda.device_count():
        have = torch.cuda.device_count() if torch.cuda.is_available() else 0
        raise UsageError(f"--device cuda under torchrun: process LOCAL_RANK={local} needs cuda:{local} but this "
                         f"machine has {have} usable GPU(s); start at most {have} processes per machine "
                         "(--nproc_per_node) or use --device cpu")
    return World(rank, local, size, "nccl", f"cuda:{local}")


def check_batch_size(batch_size: int, world: World | None) -> None:
    """:class:`UsageError` (one line) unless the global ``batch_size`` splits evenly over the ranks."""
    if world is not None and batch_size % world.size:
        lower = batch_size // world.size * world.size
        hint = f"{lower} or {lower + world.size}" if lower else f"{world.size}"
        raise UsageError(f"--batch-size {batch_size} is not divisible by the {world.size} torchrun processes "
                         f"(WORLD_SIZE={world.size}); each process takes batch-size / WORLD_SIZE frames of every "
                         f"global batch: give a multiple of {world.size}, e.g. {hint}")


_PEER_GONE = ("Connection closed by peer", "Connection reset by peer", "Broken pipe", "gloo/transport")
"""What the message of a gloo collective that lost another rank says (a plain RuntimeError; nccl's
errors are :class:`torch.distributed.DistBackendError`)."""


def lost_peer(exc: BaseException) -> bool:
    """Whether ``exc``, raised by a collective, says another rank is gone or did not answer."""
    import torch.distributed as dist

    return isinstance(exc, dist.DistError) or (isinstance(exc, RuntimeError)
                                                and any(word in str(exc) for word in _PEER_GONE))


def _peer_line(exc: BaseException) -> str:
    """The gist of a collective's error: its first sentence, without the source location."""
    text = re.sub(r"^\[[^\]]*\]\s*", "", (str(exc).strip().splitlines() or [type(exc).__name__])[0])
    return text.split(". ")[0].rstrip(".")


@contextlib.contextmanager
def joined(world: World | None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Iterator[None]:
    """The process group of ``world`` for the ``with`` block (nothing for None): every
    collective fails after ``timeout_s`` seconds of waiting for a rank. A collective that fails
    because another rank is gone (:func:`lost_peer`) is :class:`TrainError`, one line."""
    if world is None:
        yield
        return
    import torch.distributed as dist

    if world.backend == "nccl":
        torch.cuda.set_device(world.local_rank)
    try:
        dist.init_process_group(world.backend, rank=world.rank, world_size=world.size,
                                timeout=datetime.timedelta(seconds=timeout_s))
    except (RuntimeError, ValueError) as exc:    # torch's DistError family: a rendezvous that failed or timed out
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TrainError(f"rank {world.rank} cannot join the other {world.size - 1} torchrun process(es) "
                         f"({first}); check torchrun's --rdzv_endpoint and that every machine started") from None
    try:
        yield
    except (RuntimeError, dist.DistError) as exc:
        if not lost_peer(exc):
            raise
        raise TrainError(f"rank {world.rank} lost the other torchrun process(es) ({_peer_line(exc)}; one was "
                         "killed or ran out of memory?); the last checkpoint is kept: run the same command with "
                         "--resume to go on from it") from None
    finally:
        with contextlib.suppress(RuntimeError):       # the group of a lost rank may not come down cleanly
            dist.destroy_process_group()


def on_main(world: World | None, fn: Callable[[], T], share: bool = True) -> T | None:
    """``fn()`` on rank 0, its result handed to every rank (``share=False``: the others get None).
    An :class:`~ocdrive_env.errors.OCDriveError` or ``OSError`` there is raised on rank 0 and, as
    :class:`PeerError` with the same line, on the others; nothing but ``fn`` runs without ``world``."""
    if world is None:
        return fn()
    import torch.distributed as dist

    box: list[Any] = [None]
    failure: BaseException | None = None
    if world.is_main:
        try:
            result = fn()
            box[0] = ("ok", result if share else None)
        except OCDriveError as exc:
            failure, box[0] = exc, ("error", str(exc))
        except OSError as exc:
            where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
            failure, box[0] = exc, ("error", f"{exc.strerror or exc}{where}")
        except BaseException as exc:   # an interruption, a bug: say so to the others, re-raise here
            failure, box[0] = exc, ("error", f"rank 0 stopped ({type(exc).__name__})")
    dist.broadcast_object_list(box, src=0)
    if failure is not None:
        raise failure
    status, value = box[0]
    if status != "ok":
        raise PeerError(value)
    return result if world.is_main else value


def check_same(world: World | None, facts: dict[str, Any]) -> None:
    """Stop every rank when some rank's ``facts`` (what it is about to train on: the settings,
    the split, the way the frames are held) are not rank 0's, as when a machine reads another
    copy of ``--data``: that rank says what differs, rank 0 how many ranks differ."""
    if world is None:
        return
    theirs = on_main(world, lambda: facts)
    differ = [k for k in facts if facts[k] != theirs.get(k)]
    count = all_sum(world, [float(bool(differ))])[0]
    if differ:
        raise TrainError(f"rank {world.rank} would train on another {', '.join(differ)} than rank 0 "
                         f"({differ[0]} {facts[differ[0]]!r} here, {theirs.get(differ[0])!r} there); give every "
                         "machine the same --data and flags")
    if count:
        raise PeerError(f"{int(count)} torchrun process(es) would train on other data or settings than rank 0; "
                        "give every machine the same --data and flags")


def all_sum(world: World, values: list[float]) -> list[float]:
    """The sums over the ranks of ``values`` (float64)."""
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=world.device)
    dist.all_reduce(t)
    return t.tolist()


def shard_loss(world: World, row_loss: torch.Tensor, right: torch.Tensor,
               rows: int) -> tuple[torch.Tensor, tuple[float, int, int]]:
    """The loss this rank backpropagates for its share of a global batch of ``rows`` rows, and the
    batch's ``(loss sum, correct, rows)`` over every rank.

    ``row_loss [b]``: this rank's rows' losses; ``right [b]`` bool: whether each row's argmax
    is its label. DDP averages the ranks' gradients, so each rank backpropagates ``W * (its sum
    of losses) / rows``: the average is the gradient of the global batch's mean loss, whatever
    the shares' sizes. A rank with no rows of this batch (the last of an epoch, under ``W`` rows)
    was handed one row to keep in step with the others
    (:func:`~ocdrive_agents.training.frames.shard_rows`); its loss counts zero.
    """
    live = world.rank < rows
    loss_sum = row_loss.sum()
    if live:
        correct, n = int(right.sum()), len(row_loss)
    else:
        loss_sum, correct, n = loss_sum * 0.0, 0, 0
    total, hits, count = all_sum(world, [float(loss_sum.detach()), float(correct), float(n)])
    return loss_sum * (world.size / rows), (total, int(round(hits)), int(round(count)))


def wrap(model: nn.Module, world: World | None, find_unused: bool = False) -> nn.Module:
    """``model`` in DistributedDataParallel (``model`` itself without ``world``). Its parameters
    are rank 0's from here on (DDP broadcasts them). ``find_unused``: some parameters get no
    gradient (the action head when the future-speed head is trained)."""
    if world is None:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [world.local_rank] if world.backend == "nccl" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=find_unused)


def quiet_unless_main(fn: Callable[[], int], environ: Mapping[str, str] = os.environ) -> int:
    """``fn()``; on a rank other than 0 (``RANK``), the failures every rank shares (a usage error,
    rank 0's error, an interruption) leave with their exit code and no message: rank 0 says it once."""
    if env_rank(environ) in (None, 0):
        return fn()
    try:
        return fn()
    except UsageError:
        return EXIT_USAGE
    except PeerError:
        return EXIT_ERROR
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def silence_usage_errors(parser: argparse.ArgumentParser) -> None:
    """Make ``parser`` exit 2 with no message on a bad flag (ranks other than 0: rank 0 says it)."""
    parser.error = lambda message: parser.exit(EXIT_USAGE)   # type: ignore[method-assign]


__all__ = ["ENV_VARS", "DEFAULT_TIMEOUT_S", "PeerError", "World", "env_rank", "world_from_env", "check_batch_size",
           "lost_peer", "joined", "on_main", "check_same", "all_sum", "shard_loss", "wrap", "quiet_unless_main",
           "silence_usage_errors"]
