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
  bit; the logs go on from that step too.
* ``--overwrite`` deletes only what train writes, in a directory that is a training run; a lock
  keeps a second run out of the same ``<out>`` (:mod:`~ocdrive_agents.training.rundir`).
* The frames are read into memory once when they fit in ``--cache-gb``; otherwise they are
  streamed in shuffled blocks of consecutive frames, read ahead by a background thread.

The parts: :mod:`~ocdrive_agents.training.config` (:class:`TrainConfig`),
:mod:`~ocdrive_agents.training.frames` (which frames, held how),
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
import torch.nn.functional as F

from ocdrive_env.control import ACTION_NAMES, N_ACTIONS

from ocdrive_agents.cli import (EXIT_OK, Parser, UsageError, fraction, nonneg_int, number, positive_int, run_main,
                                seed)
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import write_json
from ocdrive_agents.names import BOX_STREAMS, MODEL_NAMES
from ocdrive_agents.policies import (CONFIG_FILE, CheckpointError, OCDrivePolicy, PolicyOutput, build_model,
                                     load_weights_into, read_checkpoint_config, read_checkpoint_weights,
                                     save_checkpoint)
from ocdrive_agents.training.config import TrainConfig, TrainError
from ocdrive_agents.training.frames import (InMemoryFrames, StreamedFrames, epoch_order, open_stores, select_frames,
                                           to_tensors)
from ocdrive_agents.training.log import METRICS_FILE, TrainLog
from ocdrive_agents.training.resume import (OPTIMIZER_FILE, RESUME_DIR, STATE_FILE, has_resume, load_resume, restore,
                                            save_resume, settings_differences)
from ocdrive_agents.training.rundir import (LOCK_FILE, RUN_FILES, SUMMARY_FILE, check_out, lock_run, make_out,
                                            remove_run, unlock_run)
from ocdrive_agents.training.speedbins import SpeedBins


# --------------------------------------------------------------------------- evaluation
def target_logits(out: PolicyOutput, bins: SpeedBins | None) -> torch.Tensor:
    """The logits a run learns: the actions', or the future-speed head's with ``bins``."""
    return out.logits if bins is None else out.offline_logits


@torch.no_grad()
def evaluate(model: OCDrivePolicy, store, batch_size: int = 256, bins: SpeedBins | None = None) -> dict:
    """Loss, accuracy and per-action accuracy (recall) of ``model`` on every frame of ``store``;
    with ``bins`` (:class:`~ocdrive_agents.training.speedbins.SpeedBins`) the 900-way future-speed
    head instead (and no per-action figures)."""
    model.eval()
    dev = next(model.parameters()).device
    total, loss_sum, hits = 0, 0.0, 0
    correct, count = np.zeros(N_ACTIONS), np.zeros(N_ACTIONS)
    for batch in store.batches(np.arange(store.n), batch_size):
        image, boxes, mask, speed, label = (t.to(dev) for t in to_tensors(batch, store.boxes, bins))
        logits = target_logits(model(image, boxes, mask, speed=speed), bins)
        loss_sum += float(F.cross_entropy(logits, label, reduction="sum"))
        right = logits.argmax(1) == label
        hits += int(right.sum())
        total += len(label)
        if bins is None:
            np.add.at(count, label.cpu().numpy(), 1)
            np.add.at(correct, label.cpu().numpy(), right.cpu().numpy().astype(float))
    model.train()
    per_action = {}
    if bins is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            per = correct / count
        per_action = {ACTION_NAMES[a]: (None if count[a] == 0 else float(per[a])) for a in range(N_ACTIONS)}
    return {"loss": loss_sum / max(total, 1), "accuracy": hits / max(total, 1), "per_action": per_action,
            "frames": int(total)}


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
    """A fresh model (from ``init_from``'s weights if given) on ``device``."""
    model = build_model(cfg.model_config(image_size))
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
           echo: Callable[[str], Any]) -> _Start:
    """The beginning, or with ``resume`` the saved position (model, optimizer and RNG restored).
    A run cut off before its first save (logs, no resume state, no checkpoint) starts again."""
    if not resume:
        return _Start(0, 0, 0, [])
    if not has_resume(out):
        if (out / SUMMARY_FILE).exists() or (out / CONFIG_FILE).exists():
            raise TrainError(f"{out} has no {RESUME_DIR}/{STATE_FILE} to resume from; start again with --overwrite")
        echo(f"{out} has no resume state yet (cut off before its first save); starting from the beginning")
        return _Start(0, 0, 0, [])
    saved = load_resume(out)
    diff = settings_differences(saved.doc.get("settings", {}), settings)
    if diff:
        raise TrainError(f"--resume with other settings than {out} was started with ({'; '.join(diff)}); "
                         "use the same flags or --overwrite")
    restore(saved, model, opt, f"the resume state of {out}")
    doc = saved.doc
    start = _Start(doc["epoch"], doc["batch"], doc["step"], doc.get("history", []), doc.get("window"))
    echo(f"resuming {out} at epoch {start.epoch + 1}, batch {start.batch} (step {start.step})")
    return start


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

    def add(self, loss: torch.Tensor, logits: torch.Tensor, label: torch.Tensor) -> None:
        self.loss += loss.item() * len(label)
        self.correct += int((logits.argmax(1) == label).sum())
        self.n += len(label)

    def metrics(self) -> dict[str, float]:
        return {"loss": self.loss / self.n, "accuracy": self.correct / self.n}


