"""The frames a run trains and validates on: which rows of the dataset (:func:`select_frames`),
how they are held (in memory, :class:`InMemoryFrames`, or streamed from disk,
:class:`StreamedFrames`; :func:`open_stores` picks). The tensors of one batch are
:func:`~ocdrive_agents.training.objective.batch_tensors`.

A store has ``n`` (its frame count), ``boxes`` (the box stream it holds) and
``batches(order, batch_size, start=0, shard=None)``, which yields dicts of numpy arrays (``image
[b, H, W, 3]`` uint8, ``<boxes>_boxes [b, K, 4]``, ``<boxes>_box_mask [b, K]``, ``speed [b]`` and
``label [b]`` or ``future_speed [b, 2]``) for the positions ``order[start * batch_size:]``, batch by
batch (and the run's extra fields: ``command [b]``, ``expert_command [b, 3]``); with
``shard=(rank, world)`` only that rank's rows of each batch (:func:`shard_rows`).
"""

from __future__ import annotations

import math
import mmap
import os
import queue
import threading
import time
from typing import Iterator, NamedTuple

import numpy as np

from ocdrive_env.control import STOP
from ocdrive_env.spec import MAX_BOXES

from ocdrive_agents.training.config import TrainConfig, TrainError

IMAGE_CHUNK_ROWS = 2048
"""Rows of images read per call when this process reads them itself."""


