"""DAgger on the learned detector's boxes (``--boxes detector``): the learner drives on them, every
round records them as labelling writes them (the same columns, bit for bit, the same stamp),
training on the aggregate reads them; unlabelled or otherwise-labelled round-0 data and a resume
against other detector weights are refused in one line."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from ocdrive_agents.dagger import DaggerConfig, DaggerError, main, run_dagger
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.drivers import PolicyDriver
from ocdrive_agents.perception.label import DETECTOR_FIELDS, STAMP, detector_columns, label, shard_stamp
from ocdrive_agents.policies import load_checkpoint
from ocdrive_env.sensors.learned_detector import LearnedDetector
from ocdrive_env.spec import MAX_BOXES

pytestmark = pytest.mark.usefixtures("one_thread")

QUIET = dict(progress=False, echo=lambda *a: None)
RUN = ["--model", "sparse", "--env", "OCDrive-Urban-v0", "--rounds", "1", "--frames-per-round", "240",
       "--round0-frames", "240", "--episode-s", "10", "--image-size", "96x160", "--epochs", "1", "--eval-rollouts", "0",
       "--boxes", "detector", "--workers", "1", "--quiet"]
"""A tiny run on the detector's boxes: round 0 collected (and labelled) here, one round driven by the learner alone."""


def _main(argv):
    out, err = io.StringIO(), io.StringIO()
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        torch.set_num_threads(n)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def digest():
    from ocdrive_agents.dagger.rounds import detector_digest

    return detector_digest()


@pytest.fixture(scope="module")
def detector_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dagger-det") / "run"
    rc, printed, err = _main([*RUN, "--out", str(out)])
    assert rc == 0, err
    return out, printed


@pytest.fixture(scope="module")
def expert(collect_urban):
    """240 expert frames (2 episodes of 10 s), never labelled."""
    return collect_urban("dagger-det-expert", frames=240, seed=5, episode_s=10.0, workers=1)


@pytest.fixture(scope="module")
def labelled(expert, tmp_path_factory):
    """A copy of ``expert`` labelled with the shipped detector."""
    out = tmp_path_factory.mktemp("dagger-det-labelled") / "urban"
    shutil.copytree(expert, out)
    assert label(str(out), None) == (2, 0)
    return out


def test_a_detector_run_records_the_boxes_the_learner_drove_on_and_trains_on_them(detector_run, digest):
    out, printed = detector_run
    assert [line.split(":")[0] for line in printed.splitlines() if line.startswith("round ")] == ["round 0", "round 1"]
    doc = json.loads((out / "dagger.json").read_text())
    assert doc["complete"] and doc["settings"]["boxes"] == "detector"
    assert doc["settings"]["detector_weights_sha256"] == digest and "--boxes detector" in doc["command_line"]
    assert doc["round0"]["source"]["labelled"].startswith("python -m ocdrive_agents.perception.label --data ")
    assert not (out / "expert-data").exists()

    ds = open_dataset(out / "data")
    for name, (dtype, shape) in DETECTOR_FIELDS.items():       # the labelled datasets' columns
        assert ds.field_info[name] == (np.dtype(dtype), tuple(MAX_BOXES if d == "K" else d for d in shape)), name
    assert np.bincount(ds.column("round")).tolist() == [240, 240]
    # every shard, round 0 labelled here and round 1 recorded while driving, is what labelling gives
    detector = LearnedDetector()
    for entry in ds.manifest["shards"]:
        path = out / "data" / entry["file"]
        assert shard_stamp(path) == digest, entry
        with h5py.File(path, "r", locking=False) as f:
            fr = {k: f["frames"][k][()] for k in f["frames"]}
        want = detector_columns(detector, fr["image"], fr["gt_boxes"], fr["gt_box_class"], fr["gt_relevant"])
        assert want.keys() == DETECTOR_FIELDS.keys()
        for name, value in want.items():
            assert fr[name].dtype == value.dtype and np.array_equal(fr[name], value), (entry["file"], name)
    rows = ds.get(np.arange(len(ds)), ["detector_box_mask", "detector_relevant", "gt_relevant", "expert_acted",
                                      "round"])
    assert rows["detector_box_mask"].any() and rows["detector_relevant"].any()   # the relevance matched for real
    assert not rows["expert_acted"][rows["round"] == 1].any()                    # beta_1 = 0: the learner drove

    # the learner (round 0's model) acted on the detector's boxes recorded in each frame
    learner = PolicyDriver(load_checkpoint(out / "round-0")[0])
    assert learner.model.config.lateral == "argmax" and learner.model.config.corner_accel == 0
    idx = np.flatnonzero(ds.column("round") == 1)[::7]
    got = ds.get(idx, ["image", "detector_boxes", "detector_box_mask", "speed", "command", "learner_action"])
    for i in range(len(idx)):
        obs = {"image": got["image"][i], "boxes": got["detector_boxes"][i], "box_mask": got["detector_box_mask"][i],
               "speed": np.array([got["speed"][i]], np.float32), "command": np.array([got["command"][i]], np.uint8)}
        assert learner.act(obs, None) == got["learner_action"][i], idx[i]

    # round 1 trained on the aggregate's detector boxes
    train1 = json.loads((out / "round-1" / "train.json").read_text())
    assert train1["settings"]["config"]["boxes"] == "detector" and train1["settings"]["dataset_frames"] == 480
    assert np.isfinite(doc["rounds"][1]["val_loss"])