def _step(run: _Run, batch: dict, epoch: int, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One optimiser step on ``batch``: ``(loss, logits, label)``. Raises ``KeyboardInterrupt``
    after ``stop_after_steps`` steps of this call, as Ctrl-C would."""
    cfg = run.cfg
    image, boxes, mask, speed, label = (t.to(run.device, non_blocking=True)
                                        for t in to_tensors(batch, cfg.boxes, run.bins))
    logits = target_logits(run.model(image, boxes, mask, speed=speed), run.bins)
    loss = F.cross_entropy(logits, label)
    if not torch.isfinite(loss):
        raise TrainError(f"the loss became {float(loss)} at epoch {epoch + 1}, batch {b}: training "
                         f"diverged; lower --lr (now {cfg.lr:g}) or check the dataset; the last good "
                         f"checkpoint is in {run.out / RESUME_DIR}")
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    run.opt.step()
    run.step += 1
    run.frames_done += len(label)
    run.steps_here += 1
    if run.stop_after_steps is not None and run.steps_here >= run.stop_after_steps:
        raise KeyboardInterrupt
    return loss, logits, label


def _train_epoch(run: _Run, store, epoch: int, first: int, n_batches: int, window: dict | None = None) -> None:
    """The batches ``first..`` of ``epoch`` (``window``: the log's, saved at batch ``first``):
    steps, log rows and resume saves."""
    cfg = run.cfg
    order = epoch_order(store, np.random.default_rng([cfg.seed, epoch]))
    window = _Window(window)
    t_epoch = time.perf_counter()
    for b, batch in enumerate(store.batches(order, cfg.batch_size, start=first), start=first):
        window.add(*_step(run, batch, epoch, b))
        if run.bar is not None:
            run.bar.update(1)
            m = window.metrics()
            run.bar.set_postfix(epoch=epoch + 1, loss=f"{m['loss']:.3f}", acc=f"{m['accuracy']:.3f}")
        if run.step % run.log_every == 0:
            run.log.row(epoch + 1, run.step, "train", window.metrics(),
                        fps=window.n / max(time.perf_counter() - window.t, 1e-9),
                        elapsed=time.perf_counter() - run.t_start)
            window = _Window()
        if run.step % run.save_every == 0 and b + 1 < n_batches:
            save_resume(run.out, run.model, run.opt, run.position(epoch, b + 1, window))
    run.loop_s += time.perf_counter() - t_epoch


def _end_epoch(run: _Run, epoch: int, val_store) -> None:
    """Validate, log, and save the checkpoint and the resume state of a finished ``epoch``."""
    metrics: dict[str, Any] = {"epoch": epoch + 1, "step": run.step}
    if val_store is not None:
        v = evaluate(run.model, val_store, bins=run.bins)
        metrics["val"] = v
        run.log.row(epoch + 1, run.step, "val", v, elapsed=time.perf_counter() - run.t_start)
    run.history.append(metrics)
    save_checkpoint(run.out, run.model, extra={"epoch": epoch + 1, "step": run.step, "train": asdict(run.cfg),
                                               "data": data_record(run.data), "val": metrics.get("val")})
    save_resume(run.out, run.model, run.opt, run.position(epoch + 1, 0))
    if run.bar is not None and "val" in metrics:
        run.bar.write(f"epoch {epoch + 1}: val loss {metrics['val']['loss']:.4f}, "
                      f"accuracy {metrics['val']['accuracy']:.3f}")


def _chance_loss(ds, train_idx: np.ndarray, val_idx: np.ndarray, bins: SpeedBins | None = None) -> dict[str, float]:
    """Cross-entropy of uniform guessing and of the training label frequencies on validation."""
    n = N_ACTIONS if bins is None else bins.n_classes
    labels = ds.column("label") if bins is None else bins.encode(ds.column("future_speed"))
    p = np.bincount(labels[train_idx], minlength=n).astype(float) + 1.0
    p /= p.sum()
    v = labels[val_idx] if len(val_idx) else labels[train_idx]
    return {"uniform": float(np.log(n)), "label_prior": float(-np.log(p[v]).mean())}


def train(cfg: TrainConfig, data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike, resume: bool = False,
          overwrite: bool = False, log_every: int = 50, save_every: int = 200, cache_gb: float = 8.0,
          progress: bool = True, echo: Callable[[str], Any] = print, stop_after_steps: int | None = None,
          init_from: str | os.PathLike | None = None, device: str = "cpu") -> dict:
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
    """
    out, data = Path(out), data_paths(data)
    ds = open_dataset(data)
    existing = check_out(out, resume, overwrite)
    make_out(out)
    lock = lock_run(out)
    try:
        if overwrite and existing:
            remove_run(out, existing, echo)
        pace = dict(log_every=log_every, save_every=save_every, stop_after_steps=stop_after_steps)
        run, stores, split = _set_up(cfg, ds, data, out, resume, init_from, device, cache_gb, progress, echo, pace)
        _loop(run, stores)
        elapsed = time.perf_counter() - run.t_start
        summary = {"settings": run.settings, "split": split.info, "history": run.history, "train_seconds": elapsed,
                   "load_seconds": stores.load_seconds, "frames_per_s": run.frames_done / max(elapsed, 1e-9),
                   "step_frames_per_s": run.frames_done / max(run.loop_s, 1e-9),
                   "chance_loss": _chance_loss(ds, split.train, split.val, run.bins), "in_memory": stores.in_memory}
        write_json(out / SUMMARY_FILE, summary)
        return summary
    finally:
        unlock_run(out, lock)


class _Split(NamedTuple):
    """The frames a run trains and validates on (indices into the dataset), and how they were chosen."""

    train: np.ndarray
    val: np.ndarray
    info: dict


def _set_up(cfg: TrainConfig, ds, data: list[Path], out: Path, resume: bool, init_from: str | os.PathLike | None,
            device: str, cache_gb: float, progress: bool, echo: Callable[[str], Any],
            pace: dict[str, Any]) -> tuple[_Run, Any, _Split]:
    """The run in the locked ``out``: the model (fresh, or where the resume state left it), the
    frames and the logs (gone on from the resumed step); ``pace``: :class:`_Run`'s
    ``log_every``, ``save_every`` and ``stop_after_steps``."""
    manifest = ds.manifest
    image_size = manifest.get("image_size") or manifest.get("settings", {}).get("image_size")  # None: the default
    torch.manual_seed(cfg.seed)
    split = _Split(*select_frames(ds, cfg))
    settings = _settings(cfg, ds, data, init_from)
    model, dev = _build_model(cfg, image_size, init_from, device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = _start(out, model, opt, settings, resume, echo)
    stores = open_stores(ds, split.train, split.val, cfg, model.config.image_size, cache_gb, progress)
    n_batches = int(math.ceil(stores.train.n / cfg.batch_size))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.epochs * n_batches, initial=start.epoch * n_batches + start.batch,
                   desc=f"train {cfg.model}", unit="batch", dynamic_ncols=True)
    log = TrainLog(out, resume_step=start.step if resume else None)
    run = _Run(cfg=cfg, out=out, data=data, settings=settings, model=model, opt=opt, device=dev, bins=cfg.speed_bins(),
               log=log, bar=bar, start=start, n_batches=n_batches, step=start.step, history=start.history, **pace)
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
    finally:
        if run.bar is not None:
            run.bar.close()
        run.log.close()


# --------------------------------------------------------------------------- CLI
def build_parser() -> Parser:
    """The flags of ``python -m ocdrive_agents.train``."""
    d = TrainConfig()
    ap = Parser(prog="python -m ocdrive_agents.train", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog=f"One run at a time writes in --out ({LOCK_FILE}); a second one is refused. "
                       "Exit codes: 0 done, 1 error (one line on stderr), 2 bad arguments, "
                       "130 interrupted (rerun with --resume).")
    ap.add_argument("--model", required=True, help=f"policy to train: one of {', '.join(MODEL_NAMES)}")
    ap.add_argument("--data", required=True, type=Path, nargs="+", metavar="DIR",
                    help="dataset directory written by ocdrive_agents.collect; several (collections of the same "
                         "settings with other seeds, e.g. from several machines) are read as one")
    ap.add_argument("--out", required=True, type=Path,
                    help=f"run directory, created if missing; empty unless --resume or --overwrite. Train writes "
                         f"only {', '.join(RUN_FILES)} there")
    ap.add_argument("--boxes", default=d.boxes, choices=BOX_STREAMS,
                    help=f"box stream the object models see (default: {d.boxes})")
    ap.add_argument("--epochs", type=positive_int, default=d.epochs,
                    help=f"passes over the training frames (default: {d.epochs})")
    ap.add_argument("--lr", type=number(0.0, math.inf, "a learning rate", low_open=True), default=d.lr,
                    help=f"Adam learning rate (default: {d.lr:g})")
    ap.add_argument("--weight-decay", type=number(0.0, math.inf, "a weight decay"), default=d.weight_decay,
                    help=f"Adam weight decay (default: {d.weight_decay:g})")
    ap.add_argument("--batch-size", type=positive_int, default=d.batch_size,
                    help=f"frames per step (default: {d.batch_size})")
    ap.add_argument("--data-fraction", type=fraction, default=d.data_fraction,
                    help="fraction of the training episodes to use, in (0, 1] (default: 1)")
    ap.add_argument("--val-fraction", type=number(0.0, 1.0, "a fraction"), default=d.val_fraction,
                    help=f"fraction of the episodes held out for validation, in [0, 1) (default: {d.val_fraction:g})")
    ap.add_argument("--k", type=positive_int, default=d.k, help=f"objects kept by the sparse heads (default: {d.k})")
    ap.add_argument("--use-speed", action="store_true", help="also feed the ego speed to the final layer")
    ap.add_argument("--keep-flagged", action="store_true",
                    help="train on the frames under injected noise and the 7 after it too (default: dropped)")
    ap.add_argument("--seed", type=seed, default=d.seed, help="seed of the split, the batches and the weights (default: 0)")
    ap.add_argument("--log-every", type=positive_int, default=50, help="steps between training log rows (default: 50)")
    ap.add_argument("--save-every", type=positive_int, default=200,
                    help="steps between resume checkpoints (default: 200)")
    ap.add_argument("--cache-gb", type=number(0.0, math.inf, "GiB"), default=8.0,
                    help="read the frames into memory when they fit in this many GiB, else stream them (default: 8)")
    ap.add_argument("--threads", type=nonneg_int, default=0, help="torch CPU threads (default: 0 = torch's choice)")
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default: cpu)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue the interrupted (or killed) run in --out from its last save, to the weights an "
                        "uninterrupted run reaches (same flags); the logs go on from that step")
    g.add_argument("--overwrite", action="store_true",
                   help=f"delete the run in --out and start again. Only a training run is emptied: a directory "
                        f"holding {SUMMARY_FILE}, a checkpoint's {CONFIG_FILE}, {RESUME_DIR}/ or train's "
                        f"{METRICS_FILE}; only the files train writes are deleted, any other file is kept; "
                        f"any other directory is refused, untouched")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def _config(args: argparse.Namespace) -> TrainConfig:
    try:
        return TrainConfig(model=args.model, boxes=args.boxes, epochs=args.epochs, lr=args.lr,
                           weight_decay=args.weight_decay, batch_size=args.batch_size, data_fraction=args.data_fraction,
                           val_fraction=args.val_fraction, seed=args.seed, keep_flagged=args.keep_flagged, k=args.k,
                           use_speed=args.use_speed)
    except TrainError as exc:
        raise UsageError(str(exc)) from None


def _run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    summary = train(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite,
                    log_every=args.log_every, save_every=args.save_every, cache_gb=args.cache_gb,
                    progress=not args.quiet, device=args.device)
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
    return run_main(build_parser(), argv, _run, interrupted=_interrupted)


__all__ = ["TrainConfig", "TrainError", "InMemoryFrames", "StreamedFrames", "select_frames", "to_tensors", "evaluate",
           "target_logits", "train", "build_parser", "main", "SUMMARY_FILE", "METRICS_FILE", "RESUME_DIR",
           "STATE_FILE", "OPTIMIZER_FILE", "LOCK_FILE", "RUN_FILES"]