def frame_fields(boxes: str, target: str = "action", extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The dataset fields a run reads for box stream ``boxes`` and ``target``, and ``extra``
    (:meth:`~ocdrive_agents.training.config.TrainConfig.extra_fields`; a soft-label run reads
    ``label`` with the future target's fields too)."""
    base = ("image", f"{boxes}_boxes", f"{boxes}_box_mask", "speed", "label" if target == "action" else "future_speed")
    return base + tuple(f for f in extra if f not in base)


KEYFRAME_WINDOW = 6
"""Frames (half a second at 12 Hz) on either side of a change between the expert's stop and go
labels that are key frames (:func:`key_frames`)."""


def key_frames(label: np.ndarray, row_episode: np.ndarray, window: int = KEYFRAME_WINDOW) -> np.ndarray:
    """``bool [n]``: the rows within ``window`` frames of a frame where the expert's label turns
    from stop to go or from go to stop (its longitudinal part, ``label % 3``, becomes or stops
    being ``STOP``) inside one episode: where the expert sets off from a stop line or stops at
    one. In a town's demonstrations there are about 250 such changes in 40,000 frames (their
    windows hold 7 %), against 13,000 frames of standing: the decision a policy must get right at
    every stop line is rare in the data (Wen et al. 2021 weight such key frames up)."""
    stop = np.asarray(label).astype(np.int64) % 3 == STOP
    ep = np.asarray(row_episode)
    n = len(stop)
    change = np.flatnonzero((stop[1:] != stop[:-1]) & (ep[1:] == ep[:-1])) + 1   # first frame after a change
    if n == 0 or len(change) == 0:
        return np.zeros(n, bool)
    pos = np.arange(n)
    j = np.searchsorted(change, pos)
    after, before = change[np.minimum(j, len(change) - 1)], change[np.maximum(j - 1, 0)]
    return (((after - pos <= window) & (after >= pos) & (ep[after] == ep))
            | ((pos - before <= window) & (before <= pos) & (ep[before] == ep)))


def select_frames(ds, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Training and validation row indices: validation by whole episodes, then ``data_fraction`` of
    the training episodes, both drawn with ``cfg.data_seed`` (the same for every training seed);
    flagged frames dropped unless ``keep_flagged``; with ``keyframe_repeat`` N > 1 every training
    key frame (:func:`key_frames`) N times."""
    train, val = ds.split(val_fraction=cfg.val_fraction, seed=cfg.data_seed, drop_flagged=not cfg.keep_flagged)
    row_ep = np.repeat(np.arange(len(ds.episodes)), ds.episodes["length"])
    train_eps = np.unique(row_ep[train])
    info = {"train_episodes_total": int(len(train_eps))}
    if cfg.data_fraction < 1.0 and len(train_eps):
        n = max(1, int(math.ceil(cfg.data_fraction * len(train_eps))))
        keep = np.random.default_rng([cfg.data_seed, 0xF4AC]).permutation(train_eps)[:n]
        train = train[np.isin(row_ep[train], keep)]
        train_eps = np.sort(keep)
    if cfg.keyframe_repeat > 1 and len(train):
        key = train[key_frames(ds.get(np.arange(len(ds)), fields=("label",))["label"], row_ep)[train]]
        info["key_frames"] = int(len(key))
        train = np.sort(np.concatenate([train] + [key] * (cfg.keyframe_repeat - 1)))
    info.update(train_episodes=int(len(train_eps)), train_frames=int(len(train)), val_frames=int(len(val)),
                val_episodes=int(len(np.unique(row_ep[val]))))
    if len(train) == 0:
        raise TrainError(f"{ds.directory} has no usable training frames (after dropping the noise-flagged ones and "
                         "the validation episodes); collect more frames or pass --keep-flagged")
    return train, val, info


def shard_rows(positions: np.ndarray, shard: tuple[int, int] | None) -> np.ndarray:
    """Rank ``r``'s rows ``positions[r::W]`` of one global batch (``shard=(r, W)``; all of them for
    None). A rank with none (a last batch of under ``W`` rows) gets the batch's first row, to
    keep in step with the others; its loss counts zero
    (:func:`~ocdrive_agents.training.distributed.shard_loss`)."""
    if shard is None:
        return positions
    rank, world = shard
    mine = positions[rank::world]
    return mine if len(mine) else positions[:1]


def _read_images(ds, indices: np.ndarray, out: np.ndarray, lo: int = 0, hi: int | None = None,
                 chunk: int = IMAGE_CHUNK_ROWS) -> None:
    """``out[lo:hi] = image of rows indices[lo:hi]``, ``chunk`` rows per read."""
    hi = len(indices) if hi is None else hi
    for a in range(lo, hi, chunk):
        b = min(a + chunk, hi)
        out[a:b] = ds.get(indices[a:b], fields=("image",))["image"]


def _read_images_forked(ds, indices: np.ndarray, out: np.ndarray, readers: int) -> bool:
    """Read the images with ``readers`` forked processes, each a contiguous part of the rows, into
    ``out`` (a shared anonymous mapping). True if every reader finished."""
    bounds = np.linspace(0, len(indices), readers + 1).astype(int)
    pids = []
    for r in range(readers):
        pid = os.fork()
        if pid == 0:   # child: read its rows into the shared mapping, then leave at once
            code = 0
            try:
                _read_images(ds, indices, out, bounds[r], bounds[r + 1], chunk=1024)
            except BaseException:
                code = 1
            os._exit(code)
        pids.append(pid)
    failed = [pid for pid in pids if os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) != 0]
    return not failed


class InMemoryFrames:
    """All selected frames read once into arrays; batches by a seeded permutation per epoch.

    The images (most of the bytes, and gzip to inflate) are read by ``readers`` forked
    processes into one shared anonymous mapping, each a contiguous part of the rows, while
    this process reads the small fields; on 2 cores that halves the one-off read. (``progress``
    is accepted for symmetry with the training loop; the read shows none.)
    """

    def __init__(self, ds, indices: np.ndarray, boxes: str, progress: bool = False, readers: int | None = None,
                 min_parallel_rows: int = 4096, target: str = "action", extra: tuple[str, ...] = ()) -> None:
        self.n = len(indices)
        self.boxes = boxes
        indices = np.asarray(indices, dtype=np.int64)
        small = [k for k in frame_fields(boxes, target, extra) if k != "image"]
        self.arrays = ds.get(indices, fields=small) if self.n else {k: np.zeros((0,) + ds.field_info[k][1],
                                                                                   ds.field_info[k][0]) for k in small}
        dtype, shape = ds.field_info["image"]
        count = self.n * int(np.prod(shape))
        readers = readers or min(os.cpu_count() or 1, 4)
        if self.n < min_parallel_rows or readers < 2 or not hasattr(os, "fork"):
            image = np.empty((self.n,) + tuple(shape), dtype)
            _read_images(ds, indices, image)
        else:
            buf = mmap.mmap(-1, max(1, count * np.dtype(dtype).itemsize))
            image = np.frombuffer(buf, dtype=dtype, count=count).reshape((self.n,) + tuple(shape))
            if not _read_images_forked(ds, indices, image, readers):
                # a reader failed: read again here, where the error (a damaged shard, say) surfaces
                _read_images(ds, indices, image)
        self.arrays["image"] = image

    def batches(self, order: np.ndarray, batch_size: int, start: int = 0,
                shard: tuple[int, int] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Yield batches of positions ``order[start*bs:]`` (positions into this store); ``shard``:
        this rank's rows of each (:func:`shard_rows`)."""
        for b in range(start, int(math.ceil(len(order) / batch_size))):
            sel = shard_rows(np.sort(order[b * batch_size:(b + 1) * batch_size]), shard)
            yield {k: v[sel] for k, v in self.arrays.items()}


class StreamedFrames:
    """Frames read from disk as needed: the epoch's order is a shuffle of blocks of consecutive
    rows (fast to read), shuffled again inside a buffer of blocks; a thread reads ahead."""

    def __init__(self, ds, indices: np.ndarray, boxes: str, block: int = 256, buffer_blocks: int = 16,
                 target: str = "action", extra: tuple[str, ...] = ()) -> None:
        self.ds, self.indices, self.boxes, self.target, self.extra = ds, indices, boxes, target, extra
        self.n = len(indices)
        self.block, self.buffer_blocks = block, buffer_blocks

    def epoch_order(self, rng: np.random.Generator) -> np.ndarray:
        """The positions of one epoch, in reading order."""
        nb = int(math.ceil(self.n / self.block))
        blocks = rng.permutation(nb)
        order = []
        for g in range(0, nb, self.buffer_blocks):
            pos = np.concatenate([np.arange(b * self.block, min((b + 1) * self.block, self.n))
                                  for b in blocks[g:g + self.buffer_blocks]])
            order.append(rng.permutation(pos))
        return np.concatenate(order) if order else np.zeros(0, np.int64)

    def batches(self, order: np.ndarray, batch_size: int, start: int = 0,
                shard: tuple[int, int] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Yield batches of positions ``order[start*bs:]``, read ahead by a thread; ``shard``:
        only this rank's rows of each are read (:func:`shard_rows`)."""
        names = frame_fields(self.boxes, self.target, self.extra)
        nb = int(math.ceil(len(order) / batch_size))
        q: queue.Queue = queue.Queue(maxsize=4)
        stop = threading.Event()

        def reader():
            try:
                for b in range(start, nb):
                    if stop.is_set():
                        return
                    pos = shard_rows(order[b * batch_size:(b + 1) * batch_size], shard)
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


def epoch_order(store, rng: np.random.Generator) -> np.ndarray:
    """One epoch's order of ``store``'s positions: blocks for a streamed store, a permutation otherwise."""
    return store.epoch_order(rng) if isinstance(store, StreamedFrames) else rng.permutation(store.n)


class Stores(NamedTuple):
    """The training and validation frames of a run, and how they were held."""

    train: InMemoryFrames | StreamedFrames
    val: InMemoryFrames | StreamedFrames | None   #: None without validation frames
    load_seconds: float                           #: the one-off read into memory (0 when streamed)
    in_memory: bool


def open_stores(ds, train_idx: np.ndarray, val_idx: np.ndarray, cfg: TrainConfig, image_size: tuple[int, int],
                cache_gb: float, progress: bool = False, validate: bool = True) -> Stores:
    """Read the frames into memory when they fit in ``cache_gb`` GiB, else stream them.
    ``validate=False``: no validation store (a torchrun rank other than 0), the same choice."""
    bytes_per = int(np.prod(image_size)) * 3 + MAX_BOXES * 4 * 4 + 64
    fits = (len(train_idx) + len(val_idx)) * bytes_per < cache_gb * 2 ** 30
    if not validate:
        val_idx = val_idx[:0]
    kw = {"target": cfg.target, "extra": cfg.extra_fields()}
    if not fits:
        return Stores(StreamedFrames(ds, train_idx, cfg.boxes, **kw),
                      StreamedFrames(ds, val_idx, cfg.boxes, **kw) if len(val_idx) else None, 0.0, False)
    t0 = time.perf_counter()
    store = InMemoryFrames(ds, train_idx, cfg.boxes, progress=progress, **kw)
    val_store = InMemoryFrames(ds, val_idx, cfg.boxes, progress=False, **kw) if len(val_idx) else None
    return Stores(store, val_store, time.perf_counter() - t0, True)


__all__ = ["KEYFRAME_WINDOW", "key_frames", "frame_fields", "select_frames", "shard_rows", "InMemoryFrames",
           "StreamedFrames", "epoch_order", "Stores", "open_stores"]
