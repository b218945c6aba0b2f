"""The training log's resume: ``metrics.csv`` and TensorBoard keep each step once."""

from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
from tensorboard.compat.proto.event_pb2 import Event

from ocdrive_agents.training.log import TENSORBOARD_DIR, TrainLog

METRICS = {"loss": 1.0, "accuracy": 0.5}


def scalars(out):
    found = []
    for path in sorted((out / TENSORBOARD_DIR).iterdir()):
        for record in RawEventFileLoader(str(path)).Load():
            event = Event.FromString(record)
            found += [(v.tag, event.step) for v in event.summary.value]
    return found


def a_run(out, steps, resume_step=None):
    log = TrainLog(out, resume_step=resume_step)
    for step in steps:
        log.row(1, step, "train", METRICS, lr=1e-3)
    log.hparams({"model": "baseline", "lr": 1e-3}, {"val_loss": 0.9}, steps[-1] if steps else resume_step)
    log.close()


def test_a_resume_after_the_runs_end_writes_its_end_once(tmp_path):
    """A run killed after its last resume save and its hparams, but before it exited: the resume
    at that same step writes the hparams summaries again, and they are in TensorBoard once."""
    a_run(tmp_path, [1, 2, 3])
    first = scalars(tmp_path)
    assert ("hparams/val_loss", 3) in first and ("_hparams_/experiment", 3) in first
    a_run(tmp_path, [], resume_step=3)                  # nothing left to train: only the end again
    again = scalars(tmp_path)
    assert len(set(again)) == len(again), sorted(again)
    assert sorted(again) == sorted(first)


def test_a_resume_drops_the_steps_after_its_save(tmp_path):
    a_run(tmp_path, [1, 2, 3, 4])
    a_run(tmp_path, [3, 4, 5], resume_step=2)
    got = scalars(tmp_path)
    assert len(set(got)) == len(got), sorted(got)
    assert sorted(s for t, s in got if t == "train/loss") == [1, 2, 3, 4, 5]
    assert [s for t, s in got if t == "hparams/val_loss"] == [5]
    rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[1]) for r in rows] == [1, 2, 3, 4, 5]
