"""A run's log: one row per log step and per validation in ``<out>/metrics.csv`` and the same
scalars in TensorBoard (``<out>/tb``).

A new run writes the header atomically before any row, so the file always has one. A resumed
run goes on in the same files from the step its resume state was saved at: ``metrics.csv`` is
first rewritten to the header and the complete rows up to that step, and every TensorBoard event
file to its events up to that step (each file atomically), so what a killed run logged after its
last save is dropped and every log holds each step once, for any reader.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from ocdrive_env.control import ACTION_NAMES

from ocdrive_agents.files import TMP_SUFFIX, atomic_write, atomic_write_text

METRICS_FILE = "metrics.csv"
TENSORBOARD_DIR = "tb"
HPARAMS_TAG = "hparams"
"""Prefix of the final metrics written beside the hyperparameters (:meth:`TrainLog.hparams`)."""
COLUMNS = (["epoch", "step", "split", "loss", "accuracy"] + [f"acc_{n}" for n in ACTION_NAMES]
           + ["frames_per_s", "elapsed_s"])
"""The columns of ``metrics.csv``: ``acc_<action>`` is the recall of that action (blank when absent)."""
HEADER = ",".join(COLUMNS)
"""The first line of ``metrics.csv``."""


def rows_up_to(path: Path, step: int) -> list[list[str]]:
    """The complete rows of the ``metrics.csv`` at ``path`` whose step is at most ``step`` (none
    if there is no such file); a row cut off by a kill, or the header, is not one."""
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    kept = []
    for r in rows:
        if len(r) == len(COLUMNS) and r[1].isdigit() and int(r[1]) <= step:
            kept.append(r)
    return kept


def _csv_text(rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


HPARAMS_PREFIXES = (f"{HPARAMS_TAG}/", "_hparams_/")
"""Tags of the summaries :meth:`TrainLog.hparams` writes at a run's end (its final metrics, and
the HParams plugin's own)."""


def _dropped(event: Any, step: int) -> bool:
    """A summary logged after ``step``, or one of a run's end (:data:`HPARAMS_PREFIXES`): a run
    killed after its last resume save but before it exited has written those already, and its
    resume writes them again at the same step."""
    return event.HasField("summary") and (
        event.step > step or any(v.tag.startswith(HPARAMS_PREFIXES) for v in event.summary.value))


def cut_tensorboard(tb: Path, step: int) -> None:
    """Drop the summaries logged after ``step``, and those of a run's end, from every event file
    in ``tb`` (each file that changes is rewritten atomically; a record cut off by a kill goes
    too)."""
    if not tb.is_dir():
        return
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    for path in sorted(tb.glob("events.out.tfevents.*")):
        if path.name.endswith(TMP_SUFFIX):
            path.unlink()                             # a rewrite cut off by a kill
            continue
        records = list(RawEventFileLoader(str(path)).Load())
        kept = [r for r in records if not _dropped(Event.FromString(r), step)]
        if len(kept) == len(records) and path.stat().st_size == sum(len(r) + 16 for r in records):
            continue

        def write(tmp: Path, kept: list[bytes] = kept) -> None:
            with open(tmp, "wb") as fh:
                writer = RecordWriter(fh)
                for r in kept:
                    writer.write(r)
        atomic_write(path, write)


FLUSH_S = 5
"""Seconds between the TensorBoard writer's flushes, and so the longest its ``close()`` waits."""


class TrainLog:
    """``metrics.csv`` and, if available, TensorBoard; ``resume_step``: go on from that step
    (the rows after it dropped), None for a new run."""

    def __init__(self, out: Path, resume_step: int | None = None, tensorboard: bool = True) -> None:
        self.path = out / METRICS_FILE
        kept = [] if resume_step is None else rows_up_to(self.path, resume_step)
        atomic_write_text(self.path, _csv_text([COLUMNS] + kept))
        self.fh = open(self.path, "a", newline="")
        self.w = csv.writer(self.fh)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                return
            if resume_step is not None:
                cut_tensorboard(out / TENSORBOARD_DIR, resume_step)
            # flush_secs bounds how long close() can wait: a Ctrl-C that lands while the writer's
            # thread is being woken has been seen to leave it asleep for the whole flush period
            # (120 s by default) before the interrupted run could exit
            self.tb = SummaryWriter(str(out / TENSORBOARD_DIR), flush_secs=FLUSH_S)

    def row(self, epoch: int, step: int, split: str, metrics: dict[str, Any], fps: float = float("nan"),
            elapsed: float = float("nan"), lr: float | None = None) -> None:
        """One row: ``metrics`` has ``loss``, ``accuracy`` and optionally ``per_action`` (name -> recall
        or None); ``lr``, the learning rate, goes to TensorBoard (``lr``)."""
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
            if lr is not None:
                self.tb.add_scalar("lr", lr, step)
            self.tb.flush()

    def hparams(self, config: dict[str, Any], metrics: dict[str, float | None], step: int) -> None:
        """The run's hyperparameters beside its final metrics (``hparams/<name>`` at ``step``), for
        TensorBoard's HParams tab, in the run's own event file (``add_hparams`` would open a
        second run folder); values that are not numbers, strings or booleans are written as text."""
        if self.tb is None:
            return
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        hp = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in config.items()}
        final = {f"{HPARAMS_TAG}/{k}": float(v) for k, v in metrics.items() if v is not None}
        writer = self.tb._get_file_writer()
        for summary in hparams_summaries(hp, final):
            writer.add_summary(summary, step)
        for k, v in final.items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


__all__ = ["METRICS_FILE", "TENSORBOARD_DIR", "COLUMNS", "HEADER", "rows_up_to", "cut_tensorboard", "TrainLog"]
