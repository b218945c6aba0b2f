"""Behavioural cloning: ``python -m ocdrive_agents.train --model sparse --data data/urban --out runs/urban-sparse``.

Trains one policy of :mod:`ocdrive_agents.models` on a demonstration dataset
(:mod:`ocdrive_agents.dataset`) to predict the expert's discrete action, as the paper does: Adam,
learning rate 1e-3, weight decay 1e-4, batch 128, 3 epochs, softmax cross-entropy.

* Frames under injected noise and the 7 after it are dropped (``--keep-flagged`` keeps them).
* Validation is a fixed set of whole episodes (``--val-fraction``); ``--data-fraction`` trains
  on that fraction of the remaining episodes (whole episodes, drawn with ``--seed``).
* Logged per epoch and every ``--log-every`` steps to ``metrics.csv`` and TensorBoard
  (``<out>/tb``): loss, accuracy, and accuracy per action (the recall of each of the 9 actions).
* ``<out>`` is always a loadable checkpoint of the last finished epoch (``model.safetensors`` +
  ``config.json``, read back with :func:`ocdrive_agents.models.load_checkpoint`, no pickle).
  ``<out>/resume/`` holds the model, optimizer and position every ``--save-every`` steps, so
  ``--resume`` continues an interrupted run where it stopped, with the same batches.
* The frames are read into memory once when they fit in ``--cache-gb``; otherwise they are
  streamed in shuffled blocks of consecutive frames, read ahead by a background thread.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import queue
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ocdrive_env.control import ACTION_NAMES, N_ACTIONS
from ocdrive_env.errors import OCDriveError

from ocdrive_agents.data.dataset import DatasetError, open_dataset
from ocdrive_agents.training.speedbins import N_BINS, SpeedBins
from ocdrive_agents.policies.models import MODEL_NAMES, ModelConfig, ModelError, build_model, load_checkpoint, save_checkpoint

RESUME_DIR = "resume"
STATE_FILE = "state.json"
OPTIMIZER_FILE = "optimizer.safetensors"
SUMMARY_FILE = "train.json"
METRICS_FILE = "metrics.csv"


class TrainError(OCDriveError):
    """A training run that cannot start or go on; the message says what to do."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (stored in ``train.json`` and checked on ``--resume``)."""

    model: str = "sparse"
    boxes: str = "gt"
    epochs: int = 3
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 128
    data_fraction: float = 1.0
    val_fraction: float = 0.1
    seed: int = 0
    keep_flagged: bool = False
    k: int = 5
    use_speed: bool = False
    target: str = "action"                 # "action" (9 classes) or "future" (900 joint speed bins)
    bins: tuple[float, float] | None = None   # future target: (v_max, w_max) of the speed bins

    def __post_init__(self) -> None:
        if self.target not in ("action", "future"):
            raise TrainError(f"target={self.target!r} is not valid; choose action or future")
        if self.target == "future" and self.bins is None:
            raise TrainError("the future target needs its speed bins (v_max, w_max); see ocdrive_agents.speedbins")
        if self.model not in MODEL_NAMES:
            raise TrainError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if self.boxes not in ("gt", "noisy"):
            raise TrainError(f"boxes={self.boxes!r} is not valid; choose gt or noisy")
        if not (isinstance(self.epochs, int) and 1 <= self.epochs <= 10_000):
            raise TrainError(f"epochs={self.epochs!r} must be an integer in [1, 10000]")
        if not (isinstance(self.batch_size, int) and 1 <= self.batch_size <= 65536):
            raise TrainError(f"batch_size={self.batch_size!r} must be an integer in [1, 65536]")
        if not (0.0 < self.data_fraction <= 1.0):
            raise TrainError(f"data_fraction={self.data_fraction!r} is out of range; give a fraction in (0, 1]")
        if not (0.0 <= self.val_fraction < 1.0):
            raise TrainError(f"val_fraction={self.val_fraction!r} is out of range; give a fraction in [0, 1)")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"lr={self.lr!r} must be a positive number")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise TrainError(f"weight_decay={self.weight_decay!r} must be a non-negative number")

    def model_config(self, image_size) -> ModelConfig:
        return ModelConfig(name=self.model, k=self.k, image_size=tuple(image_size), use_speed=self.use_speed,
                           offline_bins=N_BINS if self.target == "future" else 0)

    def speed_bins(self):
        return SpeedBins(*self.bins) if self.target == "future" else None


