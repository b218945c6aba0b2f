"""A model's figures on held-out frames: :func:`evaluate` (loss, accuracy, recall per action) and
what guessing would score (:func:`chance_loss`)."""

from __future__ import annotations

import numpy as np
import torch

from ocdrive_env.control import ACTION_NAMES, N_ACTIONS

from ocdrive_agents.policies import OCDrivePolicy
from ocdrive_agents.training.objective import batch_tensors, logits_of, model_inputs, row_losses
from ocdrive_agents.training.speedbins import SpeedBins


@torch.no_grad()
def evaluate(model: OCDrivePolicy, store, batch_size: int = 256, bins: SpeedBins | None = None,
             soft: bool = False, speed_loss: float = 0.0, wait_weight: float = 1.0, turn_weight: float = 1.0) -> dict:
    """Loss, accuracy and per-action accuracy (recall) of ``model`` on every frame of ``store``;
    with ``bins`` (:class:`~ocdrive_agents.training.speedbins.SpeedBins`) the 900-way future-speed
    head instead (and no per-action figures). The loss is the run's own
    (:func:`~ocdrive_agents.training.objective.row_losses`: ``soft`` labels, ``speed_loss``,
    ``wait_weight``, ``turn_weight``); the
    accuracy counts the argmax against the discrete label; with a speed head, ``speed_rmse`` is
    its error in m/s."""
    model.eval()
    dev = next(model.parameters()).device
    total, loss_sum, hits, sq_speed = 0, 0.0, 0, 0.0
    correct, count = np.zeros(N_ACTIONS), np.zeros(N_ACTIONS)
    for batch in store.batches(np.arange(store.n), batch_size):
        b = batch_tensors(batch, store.boxes, bins, command=model.config.uses_command, soft=soft,
                          corner_accel=model.config.corner_accel).to(dev)
        out = model(b.image, b.boxes, b.mask, **model_inputs(b))
        logits, label = logits_of(out, bins), b.label
        loss_sum += float(row_losses(out, b, bins, speed_loss, wait_weight, turn_weight).sum())
        if out.speed is not None:
            sq_speed += float((out.speed - b.speed.reshape(-1)).square().sum())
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
    doc = {"loss": loss_sum / max(total, 1), "accuracy": hits / max(total, 1), "per_action": per_action,
           "frames": int(total)}
    if model.config.speed_head:
        doc["speed_rmse"] = float(np.sqrt(sq_speed / max(total, 1)))
    return doc


def chance_loss(ds, train_idx: np.ndarray, val_idx: np.ndarray, bins: SpeedBins | None = None) -> dict[str, float]:
    """Cross-entropy of uniform guessing and of the training label frequencies on validation."""
    n = N_ACTIONS if bins is None else bins.n_classes
    labels = ds.column("label") if bins is None else bins.encode(ds.column("future_speed"))
    p = np.bincount(labels[train_idx], minlength=n).astype(float) + 1.0
    p /= p.sum()
    v = labels[val_idx] if len(val_idx) else labels[train_idx]
    return {"uniform": float(np.log(n)), "label_prior": float(-np.log(p[v]).mean())}


__all__ = ["evaluate", "chance_loss"]