def test_resume_checks_the_detector_weights(detector_run, tmp_path):
    src, _ = detector_run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    rc, printed, err = _main([*RUN, "--out", str(out), "--resume"])
    assert rc == 0 and "DAgger finished: 2 rounds" in printed, err          # a finished run: nothing to do
    doc = json.loads((out / "dagger.json").read_text())
    doc["settings"]["detector_weights_sha256"] = "0" * 64                   # started with other weights
    (out / "dagger.json").write_text(json.dumps(doc))
    rc, _, err = _main([*RUN, "--out", str(out), "--resume"])
    assert rc == 1 and err.count("\n") == 1 and "the learned detector's weights (SHA-256) '0000" in err, err


def test_data_without_the_detector_columns_is_refused_in_one_line(expert, tmp_path):
    out = tmp_path / "run"
    rc, _, err = _main([*RUN, "--image-size", "48x80", "--data", str(expert), "--out", str(out)])
    assert rc == 1 and err.count("\n") == 1, err
    assert f"label it first with python -m ocdrive_agents.perception.label --data {expert}" in err
    assert not out.exists()


def test_data_labelled_with_other_weights_is_refused(labelled, tmp_path):
    data = tmp_path / "urban"
    shutil.copytree(labelled, data)
    with h5py.File(sorted(data.glob("shard-*.h5"))[1], "a") as f:
        f.attrs[STAMP] = "f" * 64
    for boxes in ("detector", "gt"):        # a gt run would record the env's detector next to them too
        cfg = DaggerConfig(rounds=1, frames_per_round=120, episode_s=10.0, image_size=(48, 80), epochs=1,
                           eval_rollouts=0, workers=1, boxes=boxes)
        with pytest.raises(DaggerError, match="labelled with other detector weights .SHA-256 ffffffffffff") as exc:
            run_dagger(cfg, tmp_path / "run", data=data, **QUIET)
        assert f"label it again with python -m ocdrive_agents.perception.label --data {data}" in str(exc.value)
        assert not (tmp_path / "run").exists()


def test_a_gt_run_on_labelled_data_records_the_detector_in_every_round(labelled, digest, tmp_path):
    """Every shard of a dataset has the same fields: round 0 copied from a labelled dataset has the
    detector's columns, so the rounds record them too (stamped), and the aggregate opens."""
    cfg = DaggerConfig(rounds=1, frames_per_round=120, episode_s=10.0, image_size=(48, 80), epochs=1,
                       eval_rollouts=0, workers=1, seed=2)
    out = tmp_path / "run"
    doc = run_dagger(cfg, out, data=labelled, **QUIET)
    assert doc["settings"]["detector_weights_sha256"] is None             # the learner drove on gt boxes
    ds = open_dataset(out / "data")
    assert set(DETECTOR_FIELDS) <= set(ds.field_info) and np.bincount(ds.column("round")).tolist() == [240, 120]
    shards = [out / "data" / e["file"] for e in ds.manifest["shards"]]
    ds.close()
    assert [shard_stamp(p) for p in shards] == [digest] * len(shards)
    with h5py.File(shards[-1], "a") as f:                                  # a round recorded by other weights
        f.attrs[STAMP] = "e" * 64
    with pytest.raises(DaggerError, match="other weights .SHA-256 eeeeeeeeeeee. than the env's detector now"):
        run_dagger(cfg, out, data=labelled, resume=True, **QUIET)