# --------------------------------------------------------------------------- data
def _fields(boxes: str, target: str = "action") -> tuple[str, ...]:
    return ("image", f"{boxes}_boxes", f"{boxes}_box_mask", "speed", "label" if target == "action" else "future_speed")


def select_frames(ds, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Training and validation row indices: validation by whole episodes, then ``data_fraction`` of
    the training episodes; flagged frames dropped unless ``keep_flagged``."""
    train, val = ds.split(val_fraction=cfg.val_fraction, seed=cfg.seed, drop_flagged=not cfg.keep_flagged)
    row_ep = np.repeat(np.arange(len(ds.episodes)), ds.episodes["length"])
    train_eps = np.unique(row_ep[train])
    info = {"train_episodes_total": int(len(train_eps))}
    if cfg.data_fraction < 1.0 and len(train_eps):
        n = max(1, int(math.ceil(cfg.data_fraction * len(train_eps))))
        keep = np.random.default_rng([cfg.seed, 0xF4AC]).permutation(train_eps)[:n]
        train = train[np.isin(row_ep[train], keep)]
        train_eps = np.sort(keep)
    info.update(train_episodes=int(len(train_eps)), train_frames=int(len(train)), val_frames=int(len(val)),
                val_episodes=int(len(np.unique(row_ep[val]))))
    if len(train) == 0:
        raise TrainError(f"{ds.directory} has no usable training frames (after dropping the noise-flagged ones and "
                         "the validation episodes); collect more frames or pass --keep-flagged")
    return train, val, info


class InMemoryFrames:
    """All selected frames read once into arrays; batches by a seeded permutation per epoch.

    The images (most of the bytes, and gzip to inflate) are read by ``readers`` forked
    processes into one shared anonymous mapping, each a contiguous part of the rows, while
    this process reads the small fields; on 2 cores that halves the one-off read.
    """

    def __init__(self, ds, indices: np.ndarray, boxes: str, progress: bool = False, readers: int | None = None,
                 min_parallel_rows: int = 4096, target: str = "action") -> None:
        import mmap

        self.n = len(indices)
        self.boxes = boxes
        names = _fields(boxes, target)
        indices = np.asarray(indices, dtype=np.int64)
        small = [k for k in names if k != "image"]
        self.arrays = ds.get(indices, fields=small) if self.n else {k: np.zeros((0,) + ds.field_info[k][1],
                                                                                   ds.field_info[k][0]) for k in small}
        dtype, shape = ds.field_info["image"]
        nbytes = max(1, self.n * int(np.prod(shape)) * np.dtype(dtype).itemsize)
        readers = readers or min(os.cpu_count() or 1, 4)
        if self.n < min_parallel_rows or readers < 2 or not hasattr(os, "fork"):
            image = np.empty((self.n,) + tuple(shape), dtype)
            for a in range(0, self.n, 2048):
                image[a:a + 2048] = ds.get(indices[a:a + 2048], fields=("image",))["image"]
        else:
            buf = mmap.mmap(-1, nbytes)
            image = np.frombuffer(buf, dtype=dtype, count=self.n * int(np.prod(shape))).reshape((self.n,) + tuple(shape))
            bounds = np.linspace(0, self.n, readers + 1).astype(int)
            pids = []
            for r in range(readers):
                pid = os.fork()
                if pid == 0:   # child: read its rows into the shared mapping, then leave at once
                    code = 0
                    try:
                        lo, hi = bounds[r], bounds[r + 1]
                        for a in range(lo, hi, 1024):
                            b = min(a + 1024, hi)
                            image[a:b] = ds.get(indices[a:b], fields=("image",))["image"]
                    except BaseException:
                        code = 1
                    os._exit(code)
                pids.append(pid)
            failed = [pid for pid in pids if os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) != 0]
            if failed:
                # a reader failed: read again here, where the error (a damaged shard, say) surfaces
                for a in range(0, self.n, 2048):
                    image[a:a + 2048] = ds.get(indices[a:a + 2048], fields=("image",))["image"]
        self.arrays["image"] = image

    def batches(self, order: np.ndarray, batch_size: int, start: int = 0):
        """Yield batches of positions ``order[start*bs:]`` (positions into this store)."""
        for b in range(start, int(math.ceil(len(order) / batch_size))):
            sel = np.sort(order[b * batch_size:(b + 1) * batch_size])
            yield {k: v[sel] for k, v in self.arrays.items()}


class StreamedFrames:
    """Frames read from disk as needed: the epoch's order is a shuffle of blocks of consecutive
    rows (fast to read), shuffled again inside a buffer of blocks; a thread reads ahead."""

    def __init__(self, ds, indices: np.ndarray, boxes: str, block: int = 256, buffer_blocks: int = 16,
                 target: str = "action") -> None:
        self.ds, self.indices, self.boxes, self.target = ds, indices, boxes, target
        self.n = len(indices)
        self.block, self.buffer_blocks = block, buffer_blocks

    def epoch_order(self, rng: np.random.Generator) -> np.ndarray:
        nb = int(math.ceil(self.n / self.block))
        blocks = rng.permutation(nb)
        order = []
        for g in range(0, nb, self.buffer_blocks):
            pos = np.concatenate([np.arange(b * self.block, min((b + 1) * self.block, self.n))
                                  for b in blocks[g:g + self.buffer_blocks]])
            order.append(rng.permutation(pos))
        return np.concatenate(order) if order else np.zeros(0, np.int64)

    def batches(self, order: np.ndarray, batch_size: int, start: int = 0):
        names = _fields(self.boxes, self.target)
        nb = int(math.ceil(len(order) / batch_size))
        q: queue.Queue = queue.Queue(maxsize=4)
        stop = threading.Event()

        def reader():
            try:
                for b in range(start, nb):
                    if stop.is_set():
                        return
                    pos = order[b * batch_size:(b + 1) * batch_size]
                    q.put(self.ds.get(self.indices[pos], fields=names))
                q.put(None)
            except BaseException as exc:  # hand the error to the consumer
                q.put(exc)

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()


def _to_torch(batch: dict, boxes: str, bins=None) -> tuple[torch.Tensor, ...]:
    image = torch.from_numpy(np.ascontiguousarray(batch["image"]))
    b = torch.from_numpy(np.ascontiguousarray(batch[f"{boxes}_boxes"], dtype=np.float32))
    m = torch.from_numpy(np.ascontiguousarray(batch[f"{boxes}_box_mask"])).bool()
    speed = torch.from_numpy(np.ascontiguousarray(batch["speed"], dtype=np.float32)).reshape(-1, 1)
    if bins is None:
        label = torch.from_numpy(np.ascontiguousarray(batch["label"]).astype(np.int64))
    else:
        label = torch.from_numpy(bins.encode(batch["future_speed"]))
    return image, b, m, speed, label


def _logits(out, bins):
    return out.logits if bins is None else out.offline_logits


# --------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model, store, batch_size: int = 256, bins=None) -> dict:
    """Loss, accuracy and per-action accuracy (recall) of ``model`` on every frame of ``store``;
    with ``bins`` (:class:`~ocdrive_agents.speedbins.SpeedBins`) the 900-way future-speed head instead."""
    model.eval()
    dev = next(model.parameters()).device
    if bins is not None:
        total, loss_sum, hit = 0, 0.0, 0
        for batch in store.batches(np.arange(store.n), batch_size):
            image, boxes, mask, speed, label = (t.to(dev) for t in _to_torch(batch, store.boxes, bins))
            logits = model(image, boxes, mask, speed=speed).offline_logits
            loss_sum += float(F.cross_entropy(logits, label, reduction="sum"))
            hit += int((logits.argmax(1) == label).sum())
            total += len(label)
        model.train()
        return {"loss": loss_sum / max(total, 1), "accuracy": hit / max(total, 1), "per_action": {}, "frames": int(total)}
    total, loss_sum = 0, 0.0
    correct = np.zeros(N_ACTIONS)
    count = np.zeros(N_ACTIONS)
    order = np.arange(store.n)
    for batch in store.batches(order, batch_size):
        image, boxes, mask, speed, label = (t.to(dev) for t in _to_torch(batch, store.boxes))
        out = model(image, boxes, mask, speed=speed)
        loss_sum += float(F.cross_entropy(out.logits, label, reduction="sum"))
        pred = out.logits.argmax(1).cpu()
        label = label.cpu()
        total += len(label)
        np.add.at(count, label.numpy(), 1)
        np.add.at(correct, label.numpy(), (pred == label).numpy().astype(float))
    model.train()
    with np.errstate(invalid="ignore", divide="ignore"):
        per = correct / count
    return {"loss": loss_sum / max(total, 1), "accuracy": float(correct.sum() / max(total, 1)),
            "per_action": {ACTION_NAMES[a]: (None if count[a] == 0 else float(per[a])) for a in range(N_ACTIONS)},
            "frames": int(total)}


# --------------------------------------------------------------------------- checkpoints and resume
def _save_resume(out: Path, model, opt, state: dict) -> None:
    from safetensors.torch import save_file

    d = out / RESUME_DIR
    save_checkpoint(d, model, extra={"resume": True})
    flat, groups = {}, []
    sd = opt.state_dict()
    for pid, st in sd["state"].items():
        for k, v in st.items():
            t = v if torch.is_tensor(v) else torch.tensor(v)
            flat[f"state.{pid}.{k}"] = t.detach().cpu().contiguous()
    for g in sd["param_groups"]:
        groups.append({k: v for k, v in g.items()})
    flat["torch_rng"] = torch.get_rng_state()
    tmp = d / (OPTIMIZER_FILE + ".tmp")
    save_file(flat, str(tmp))
    os.replace(tmp, d / OPTIMIZER_FILE)
    doc = dict(state, param_groups=groups)
    tmp = d / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, d / STATE_FILE)


def _load_resume(out: Path, opt) -> tuple[object, dict]:
    from safetensors import safe_open

    d = out / RESUME_DIR
    try:
        model, _ = load_checkpoint(d)
        doc = json.loads((d / STATE_FILE).read_text())
        with safe_open(str(d / OPTIMIZER_FILE), framework="pt", device="cpu") as fh:
            flat = {k: fh.get_tensor(k) for k in fh.keys()}
    except (OSError, ValueError, json.JSONDecodeError, OCDriveError) as exc:
        raise TrainError(f"cannot resume from {d}: {str(exc).splitlines()[0]}; start again with --overwrite") from None
    return model, {"doc": doc, "flat": flat}


def _restore_optimizer(opt, saved: dict) -> None:
    flat, doc = saved["flat"], saved["doc"]
    state: dict = {}
    for key, t in flat.items():
        if not key.startswith("state."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = t
    opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
    if "torch_rng" in flat:
        torch.set_rng_state(flat["torch_rng"])


# --------------------------------------------------------------------------- the loop
class _Log:
    def __init__(self, out: Path, tensorboard: bool = True) -> None:
        self.path = out / METRICS_FILE
        self.cols = ["epoch", "step", "split", "loss", "accuracy"] + [f"acc_{n}" for n in ACTION_NAMES] + \
            ["frames_per_s", "elapsed_s"]
        new = not self.path.exists()
        self.fh = open(self.path, "a", newline="")
        self.w = csv.writer(self.fh)
        if new:
            self.w.writerow(self.cols)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                self.tb = None

    def row(self, epoch, step, split, metrics: dict, fps=float("nan"), elapsed=float("nan")) -> None:
        per = metrics.get("per_action", {})
        self.w.writerow([epoch, step, split, f"{metrics['loss']:.6f}", f"{metrics['accuracy']:.6f}"] +
                        ["" if per.get(n) is None else f"{per[n]:.4f}" for n in ACTION_NAMES] +
                        [f"{fps:.1f}", f"{elapsed:.1f}"])
        self.fh.flush()
        if self.tb is not None:
            self.tb.add_scalar(f"{split}/loss", metrics["loss"], step)
            self.tb.add_scalar(f"{split}/accuracy", metrics["accuracy"], step)
            for n, v in per.items():
                if v is not None:
                    self.tb.add_scalar(f"{split}/accuracy_{n}", v, step)
            self.tb.flush()

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


def _same_settings(a: dict, b: dict) -> list[str]:
    return [f"{k} {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def train(cfg: TrainConfig, data: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
          overwrite: bool = False, log_every: int = 50, save_every: int = 200, cache_gb: float = 8.0,
          progress: bool = True, echo=print, stop_after_steps: int | None = None,
          init_from: str | os.PathLike | None = None, device: str = "cpu") -> dict:
    """Train and return the summary written to ``<out>/train.json``.

    ``stop_after_steps`` interrupts the run (``KeyboardInterrupt``) after that many steps in this
    call, as Ctrl-C would: for tests of ``resume``.

    ``device``: the torch device to train on (``"cuda"`` on a GPU machine); it does not change
    what is trained, so it is not part of the settings a ``resume`` compares.

    ``init_from``: a checkpoint directory (:func:`~ocdrive_agents.models.load_checkpoint`) whose
    weights the model starts from instead of a fresh initialisation (DAgger's "continue" rounds);
    its model must have the same architecture. It is recorded in ``train.json`` settings (so a
    ``resume`` with another one is refused); the optimizer starts fresh.
    """
    out = Path(out)
    data = Path(data)
    ds = open_dataset(data)
    manifest = ds.manifest
    image_size = tuple(manifest.get("image_size") or manifest.get("settings", {}).get("image_size") or (96, 160))
    if out.exists() and any(out.iterdir()):
        if overwrite:
            import shutil
            shutil.rmtree(out)
        elif not resume:
            raise TrainError(f"--out {out} already holds a run; pass --resume to continue it, --overwrite to "
                             "replace it, or choose another --out")
    elif resume:
        raise TrainError(f"nothing to resume in {out}; run without --resume to start")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    train_idx, val_idx, split_info = select_frames(ds, cfg)
    settings = {"config": json.loads(json.dumps(asdict(cfg))), "data": str(data.resolve()), "dataset_frames": len(ds),
                "dataset_env": manifest.get("env_id"),
                "init_from": None if init_from is None else str(Path(init_from).resolve())}
    model = build_model(cfg.model_config(image_size))
    if init_from is not None:
        _init_weights(model, Path(init_from))
    try:
        dev = torch.device(device)
        model.to(dev)
    except (RuntimeError, AssertionError) as exc:
        raise TrainError(f"device {device!r} is not usable here ({str(exc).splitlines()[0]}); use cpu") from None
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, start_batch, step = 0, 0, 0
    history: list[dict] = []
    if resume and (out / RESUME_DIR / STATE_FILE).exists():
        loaded, saved = _load_resume(out, opt)
        diff = _same_settings(saved["doc"].get("settings", {}), settings)
        if diff:
            raise TrainError(f"--resume with other settings than {out} was started with ({'; '.join(diff)}); "
                             "use the same flags or --overwrite")
        model.load_state_dict(loaded.state_dict())
        _restore_optimizer(opt, saved)
        start_epoch, start_batch, step = saved["doc"]["epoch"], saved["doc"]["batch"], saved["doc"]["step"]
        history = saved["doc"].get("history", [])
        echo(f"resuming {out} at epoch {start_epoch + 1}, batch {start_batch} (step {step})")
    elif resume:
        raise TrainError(f"{out} has no {RESUME_DIR}/{STATE_FILE} to resume from; start again with --overwrite")

    bytes_per = int(np.prod(image_size)) * 3 + 32 * 4 * 4 + 64
    fits = (len(train_idx) + len(val_idx)) * bytes_per < cache_gb * 2 ** 30
    if fits:
        t0 = time.perf_counter()
        store = InMemoryFrames(ds, train_idx, cfg.boxes, progress=progress, target=cfg.target)
        val_store = InMemoryFrames(ds, val_idx, cfg.boxes, progress=False, target=cfg.target) if len(val_idx) else None
        load_s = time.perf_counter() - t0
    else:
        store = StreamedFrames(ds, train_idx, cfg.boxes, target=cfg.target)
        val_store = StreamedFrames(ds, val_idx, cfg.boxes, target=cfg.target) if len(val_idx) else None
        load_s = 0.0
    nb = int(math.ceil(store.n / cfg.batch_size))
    bins = cfg.speed_bins()
    log = _Log(out)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.epochs * nb, initial=start_epoch * nb + start_batch, desc=f"train {cfg.model}",
                   unit="batch", dynamic_ncols=True)
    model.train()
    t_start = time.perf_counter()
    frames_done = steps_here = 0
    loop_s = 0.0
    try:
        for epoch in range(start_epoch, cfg.epochs):
            rng = np.random.default_rng([cfg.seed, epoch])
            order = store.epoch_order(rng) if isinstance(store, StreamedFrames) else rng.permutation(store.n)
            first = start_batch if epoch == start_epoch else 0
            run_loss, run_correct, run_n, t_window = 0.0, 0, 0, time.perf_counter()
            t_epoch = time.perf_counter()
            for b, batch in enumerate(store.batches(order, cfg.batch_size, start=first), start=first):
                image, boxes, mask, speed, label = (t.to(dev, non_blocking=True) for t in _to_torch(batch, cfg.boxes, bins))
                out_ = model(image, boxes, mask, speed=speed)
                logits = _logits(out_, bins)
                loss = F.cross_entropy(logits, label)
                if not torch.isfinite(loss):
                    raise TrainError(f"the loss became {float(loss)} at epoch {epoch + 1}, batch {b}: training "
                                     f"diverged; lower --lr (now {cfg.lr:g}) or check the dataset; the last good "
                                     f"checkpoint is in {out / RESUME_DIR}")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                frames_done += len(label)
                steps_here += 1
                if stop_after_steps is not None and steps_here >= stop_after_steps:
                    raise KeyboardInterrupt
                run_loss += loss.item() * len(label)
                run_correct += int((logits.argmax(1) == label).sum())
                run_n += len(label)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(epoch=epoch + 1, loss=f"{run_loss / run_n:.3f}", acc=f"{run_correct / run_n:.3f}")
                if step % log_every == 0:
                    el = time.perf_counter() - t_window
                    log.row(epoch + 1, step, "train", {"loss": run_loss / run_n, "accuracy": run_correct / run_n},
                            fps=run_n / max(el, 1e-9), elapsed=time.perf_counter() - t_start)
                    run_loss, run_correct, run_n, t_window = 0.0, 0, 0, time.perf_counter()
                if step % save_every == 0 and b + 1 < nb:
                    _save_resume(out, model, opt, {"epoch": epoch, "batch": b + 1, "step": step,
                                                   "settings": settings, "history": history})
            loop_s += time.perf_counter() - t_epoch
            metrics = {"epoch": epoch + 1, "step": step}
            if val_store is not None:
                v = evaluate(model, val_store, bins=bins)
                metrics["val"] = v
                log.row(epoch + 1, step, "val", v, elapsed=time.perf_counter() - t_start)
            history.append(metrics)
            save_checkpoint(out, model, extra={"epoch": epoch + 1, "step": step, "train": asdict(cfg),
                                               "data": str(data), "val": metrics.get("val")})
            _save_resume(out, model, opt, {"epoch": epoch + 1, "batch": 0, "step": step, "settings": settings,
                                           "history": history})
            if bar is not None and "val" in metrics:
                bar.write(f"epoch {epoch + 1}: val loss {metrics['val']['loss']:.4f}, "
                          f"accuracy {metrics['val']['accuracy']:.3f}")
    finally:
        if bar is not None:
            bar.close()
        log.close()
    elapsed = time.perf_counter() - t_start
    summary = {"settings": settings, "split": split_info, "history": history, "train_seconds": elapsed,
               "load_seconds": load_s, "frames_per_s": frames_done / max(elapsed, 1e-9),
               "step_frames_per_s": frames_done / max(loop_s, 1e-9),
               "chance_loss": _chance_loss(ds, train_idx, val_idx, bins), "in_memory": bool(fits)}
    tmp = out / (SUMMARY_FILE + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out / SUMMARY_FILE)
    return summary


def _init_weights(model, path: Path) -> None:
    """Copy the weights of the checkpoint ``path`` into ``model`` (same architecture required)."""
    from ocdrive_agents.policies.models import CheckpointError, load_weights_into, read_checkpoint_config, read_checkpoint_weights

    try:
        config, _ = read_checkpoint_config(path)
        if config.name != model.config.name:
            raise TrainError(f"init_from={str(path)!r} holds a {config.name!r} model, not {model.config.name!r}; "
                             "start from a checkpoint of the same model")
        state, meta = read_checkpoint_weights(path)
        load_weights_into(model, state, f"init_from={str(path)!r}", saved_model=meta.get("model"))
    except CheckpointError as exc:
        raise TrainError(str(exc)) from None


def _chance_loss(ds, train_idx, val_idx, bins=None) -> dict:
    """Cross-entropy of uniform guessing and of the training label frequencies on validation."""
    n = N_ACTIONS if bins is None else bins.n_classes
    labels = ds.column("label") if bins is None else bins.encode(ds.column("future_speed"))
    p = np.bincount(labels[train_idx], minlength=n).astype(float) + 1.0
    p /= p.sum()
    v = labels[val_idx] if len(val_idx) else labels[train_idx]
    return {"uniform": float(np.log(n)), "label_prior": float(-np.log(p[v]).mean())}


# --------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    ap = argparse.ArgumentParser(prog="python -m ocdrive_agents.train", description=__doc__.split("\n\n")[0].replace("``", ""),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Exit codes: 0 done, 1 error (one line on stderr), 2 bad arguments, "
                                        "130 interrupted (rerun with --resume).")
    ap.add_argument("--model", required=True, help=f"policy to train: one of {', '.join(MODEL_NAMES)}")
    ap.add_argument("--data", required=True, type=Path, help="dataset directory written by ocdrive_agents.collect")
    ap.add_argument("--out", required=True, type=Path, help="run directory (checkpoint, metrics.csv, tb/, train.json)")
    ap.add_argument("--boxes", default=d.boxes, choices=("gt", "noisy"),
                    help=f"box stream the object models see (default: {d.boxes})")
    ap.add_argument("--epochs", type=int, default=d.epochs, help=f"passes over the training frames (default: {d.epochs})")
    ap.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default: {d.lr:g})")
    ap.add_argument("--weight-decay", type=float, default=d.weight_decay,
                    help=f"Adam weight decay (default: {d.weight_decay:g})")
    ap.add_argument("--batch-size", type=int, default=d.batch_size, help=f"frames per step (default: {d.batch_size})")
    ap.add_argument("--data-fraction", type=float, default=d.data_fraction,
                    help="fraction of the training episodes to use, in (0, 1] (default: 1)")
    ap.add_argument("--val-fraction", type=float, default=d.val_fraction,
                    help=f"fraction of the episodes held out for validation, in [0, 1) (default: {d.val_fraction:g})")
    ap.add_argument("--k", type=int, default=d.k, help=f"objects kept by the sparse heads (default: {d.k})")
    ap.add_argument("--use-speed", action="store_true", help="also feed the ego speed to the final layer")
    ap.add_argument("--keep-flagged", action="store_true",
                    help="train on the frames under injected noise and the 7 after it too (default: dropped)")
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of the split, the batches and the weights (default: 0)")
    ap.add_argument("--log-every", type=int, default=50, help="steps between training log rows (default: 50)")
    ap.add_argument("--save-every", type=int, default=200, help="steps between resume checkpoints (default: 200)")
    ap.add_argument("--cache-gb", type=float, default=8.0,
                    help="read the frames into memory when they fit in this many GiB, else stream them (default: 8)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: 0 = torch's choice)")
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default: cpu)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the interrupted run in --out (same flags)")
    g.add_argument("--overwrite", action="store_true", help="delete the run in --out and start again")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    try:
        cfg = TrainConfig(model=args.model, boxes=args.boxes, epochs=args.epochs, lr=args.lr,
                          weight_decay=args.weight_decay, batch_size=args.batch_size, data_fraction=args.data_fraction,
                          val_fraction=args.val_fraction, seed=args.seed, keep_flagged=args.keep_flagged, k=args.k,
                          use_speed=args.use_speed)
        if args.log_every <= 0 or args.save_every <= 0 or args.cache_gb < 0 or args.threads < 0:
            raise TrainError("--log-every and --save-every must be positive, --cache-gb and --threads non-negative")
    except (TrainError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        summary = train(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite,
                        log_every=args.log_every, save_every=args.save_every, cache_gb=args.cache_gb,
                        progress=not args.quiet, device=args.device)
    except KeyboardInterrupt:
        print(f"\ninterrupted; run the same command with --resume to continue from the last checkpoint in "
              f"{args.out}", file=sys.stderr)
        return 130
    except (OCDriveError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    last = summary["history"][-1] if summary["history"] else {}
    val = last.get("val")
    msg = f"trained {cfg.model} for {cfg.epochs} epochs in {summary['train_seconds']:.0f} s " \
          f"({summary['frames_per_s']:.0f} frames/s) -> {args.out}"
    if val:
        msg += f"; validation loss {val['loss']:.3f} (chance {summary['chance_loss']['label_prior']:.3f}), " \
               f"accuracy {val['accuracy']:.3f}"
    print(msg)
    return 0
