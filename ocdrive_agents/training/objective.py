"""What a run learns from one batch: the tensors of a batch (:class:`Batch`, :func:`batch_tensors`)
and the loss (:func:`row_losses`).

The loss of a frame is the softmax cross-entropy of the action logits against

* the expert's discrete label (the paper), or
* with ``soft_lateral``, a *soft* label: the label's longitudinal part, and over the lateral part
  the distribution whose expected curvature is the expert's own continuous steering
  (:func:`~ocdrive_env.control.lateral_distribution`): a 300 m bend is 1.8 % left, not "straight"
  (below the discretisation's 25 m threshold) or "left" (a 5.5 m corner). A model executed with
  ``lateral="expected"`` then steers the curvature it learned;

plus, with ``speed_loss`` > 0, that weight times the squared error of the model's speed
prediction (its ``speed_head``, in units of :data:`~ocdrive_agents.policies.config.SPEED_SCALE_MPS`),
the auxiliary task that keeps a model from reading "stand still" off its own speed input alone.

``wait_weight`` scales the loss of *waiting* frames: the ego stands (under
:data:`STANDING_MPS`) and the label is stop. They are a third of a town's demonstrations and near
copies of each other (a red light holds the expert for up to 19 s), while the frames where the
expert sets off from a standstill, the decision a policy must learn at every stop line, are 1 %
(255 of 20000 in the small study's town data against 7302 waiting ones): at full weight a model
learns "standing means stop".

``turn_weight`` scales the loss of frames whose (hard) label turns left or right: 3 % and 4 % of
a town's labels, where a model must take the commanded turn.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from ocdrive_env.control import N_ACTIONS, STOP, STRAIGHT, PIDConfig, corner_curvature, lateral_distribution
from ocdrive_env.expert.config import command_curvature

from ocdrive_agents.policies import SPEED_SCALE_MPS, PolicyOutput
from ocdrive_agents.training.speedbins import SpeedBins


STANDING_MPS = 0.5
"""Below this speed (m/s) a frame labelled stop is a waiting frame (``wait_weight``)."""


class Batch(NamedTuple):
    """One batch as tensors; ``command`` and ``soft`` are None where the run does not read them."""

    image: torch.Tensor              #: [b, H, W, 3] uint8
    boxes: torch.Tensor              #: [b, K, 4] float32, xyxy pixels
    mask: torch.Tensor               #: [b, K] bool
    speed: torch.Tensor              #: [b, 1] float32, m/s
    label: torch.Tensor              #: [b] int64: the action, or the future speed's bin
    command: torch.Tensor | None     #: [b] int64 route command, or None
    soft: torch.Tensor | None        #: [b, 9] float32 soft label (sums to 1), or None

    def to(self, device: torch.device | str) -> "Batch":
        """The batch on ``device``."""
        return Batch(*(None if t is None else t.to(device, non_blocking=True) for t in self))


def soft_labels(label: np.ndarray, expert_command: np.ndarray, speed: np.ndarray | None = None,
                corner_accel: float = 0.0, turn_radius_m: float = PIDConfig.turn_radius_m) -> np.ndarray:
    """``[b, 9]`` float32: the soft label of each frame (see the module docstring).

    ``label [b]``: the discrete labels (their longitudinal part is kept); ``expert_command
    [b, 3]``: the expert's continuous ``(throttle, steer, brake)``; with ``corner_accel > 0`` a
    full turn is :func:`~ocdrive_env.control.corner_curvature` at each frame's ``speed [b]``.
    """
    steer = np.asarray(expert_command, dtype=np.float64)[:, 1]
    kappa = command_curvature(steer)                                           # [b], 1/m
    corner = corner_curvature(np.zeros(len(steer)) if speed is None else np.asarray(speed).reshape(-1),
                              turn_radius_m, corner_accel)
    lateral = lateral_distribution(kappa, 1.0 / corner)                        # [b, 3]
    lon = np.asarray(label, dtype=np.int64) % 3
    out = np.zeros((len(lon), 3, 3), np.float32)
    out[np.arange(len(lon)), :, lon] = lateral
    return out.reshape(len(lon), N_ACTIONS)


def batch_tensors(batch: dict[str, np.ndarray], boxes: str, bins: SpeedBins | None = None,
                  command: bool = False, soft: bool = False, corner_accel: float = 0.0) -> Batch:
    """A batch of a store (dict of numpy arrays) -> :class:`Batch`; the label is the action, or
    the future speed's bin with ``bins``; ``command`` / ``soft``: also the route command / the
    soft label (their fields must be in the batch; ``corner_accel``: see :func:`soft_labels`)."""
    image = torch.from_numpy(np.ascontiguousarray(batch["image"]))
    b = torch.from_numpy(np.ascontiguousarray(batch[f"{boxes}_boxes"], dtype=np.float32))
    m = torch.from_numpy(np.ascontiguousarray(batch[f"{boxes}_box_mask"])).bool()
    speed = torch.from_numpy(np.ascontiguousarray(batch["speed"], dtype=np.float32)).reshape(-1, 1)
    if bins is None:
        label = torch.from_numpy(np.ascontiguousarray(batch["label"]).astype(np.int64))
    else:
        label = torch.from_numpy(bins.encode(batch["future_speed"]))
    cmd = torch.from_numpy(np.asarray(batch["command"]).astype(np.int64).reshape(-1)) if command else None
    target = (torch.from_numpy(soft_labels(batch["label"], batch["expert_command"], batch["speed"], corner_accel))
              if soft else None)
    return Batch(image, b, m, speed, label, cmd, target)


def logits_of(out: PolicyOutput, bins: SpeedBins | None) -> torch.Tensor:
    """The logits a run learns: the actions', or the future-speed head's with ``bins``."""
    return out.logits if bins is None else out.offline_logits


def row_losses(out: PolicyOutput, batch: Batch, bins: SpeedBins | None = None,
               speed_loss: float = 0.0, wait_weight: float = 1.0, turn_weight: float = 1.0) -> torch.Tensor:
    """``[b]``: each frame's loss (see the module docstring); the run's loss is their mean."""
    logits = logits_of(out, bins)
    if batch.soft is not None and bins is None:
        loss = -(batch.soft * F.log_softmax(logits, dim=1)).sum(dim=1)
    else:
        loss = F.cross_entropy(logits, batch.label, reduction="none")
    if wait_weight != 1.0 and bins is None:
        waiting = (batch.speed.reshape(-1) < STANDING_MPS) & (batch.label % 3 == STOP)
        loss = torch.where(waiting, loss * wait_weight, loss)
    if turn_weight != 1.0 and bins is None:
        turning = batch.label // 3 != STRAIGHT
        loss = torch.where(turning, loss * turn_weight, loss)
    if speed_loss > 0 and out.speed is not None:
        err = (out.speed - batch.speed.reshape(-1)) / SPEED_SCALE_MPS
        loss = loss + speed_loss * err.square()
    return loss


def model_inputs(batch: Batch) -> dict:
    """The keyword inputs of a policy's forward for ``batch``."""
    return {"speed": batch.speed, "command": batch.command}


__all__ = ["STANDING_MPS", "Batch", "soft_labels", "batch_tensors", "logits_of", "row_losses", "model_inputs"]
