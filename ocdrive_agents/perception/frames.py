"""The detector's training and validation frames, read from collected datasets.

A dataset made by ``python -m ocdrive_agents.collect`` stores every frame's image and both box
streams; the detector learns from the image and the ground-truth boxes (``gt_boxes``,
``gt_box_mask``, ``gt_box_class``: vehicles, parked cars among them, pedestrians and traffic
lights, the nearest :data:`~ocdrive_env.spec.MAX_BOXES`). Each dataset is split by whole
episodes (:meth:`~ocdrive_agents.data.dataset.Dataset.split`, frames under injected noise
kept: a detector has nothing to learn from the label), and every ``every``-th frame of each
side is read into memory (consecutive frames at 12 Hz are nearly the same picture).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ocdrive_agents.data.dataset import DatasetError, open_dataset

GT_FIELDS = ("image", "gt_boxes", "gt_box_mask", "gt_box_class")
NOISY_FIELDS = ("noisy_boxes", "noisy_box_mask", "noisy_box_class", "noisy_box_score")


@dataclass
class Frames:
    """Frames in memory: ``image uint8[N, H, W, 3]``, ``boxes float32[N, K, 4]``, ``mask``,
    ``cls`` ``uint8[N, K]``, and where each came from (``source`` index into the datasets)."""

    image: np.ndarray
    boxes: np.ndarray
    mask: np.ndarray
    cls: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(len(self.image))

    @staticmethod
    def concat(parts: Sequence["Frames"]) -> "Frames":
        return Frames(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("image", "boxes", "mask", "cls",
                                                                               "source")))


def open_checked(directory: str | Path, fields: Sequence[str] = GT_FIELDS):
    """A dataset that has ``fields`` (a clear :class:`DatasetError` when it is not one)."""
    ds = open_dataset(directory)
    missing = [f for f in fields if f not in ds.field_info]
    if missing:
        raise DatasetError(f"{directory} has no {', '.join(missing)}: it is not a dataset of camera frames and "
                           "boxes; give one made by python -m ocdrive_agents.collect")
    return ds


def read_split(directories: Sequence[str | Path], every: int, val_fraction: float, seed: int,
               val_every: int | None = None) -> tuple[Frames, Frames, list[dict]]:
    """``(train, val, described)``: every ``every``-th training frame and every ``val_every``-th
    (default ``2 * every``) validation frame of each dataset, and per dataset what was read
    (directory, env, frames, episodes, frames taken)."""
    train, val, described = [], [], []
    for k, d in enumerate(directories):
        ds = open_checked(d)
        tr, va = ds.split(val_fraction, seed=seed, drop_flagged=False)
        tr, va = tr[::every], va[::(val_every or 2 * every)]
        for idx, out in ((tr, train), (va, val)):
            g = ds.get(idx, GT_FIELDS)
            out.append(Frames(g["image"], g["gt_boxes"].astype(np.float32), g["gt_box_mask"], g["gt_box_class"],
                              np.full(len(idx), k, np.int16)))
        described.append({"directory": str(d), "env_id": ds.manifest.get("env_id"), "frames": len(ds),
                          "episodes": len(ds.episodes), "train_frames": int(len(tr)), "val_frames": int(len(va)),
                          "seed": ds.manifest.get("seed"), "locations": ds.manifest.get("locations")})
        ds.close()
    return Frames.concat(train), Frames.concat(val), described
