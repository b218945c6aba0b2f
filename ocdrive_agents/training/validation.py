"""A model's figures on held-out frames: :func:`evaluate` (loss, accuracy, recall per action) and
what guessing would score (:func:`chance_loss`)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ocdrive_env.control import ACTION_NAMES, N_ACTIONS

from ocdrive_agents.policies import OCDrivePolicy, PolicyOutput
from ocdrive_agents.training.frames import to_tensors
from ocdrive_agents.training.speedbins import SpeedBins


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


def chance_loss(ds, train_idx: np.ndarray, val_idx: np.ndarray, bins: SpeedBins | None = None) -> dict[str, float]:
    """Cross-entropy of uniform guessing and of the training label frequencies on validation."""
    n = N_ACTIONS if bins is None else bins.n_classes
    labels = ds.column("label") if bins is None else bins.encode(ds.column("future_speed"))
    p = np.bincount(labels[train_idx], minlength=n).astype(float) + 1.0
    p /= p.sum()
    v = labels[val_idx] if len(val_idx) else labels[train_idx]
    return {"uniform": float(np.log(n)), "label_prior": float(-np.log(p[v]).mean())}


__all__ = ["target_logits", "evaluate", "chance_loss"]
