"""Behavioural cloning: ``python -m ocdrive_agents.train --model sparse --data data/urban --out runs/urban-sparse-gt``.

Trains one policy of :mod:`ocdrive_agents.policies` on a demonstration dataset
(:mod:`ocdrive_agents.data.dataset`) to predict the expert's discrete action, as the paper does: Adam,
learning rate 1e-3, weight decay 1e-4, batch 128, 3 epochs, softmax cross-entropy.

* Frames under injected noise and the 7 after it are dropped (``--keep-flagged`` keeps them).
* Validation is a fixed set of whole episodes (``--val-fraction``); ``--data-fraction`` trains
  on that fraction of the remaining episodes (whole episodes, drawn with ``--seed``).
* Logged per epoch and every ``--log-every`` steps to ``metrics.csv`` and TensorBoard
  (``<out>/tb``): loss, accuracy, and accuracy per action (the recall of each of the 9 actions).
* ``<out>`` is always a loadable checkpoint of the last finished epoch (``model.safetensors`` +
  ``config.json``, read back with :func:`ocdrive_agents.policies.load_checkpoint`, no pickle).
  ``<out>/resume/state.safetensors`` holds the model, optimizer and position every ``--save-every``
  steps, in one file renamed into place at once, so ``--resume`` continues an interrupted (even
  ``kill -9``-ed) run where it was last saved, with the same batches, to the same weights bit for
  bit; the logs go on from that step too. A run cut off before its first resume state was in
  place (even one that holds its first epoch's checkpoint, or a ``resume/`` without the state)
  starts again from the beginning, to the same result.
* ``--overwrite`` deletes only what train writes, in a directory that is a training run; a lock
  keeps a second run out of the same ``<out>`` (:mod:`~ocdrive_agents.training.rundir`).
* The frames are read into memory once when they fit in ``--cache-gb``; otherwise they are
  streamed in shuffled blocks of consecutive frames, read ahead by a background thread.
* ``torchrun --standalone --nproc_per_node=N -m ocdrive_agents.train ...`` trains on N processes
  with DistributedDataParallel (gloo on the CPU, nccl with ``--device cuda``): ``--batch-size``
  is the global batch, each process takes its rows of the batches a single process takes, and
  rank 0 alone validates and writes (:mod:`~ocdrive_agents.training.distributed`). Without
  torchrun's environment a run is the single-process one.

The parts: :mod:`~ocdrive_agents.training.config` (:class:`TrainConfig`),
:mod:`~ocdrive_agents.training.frames` (which frames, held how),
:mod:`~ocdrive_agents.training.validation` (a model's figures on held-out frames),
:mod:`~ocdrive_agents.training.distributed` (torchrun),
:mod:`~ocdrive_agents.training.resume` (``<out>/resume/``), :mod:`~ocdrive_agents.training.log`
(``metrics.csv`` and TensorBoard), :mod:`~ocdrive_agents.training.rundir` (``<out>``); this
module runs the loop and the command.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch

from ocdrive_agents import console
from ocdrive_agents.cli import EXIT_OK, Parser, UsageError, add_flag, flags_of, nonneg_int, number, positive_int, run_main
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import write_json
from ocdrive_agents.policies import (CONFIG_FILE, CheckpointError, OCDrivePolicy, build_model,
                                     load_weights_into, read_checkpoint_config, read_checkpoint_weights,
                                     save_checkpoint)
from ocdrive_agents.policies.config import ModelError
from ocdrive_agents.policies.pretrained import load_pretrained_backbone
from ocdrive_agents.training.config import TrainConfig, TrainError, add_config_arguments, config_of, with_legacy
from ocdrive_agents.training.distributed import (DEFAULT_TIMEOUT_S, World, check_batch_size, check_same, env_rank, joined,
                                                 on_main,
                                                 quiet_unless_main, shard_loss, silence_usage_errors, world_from_env,
                                                 wrap)
from ocdrive_agents.training.frames import InMemoryFrames, StreamedFrames, epoch_order, open_stores, select_frames
from ocdrive_agents.training.log import METRICS_FILE, TrainLog
from ocdrive_agents.training.resume import (OPTIMIZER_FILE, RESUME_DIR, STATE_FILE, Saved, has_resume, load_resume,
                                            restore, save_resume, settings_differences)
from ocdrive_agents.training.rundir import (LOCK_FILE, RUN_FILES, SUMMARY_FILE, check_out, lock_run, make_out,
                                            remove_run, unlock_run)
from ocdrive_agents.training.speedbins import SpeedBins
from ocdrive_agents.training.objective import batch_tensors, logits_of, model_inputs, row_losses
from ocdrive_agents.training.validation import chance_loss, evaluate


# --------------------------------------------------------------------------- setting a run up
def data_paths(data: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """The dataset directories of ``--data`` (one path, or several read as one)."""
    return [Path(data)] if isinstance(data, (str, os.PathLike)) else [Path(d) for d in data]


def data_record(data: list[Path], resolve: bool = False) -> str | list[str]:
    """``--data`` as runs record it: the directory, or the list of directories."""
    names = [str(d.resolve() if resolve else d) for d in data]
    return names[0] if len(names) == 1 else names


def _settings(cfg: TrainConfig, ds, data: list[Path], init_from: str | os.PathLike | None) -> dict[str, Any]:
    """What ``--resume`` compares: the config, the data and the starting weights."""
    return {"config": json.loads(json.dumps(asdict(cfg))), "data": data_record(data, resolve=True), "dataset_frames": len(ds),
            "dataset_env": ds.manifest.get("env_id"),
            "init_from": None if init_from is None else str(Path(init_from).resolve())}


def _build_model(cfg: TrainConfig, image_size: tuple[int, int] | None, init_from: str | os.PathLike | None,
                 device: str) -> tuple[OCDrivePolicy, torch.device]:
    """A fresh model (its backbone pretrained with ``cfg.backbone_init="pretrained"``; all of it
    from ``init_from``'s weights if given) on ``device``."""
    model = build_model(cfg.model_config(image_size))
    if cfg.backbone_init == "pretrained":
        try:
            load_pretrained_backbone(model)
        except ModelError as exc:
            raise TrainError(str(exc)) from None
    if init_from is not None:
        _init_weights(model, Path(init_from))
    try:
        dev = torch.device(device)
        model.to(dev)
    except (RuntimeError, AssertionError) as exc:
        raise TrainError(f"device {device!r} is not usable here ({str(exc).splitlines()[0]}); use cpu") from None
    return model, dev


def _init_weights(model: OCDrivePolicy, path: Path) -> None:
    """Copy the weights of the checkpoint ``path`` into ``model`` (same architecture required)."""
    try:
        config, _ = read_checkpoint_config(path)
        if config.name != model.config.name:
            raise TrainError(f"init_from={str(path)!r} holds a {config.name!r} model, not {model.config.name!r}; "
                             "start from a checkpoint of the same model")
        state, meta = read_checkpoint_weights(path)
        load_weights_into(model, state, f"init_from={str(path)!r}", saved_model=meta.get("model"))
    except CheckpointError as exc:
        raise TrainError(str(exc)) from None


class _Start(NamedTuple):
    """Where a run starts: epoch, batch within it, steps done, the epochs' history and the
    training log's window (:meth:`_Window.state`) at that batch."""

    epoch: int
    batch: int
    step: int
    history: list
    window: dict | None = None


def _start(out: Path, model: OCDrivePolicy, opt: torch.optim.Optimizer, settings: dict[str, Any], resume: bool,
           echo: Callable[[str], Any], world: World | None = None) -> _Start:
    """The beginning, or with ``resume`` the saved position (model, optimizer and RNG restored;
    under torchrun rank 0 reads the state and every rank restores it).
    A run cut off before its first resume state was in place starts again (:func:`_never_saved`)."""
    if not resume:
        return _Start(0, 0, 0, [])
    saved = on_main(world, lambda: _read_resume(out, settings, echo))
    if saved is None:
        return _Start(0, 0, 0, [])
    restore(saved, model, opt, f"the resume state of {out}")
    doc = saved.doc
    start = _Start(doc["epoch"], doc["batch"], doc["step"], doc.get("history", []), doc.get("window"))
    echo(f"resuming {out} at epoch {start.epoch + 1}, batch {start.batch} (step {start.step})")
    return start


def _read_resume(out: Path, settings: dict[str, Any], echo: Callable[[str], Any]) -> Saved | None:
    """The resume state of ``out`` if it was started with ``settings`` (None: cut off before its
    first resume state was in place, so the run starts again: :func:`_never_saved`);
    :class:`TrainError` otherwise."""
    if not has_resume(out):
        _never_saved(out, settings)
        echo(f"{out} has no resume state yet (cut off before its first save); starting from the beginning")
        return None
    saved = load_resume(out)
    there = dict(saved.doc.get("settings", {}))
    if isinstance(there.get("config"), dict):       # a run started before a TrainConfig field existed
        there["config"] = with_legacy(there["config"])
    diff = settings_differences(there, settings)
    if diff:
        raise TrainError(f"--resume with other settings than {out} was started with ({'; '.join(diff)}); "
                         "use the same flags or --overwrite")
    return saved


def _never_saved(out: Path, settings: dict[str, Any]) -> None:
    """Check that ``out``, which holds no resume state (:func:`~ocdrive_agents.training.resume.has_resume`),
    is a run of ``settings`` cut off before its first resume state was in place; :class:`TrainError`
    otherwise. Only the state file counts: a ``resume/`` without it (a kill while the first state
    was written leaves it empty or with the state's ``.tmp``) is an attempt that never saved. The
    end of an epoch writes the checkpoint, then the resume state, each renamed into place, so a
    run killed before its first resume state may already hold the first epoch's checkpoint: with
    the config recorded there, it is this run, and it starts again (seeded: the same result). A
    finished run (``train.json``), or a checkpoint of another config or none that reads, is refused."""
    if (out / SUMMARY_FILE).exists():
        raise TrainError(f"{out} has no {RESUME_DIR}/{STATE_FILE} to resume from; start again with --overwrite")
    if not (out / CONFIG_FILE).exists():
        return
    try:
        _, extra = read_checkpoint_config(out)
    except (OSError, ValueError):         # a CheckpointError or ModelError: not a checkpoint that reads
        extra = {}
    trained = extra.get("train")
    if not isinstance(trained, dict):
        raise TrainError(f"{out} has no {RESUME_DIR}/{STATE_FILE} to resume from; start again with --overwrite")
    diff = settings_differences(with_legacy(trained), settings["config"])
    if diff:
        raise TrainError(f"--resume with other settings than {out} was started with ({'; '.join(diff[:3])}); "
                         "use the same flags or --overwrite")


# --------------------------------------------------------------------------- the loop
@dataclass
class _Run:
    """A run in progress: what the loop reads, and the counters it advances."""

    cfg: TrainConfig
    out: Path
    data: list[Path]
    settings: dict[str, Any]
    model: OCDrivePolicy
    opt: torch.optim.Optimizer
    device: torch.device
    bins: SpeedBins | None
    log: TrainLog
    bar: Any                         # a tqdm bar, or None
    start: _Start
    n_batches: int                   # batches per epoch
    step: int
    history: list
    log_every: int = 50
    save_every: int = 200
    stop_after_steps: int | None = None
    frames_done: int = 0             # frames trained in this call
    steps_here: int = 0              # steps taken in this call
    loop_s: float = 0.0              # seconds in the epochs' batch loops
    t_start: float = field(default_factory=time.perf_counter)
    world: World | None = None       # under torchrun: this process's place (None: a single process)
    net: Any = None                  # what the steps call: ``model`` in DDP under torchrun, else ``model``

    def __post_init__(self) -> None:
        if self.net is None:
            self.net = self.model

    def position(self, epoch: int, batch: int, window: "_Window | None" = None) -> dict[str, Any]:
        """The resume state of the run at ``batch`` of ``epoch`` (both 0-based), with the log's
        ``window`` there (None at the start of an epoch)."""
        return {"epoch": epoch, "batch": batch, "step": self.step, "settings": self.settings,
                "history": self.history, "window": None if window is None else window.state()}


class _Window:
    """The training loss and accuracy since the last log row (``saved``: a :meth:`state` to go on from)."""

    def __init__(self, saved: dict | None = None) -> None:
        self.loss, self.correct, self.n, self.t = 0.0, 0, 0, time.perf_counter()
        if saved:
            self.loss, self.correct, self.n = float(saved["loss"]), int(saved["correct"]), int(saved["n"])

    def state(self) -> dict[str, Any]:
        """What a resumed run needs to log the same rows: the sums since the last row."""
        return {"loss": self.loss, "correct": self.correct, "n": self.n}

    def add(self, loss_sum: float, correct: int, n: int) -> None:
        """One step's batch: the sum of its losses, its right guesses and its frames."""
        self.loss += loss_sum
        self.correct += correct
        self.n += n

    def metrics(self) -> dict[str, float]:
        return {"loss": self.loss / self.n, "accuracy": self.correct / self.n}


def _step(run: _Run, batch: dict, epoch: int, b: int, rows: int) -> tuple[float, int, int]:
    """One optimiser step on ``batch`` (this rank's share of a global batch of ``rows`` frames):
    the global batch's ``(loss sum, correct, frames)``. Raises ``KeyboardInterrupt`` after
    ``stop_after_steps`` steps of this call, as Ctrl-C would."""
    cfg = run.cfg
    t = batch_tensors(batch, cfg.boxes, run.bins, command=cfg.command_mode != "none", soft=cfg.soft_lateral,
                      corner_accel=cfg.corner_accel).to(run.device)
    out = run.net(t.image, t.boxes, t.mask, **model_inputs(t))
    losses = row_losses(out, t, run.bins, cfg.speed_loss, cfg.wait_weight, cfg.turn_weight)
    logits, label = logits_of(out, run.bins), t.label
    if run.world is None:
        loss = losses.mean()
        mean = loss
    else:
        loss, sums = shard_loss(run.world, losses, logits.argmax(1) == label, rows)
        mean = torch.tensor(sums[0] / sums[2])
    if not torch.isfinite(mean):
        raise TrainError(f"the loss became {float(mean)} at epoch {epoch + 1}, batch {b}: training "
                         f"diverged; lower --lr (now {cfg.lr:g}) or check the dataset; the last good "
                         f"checkpoint is in {run.out / RESUME_DIR}")
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    run.opt.step()
    if run.world is None:
        sums = (loss.item() * len(label), int((logits.argmax(1) == label).sum()), len(label))
    run.step += 1
    run.frames_done += sums[2]
    run.steps_here += 1
    if run.stop_after_steps is not None and run.steps_here >= run.stop_after_steps:
        raise KeyboardInterrupt
    return sums


def _train_epoch(run: _Run, store, epoch: int, first: int, n_batches: int, window: dict | None = None) -> None:
    """The batches ``first..`` of ``epoch`` (``window``: the log's, saved at batch ``first``):
    steps, log rows and resume saves."""
    cfg = run.cfg
    order = epoch_order(store, np.random.default_rng([cfg.seed, epoch]))
    window = _Window(window)
    t_epoch = time.perf_counter()
    shard = None if run.world is None else run.world.shard()
    for b, batch in enumerate(store.batches(order, cfg.batch_size, start=first, shard=shard), start=first):
        window.add(*_step(run, batch, epoch, b, min(cfg.batch_size, store.n - b * cfg.batch_size)))
        if run.bar is not None:
            run.bar.update(1)
            m = window.metrics()
            run.bar.set_postfix(epoch=epoch + 1, loss=f"{m['loss']:.3f}", acc=f"{m['accuracy']:.3f}")
        if run.step % run.log_every == 0:
            run.log.row(epoch + 1, run.step, "train", window.metrics(),
                        fps=window.n / max(time.perf_counter() - window.t, 1e-9),
                        elapsed=time.perf_counter() - run.t_start, lr=run.opt.param_groups[0]["lr"])
            window = _Window()
        if run.step % run.save_every == 0 and b + 1 < n_batches:
            on_main(run.world, lambda: save_resume(run.out, run.model, run.opt, run.position(epoch, b + 1, window)))
    run.loop_s += time.perf_counter() - t_epoch


def _end_epoch(run: _Run, epoch: int, val_store) -> None:
    """Validate, log, and save the checkpoint and the resume state of a finished ``epoch`` (rank
    0 alone under torchrun: every rank gets its figures)."""
    metrics = on_main(run.world, lambda: _validate(run, epoch, val_store))
    run.history.append(metrics)
    on_main(run.world, lambda: _save_epoch(run, epoch, metrics))
    if run.bar is not None and "val" in metrics:
        run.bar.write(f"epoch {epoch + 1}: val loss {metrics['val']['loss']:.4f}, "
                      f"accuracy {metrics['val']['accuracy']:.3f}")


def _validate(run: _Run, epoch: int, val_store) -> dict[str, Any]:
    """The figures of a finished ``epoch``: its step and, with validation frames, their loss and
    accuracy (logged)."""
    metrics: dict[str, Any] = {"epoch": epoch + 1, "step": run.step}
    if val_store is not None:
        v = evaluate(run.model, val_store, bins=run.bins, soft=run.cfg.soft_lateral, speed_loss=run.cfg.speed_loss,
                     wait_weight=run.cfg.wait_weight, turn_weight=run.cfg.turn_weight)
        metrics["val"] = v
        run.log.row(epoch + 1, run.step, "val", v, elapsed=time.perf_counter() - run.t_start)
    return metrics


def _save_epoch(run: _Run, epoch: int, metrics: dict[str, Any]) -> None:
    """The checkpoint and the resume state at the end of ``epoch``."""
    save_checkpoint(run.out, run.model, extra={"epoch": epoch + 1, "step": run.step, "train": asdict(run.cfg),
                                               "data": data_record(run.data), "val": metrics.get("val")})
    save_resume(run.out, run.model, run.opt, run.position(epoch + 1, 0))


def train(cfg: TrainConfig, data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike, resume: bool = False,
          overwrite: bool = False, log_every: int = 50, save_every: int = 200, cache_gb: float = 8.0,
          progress: bool = True, echo: Callable[[str], Any] = print, stop_after_steps: int | None = None,
          init_from: str | os.PathLike | None = None, device: str = "cpu", world: World | None = None,
          dist_timeout_s: float = DEFAULT_TIMEOUT_S) -> dict:
    """Train and return the summary written to ``<out>/train.json``.

    ``resume`` goes on from ``<out>``'s resume state; ``overwrite`` first deletes the run in
    ``<out>`` (what may be deleted or resumed, and the lock that makes a second run into the same
    ``<out>`` a :class:`TrainError`: :mod:`~ocdrive_agents.training.rundir`).

    ``stop_after_steps`` interrupts the run (``KeyboardInterrupt``) after that many steps in this
    call, as Ctrl-C would: for tests of ``resume``.

    ``device``: the torch device to train on (``"cuda"`` on a GPU machine); it does not change
    what is trained, so it is not part of the settings a ``resume`` compares.

    ``init_from``: a checkpoint directory (:func:`~ocdrive_agents.policies.load_checkpoint`) whose
    weights the model starts from instead of a fresh initialisation (DAgger's "continue" rounds);
    its model must have the same architecture. It is recorded in ``train.json`` settings (so a
    ``resume`` with another one is refused); the optimizer starts fresh.

    ``world``: this process's place under torchrun (:func:`~ocdrive_agents.training.distributed.world_from_env`;
    ``device`` is then the world's): the run is one of ``world.size`` processes in a process
    group whose collectives time out after ``dist_timeout_s``; ``cfg.batch_size`` is the global
    batch; only rank 0 writes in ``<out>`` (:mod:`~ocdrive_agents.training.distributed`).
    """
    out, data = Path(out), data_paths(data)
    if world is not None:
        check_batch_size(cfg.batch_size, world)
        device = world.device
        if not world.is_main:
            progress, echo = False, (lambda *a: None)
    ds = open_dataset(data)
    with joined(world, dist_timeout_s):
        lock = on_main(world, lambda: _claim(out, resume, overwrite, echo))
        try:
            pace = dict(log_every=log_every, save_every=save_every, stop_after_steps=stop_after_steps)
            run, stores, split = _set_up(cfg, ds, data, out, resume, init_from, device, cache_gb, progress, echo,
                                         pace, world)
            _loop(run, stores)
            summary = _summary(run, stores, split, ds)
            on_main(world, lambda: write_json(out / SUMMARY_FILE, summary))
            return summary
        finally:
            if world is None or world.is_main:
                unlock_run(out, lock)


def _claim(out: Path, resume: bool, overwrite: bool, echo: Callable[[str], Any]) -> Any:
    """Check ``out`` for this run, create and lock it (the lock is returned for
    :func:`~ocdrive_agents.training.rundir.unlock_run`) and with ``overwrite`` delete the run there."""
    existing = check_out(out, resume, overwrite)
    make_out(out)
    lock = lock_run(out)
    try:
        if overwrite and existing:
            remove_run(out, existing, echo)
    except BaseException:
        unlock_run(out, lock)
        raise
    return lock


def _summary(run: _Run, stores, split: "_Split", ds) -> dict[str, Any]:
    """What ``train.json`` holds (and :func:`train` returns)."""
    elapsed = time.perf_counter() - run.t_start
    summary = {"settings": run.settings, "split": split.info, "history": run.history, "train_seconds": elapsed,
               "load_seconds": stores.load_seconds, "frames_per_s": run.frames_done / max(elapsed, 1e-9),
               "step_frames_per_s": run.frames_done / max(run.loop_s, 1e-9),
               "chance_loss": chance_loss(ds, split.train, split.val, run.bins), "in_memory": stores.in_memory}
    if run.world is not None:
        summary["distributed"] = {"world_size": run.world.size, "backend": run.world.backend}
    return summary


class _Split(NamedTuple):
    """The frames a run trains and validates on (indices into the dataset), and how they were chosen."""

    train: np.ndarray
    val: np.ndarray
    info: dict


class _NoLog:
    """The training log of a rank other than 0: it writes nothing."""

    def row(self, *args: Any, **kwargs: Any) -> None:
        pass

    def hparams(self, *args: Any, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _set_up(cfg: TrainConfig, ds, data: list[Path], out: Path, resume: bool, init_from: str | os.PathLike | None,
            device: str, cache_gb: float, progress: bool, echo: Callable[[str], Any],
            pace: dict[str, Any], world: World | None = None) -> tuple[_Run, Any, _Split]:
    """The run in the locked ``out``: the model (fresh, or where the resume state left it), the
    frames and the logs (gone on from the resumed step); ``pace``: :class:`_Run`'s
    ``log_every``, ``save_every`` and ``stop_after_steps``. Under torchrun (``world``) only rank 0
    validates and logs."""
    manifest = ds.manifest
    image_size = manifest.get("image_size") or manifest.get("settings", {}).get("image_size")  # None: the default
    missing = [f for f in cfg.extra_fields() if f not in ds.field_info]
    if missing:
        raise TrainError(f"{ds.directory} has no {', '.join(missing)} field (collected before route commands); "
                         "train with --recipe paper, or collect the dataset again")
    torch.manual_seed(cfg.seed)
    split = _Split(*select_frames(ds, cfg))
    settings = _settings(cfg, ds, data, init_from)
    model, dev = _build_model(cfg, image_size, init_from, device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = _start(out, model, opt, settings, resume, echo, world)
    stores = open_stores(ds, split.train, split.val, cfg, model.config.image_size, cache_gb, progress,
                         validate=world is None or world.is_main)
    check_same(world, {"config": settings["config"], "dataset": [settings["dataset_frames"], settings["dataset_env"]],
                       "split": split.info, "in memory": stores.in_memory})
    n_batches = int(math.ceil(stores.train.n / cfg.batch_size))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.epochs * n_batches, initial=start.epoch * n_batches + start.batch,
                   desc=f"train {cfg.model}", unit="batch", dynamic_ncols=True)
    log = on_main(world, lambda: TrainLog(out, resume_step=start.step if resume else None), share=False) or _NoLog()
    net = wrap(model, world, find_unused=cfg.target != "action")
    run = _Run(cfg=cfg, out=out, data=data, settings=settings, model=model, opt=opt, device=dev, bins=cfg.speed_bins(),
               log=log, bar=bar, start=start, n_batches=n_batches, step=start.step, history=start.history, world=world,
               net=net, **pace)
    return run, stores, split


def _loop(run: _Run, stores) -> None:
    """The epochs from the run's start to the last, each validated and saved."""
    start = run.start
    run.model.train()
    try:
        for epoch in range(start.epoch, run.cfg.epochs):
            first = start.batch if epoch == start.epoch else 0
            _train_epoch(run, stores.train, epoch, first, run.n_batches, start.window if first else None)
            _end_epoch(run, epoch, stores.val)
        final = (run.history[-1].get("val") or {}) if run.history else {}
        run.log.hparams(asdict(run.cfg), {"val_loss": final.get("loss"), "val_accuracy": final.get("accuracy")},
                        run.step)
    finally:
        if run.bar is not None:
            run.bar.close()
        run.log.close()


# --------------------------------------------------------------------------- CLI
def build_parser() -> Parser:
    """The flags of ``python -m ocdrive_agents.train``: those of the :class:`TrainConfig` settings
    made from its fields (:func:`~ocdrive_agents.training.config.add_config_arguments`), then the
    run's own (where the data and the run are, how it is paced and run)."""
    ap = Parser(prog="python -m ocdrive_agents.train", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog=f"One run at a time writes in --out ({LOCK_FILE}); a second one is refused. "
                       "Exit codes: 0 done, 1 error (one line on stderr), 2 bad arguments, "
                       "130 interrupted (rerun with --resume).")
    add_flag(ap, flags_of(TrainConfig)["model"])
    ap.add_argument("--data", required=True, type=Path, nargs="+", metavar="DIR",
                    help="dataset directory written by ocdrive_agents.collect; several (collections of the same "
                         "settings with other seeds, e.g. from several machines) are read as one")
    ap.add_argument("--out", required=True, type=Path,
                    help=f"run directory, created if missing; empty unless --resume or --overwrite. Train writes "
                         f"only {', '.join(RUN_FILES)} there")
    add_config_arguments(ap, exclude=("model",))     # every other TrainConfig field's flag, from the field
    ap.add_argument("--log-every", type=positive_int, default=50, help="steps between training log rows (default: 50)")
    ap.add_argument("--save-every", type=positive_int, default=200,
                    help="steps between resume checkpoints (default: 200)")
    ap.add_argument("--cache-gb", type=number(0.0, math.inf, "GiB"), default=8.0,
                    help="read the frames into memory when they fit in this many GiB, else stream them (default: 8)")
    ap.add_argument("--threads", type=nonneg_int, default=0, help="torch CPU threads (default: 0 = torch's choice)")
    ap.add_argument("--device", default="cpu",
                    help="torch device, e.g. cuda (default: cpu); under torchrun cpu (gloo) or cuda (nccl, each "
                         "process on cuda:LOCAL_RANK)")
    ap.add_argument("--dist-timeout", type=number(0.0, math.inf, "seconds", low_open=True), default=DEFAULT_TIMEOUT_S,
                    metavar="SECONDS", help="under torchrun: how long a process waits for the others before the "
                                            f"run fails (default: {DEFAULT_TIMEOUT_S:g})")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue the interrupted (or killed) run in --out from its last save, to the weights an "
                        "uninterrupted run reaches (same flags); the logs go on from that step")
    g.add_argument("--overwrite", action="store_true",
                   help=f"delete the run in --out and start again. Only a training run is emptied: a directory "
                        f"holding {SUMMARY_FILE}, a checkpoint's {CONFIG_FILE}, {RESUME_DIR}/ or train's "
                        f"{METRICS_FILE}; only the files train writes are deleted, any other file is kept; "
                        f"any other directory is refused, untouched")
    console.add_verbosity(ap, "no progress bar, warnings only")
    return ap


def _config(args: argparse.Namespace) -> TrainConfig:
    """The run's :class:`TrainConfig` (:func:`~ocdrive_agents.training.config.config_of`); a bad
    value is a :class:`~ocdrive_agents.cli.UsageError`."""
    try:
        return config_of(args)
    except TrainError as exc:
        raise UsageError(str(exc)) from None


def _run(args: argparse.Namespace) -> int:
    return quiet_unless_main(lambda: _train_command(args))


def _train_command(args: argparse.Namespace) -> int:
    cfg = _config(args)
    world = world_from_env(args.device)      # None: a plain single-process run
    check_batch_size(cfg.batch_size, world)
    if args.threads:
        torch.set_num_threads(args.threads)
    summary = train(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite,
                    log_every=args.log_every, save_every=args.save_every, cache_gb=args.cache_gb,
                    progress=not args.quiet, device=args.device, world=world, dist_timeout_s=args.dist_timeout,
                    echo=console.get_logger("train").info)
    if world is not None and not world.is_main:
        return EXIT_OK
    last = summary["history"][-1] if summary["history"] else {}
    val = last.get("val")
    msg = f"trained {cfg.model} for {cfg.epochs} epochs in {summary['train_seconds']:.0f} s " \
          f"({summary['frames_per_s']:.0f} frames/s) -> {args.out}"
    if val:
        msg += f"; validation loss {val['loss']:.3f} (chance {summary['chance_loss']['label_prior']:.3f}), " \
               f"accuracy {val['accuracy']:.3f}"
    print(msg)
    return EXIT_OK


def _interrupted(args: argparse.Namespace) -> str:
    return (f"\ninterrupted; run the same command with --resume to continue from the last checkpoint in "
            f"{args.out}")


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.train``: exit code 0, 1 (an error), 2 (bad flags) or 130 (interrupted)."""
    parser = build_parser()
    if env_rank() not in (None, 0):          # torchrun's other ranks: rank 0 says what is wrong
        silence_usage_errors(parser)
    return run_main(parser, argv, _run, interrupted=_interrupted)


__all__ = ["TrainConfig", "TrainError", "InMemoryFrames", "StreamedFrames", "select_frames", "evaluate",
           "train", "build_parser", "main", "SUMMARY_FILE", "METRICS_FILE", "RESUME_DIR",
           "STATE_FILE", "OPTIMIZER_FILE", "LOCK_FILE", "RUN_FILES"]
