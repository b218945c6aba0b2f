"""A run's log: one row per log step and per validation in ``<out>/metrics.csv`` (appended, so a
resumed run goes on in the same file) and the same scalars in TensorBoard (``<out>/tb``)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from ocdrive_env.control import ACTION_NAMES

METRICS_FILE = "metrics.csv"
TENSORBOARD_DIR = "tb"
COLUMNS = (["epoch", "step", "split", "loss", "accuracy"] + [f"acc_{n}" for n in ACTION_NAMES]
           + ["frames_per_s", "elapsed_s"])
"""The columns of ``metrics.csv``: ``acc_<action>`` is the recall of that action (blank when absent)."""


class TrainLog:
    """``metrics.csv`` (header written when the file is new) and, if available, TensorBoard."""

    def __init__(self, out: Path, tensorboard: bool = True) -> None:
        self.path = out / METRICS_FILE
        new = not self.path.exists()
        self.fh = open(self.path, "a", newline="")
        self.w = csv.writer(self.fh)
        if new:
            self.w.writerow(COLUMNS)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(out / TENSORBOARD_DIR))
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                self.tb = None

    def row(self, epoch: int, step: int, split: str, metrics: dict[str, Any], fps: float = float("nan"),
            elapsed: float = float("nan")) -> None:
        """One row: ``metrics`` has ``loss``, ``accuracy`` and optionally ``per_action`` (name -> recall or None)."""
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


__all__ = ["METRICS_FILE", "TENSORBOARD_DIR", "COLUMNS", "TrainLog"]
