"""What decides a training run (:class:`TrainConfig`, stored in ``train.json`` and checked on
``--resume``) and the error of a run that cannot start or go on."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ocdrive_env.errors import OCDriveError

from ocdrive_agents.cli import check_number, check_whole
from ocdrive_agents.names import BOX_STREAMS, MODEL_NAMES
from ocdrive_agents.policies import ModelConfig, ModelError
from ocdrive_agents.training.speedbins import N_BINS, SpeedBins

TARGETS = ("action", "future")
"""What a run learns: the expert's action (9 classes) or its future speeds (900 joint bins)."""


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
        if self.target not in TARGETS:
            raise TrainError(f"target={self.target!r} is not valid; choose {' or '.join(TARGETS)}")
        if self.target == "future" and self.bins is None:
            raise TrainError("the future target needs its speed bins (v_max, w_max); see ocdrive_agents.training.speedbins")
        if self.model not in MODEL_NAMES:
            raise TrainError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if self.boxes not in BOX_STREAMS:
            raise TrainError(f"boxes={self.boxes!r} is not valid; choose {' or '.join(BOX_STREAMS)}")
        check_whole("epochs", self.epochs, 1, 10_000, error=TrainError)
        check_whole("batch_size", self.batch_size, 1, 65536, error=TrainError)
        check_number("data_fraction", self.data_fraction, 0.0, 1.0, low_open=True, error=TrainError)
        check_number("val_fraction", self.val_fraction, 0.0, 1.0, error=TrainError)
        if self.val_fraction == 1.0:
            raise TrainError("val_fraction=1 leaves no episodes to train on; give a fraction in [0, 1)")
        check_number("lr", self.lr, 0.0, math.inf, low_open=True, error=TrainError)
        check_number("weight_decay", self.weight_decay, 0.0, math.inf, error=TrainError)
        try:  # the model's own options (k), checked here, before a run writes anything
            self.model_config()
        except ModelError as exc:
            raise TrainError(str(exc)) from None

    def model_config(self, image_size: tuple[int, int] | None = None) -> ModelConfig:
        """The policy this run trains, for images of ``image_size`` (default: the model's default)."""
        size = {} if image_size is None else {"image_size": tuple(image_size)}
        return ModelConfig(name=self.model, k=self.k, use_speed=self.use_speed,
                           offline_bins=N_BINS if self.target == "future" else 0, **size)

    def speed_bins(self) -> SpeedBins | None:
        """The future target's bins, or None for the action target."""
        return SpeedBins(*self.bins) if self.target == "future" else None


__all__ = ["TARGETS", "TrainError", "TrainConfig"]
