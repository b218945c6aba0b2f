"""Depth in the backbone's pretraining (``collect`` records it, ``train --depth-weight W``): the
collection holds each frame's depth, a run with a depth head trains and scores it, resume refuses
another depth weight, an old collection without depth still serves class-only training and is a
one-line error when depth is asked of it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ocdrive_agents.pretrain.cli import main
from ocdrive_agents.pretrain.data import LabelSettings, collect_labelled, load_labelled
from ocdrive_agents.pretrain.train import PretrainConfig, SegmentationNet, _without_epochs, export, pretrain
from ocdrive_agents.training.config import TrainError
from ocdrive_env.sensors.depth import DEPTH_FAR_M
from ocdrive_env.sensors.labels import SKY

pytestmark = pytest.mark.usefixtures("one_thread")
CFG = PretrainConfig(epochs=1, batch_size=4, val_fraction=0.5, depth_weight=0.5)
quiet = {"echo": lambda *a: None}


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """Two short urban episodes of 3 labelled frames each, with depth."""
    out = tmp_path_factory.mktemp("labelled-depth") / "urban"
    assert collect_labelled(LabelSettings(frames=6, episode_frames=3, every=1, seed=5), out, **quiet) == 6
    return out


@pytest.fixture
def old(labelled, tmp_path):
    """The same collection as one made before depth was recorded (no depth field, manifest without fields)."""
    out = tmp_path / "old"
    out.mkdir()
    man = json.loads((labelled / "manifest.json").read_text())
    for key in ("fields", "depth_far_m"):
        man.pop(key)
    (out / "manifest.json").write_text(json.dumps(man))
    for f in sorted(labelled.glob("episode-*.npz")):
        with np.load(f) as z:
            np.savez_compressed(out / f.name, image=z["image"], labels=z["labels"])
    return out


def test_the_collection_records_each_frames_depth(labelled):
    images, labels, episode, depth = load_labelled([labelled], depth=True)
    assert depth.shape == labels.shape == (6, 96, 160) and depth.dtype == np.float16
    assert len(load_labelled([labelled])) == 3                        # class-only loading as it was
    assert (depth[labels == SKY] == DEPTH_FAR_M).all()
    assert 0.3 <= depth.min() and depth.max() <= DEPTH_FAR_M and (depth < 20).mean() > 0.2
    assert json.loads((labelled / "manifest.json").read_text())["fields"] == ["image", "labels", "depth"]


def test_training_with_a_depth_weight_scores_depth_and_resume_refuses_another(labelled, tmp_path):
    doc = pretrain(CFG, [labelled], tmp_path / "run", **quiet)
    row = doc["history"][-1]
    assert row["train_depth_loss"] > 0 and doc["targets"] == ["classes", "depth"]
    d = row["val"]["depth"]
    assert d["abs_rel"] > 0 and 0.0 <= d["delta1"] <= 1.0 and d["pixels"] > 0
    net = SegmentationNet(depth=True)
    logits, log_depth = net(torch.zeros(2, 96, 160, 3, dtype=torch.uint8))
    assert logits.shape == (2, 13, 96, 160) and log_depth.shape == (2, 96, 160)
    with pytest.raises(TrainError, match="depth_weight"):
        pretrain(PretrainConfig(**{**CFG.__dict__, "epochs": 2, "depth_weight": 1.0}), [labelled], tmp_path / "run",
                 resume=True, **quiet)
    to = export(tmp_path / "run", "the command", tmp_path / "bb" / "backbone.safetensors")
    info = json.loads(to.with_suffix(".json").read_text())
    assert info["targets"] == ["classes", "depth"] and "abs_rel" in info["held_out"]["depth"]
    assert info["config"]["depth_weight"] == 0.5


def test_class_only_runs_are_as_before_and_old_runs_resume_as_class_only(labelled, tmp_path):
    torch.manual_seed(0)
    plain = SegmentationNet()
    torch.manual_seed(0)
    with_depth = SegmentationNet(depth=True)
    assert plain.depth_head is None and not any(k.startswith("depth_head") for k in plain.state_dict())
    assert all(torch.equal(v, with_depth.state_dict()[k]) for k, v in plain.state_dict().items())
    cfg = PretrainConfig(epochs=1, batch_size=4, val_fraction=0.5)
    doc = pretrain(cfg, [labelled], tmp_path / "a", **quiet)
    assert doc["targets"] == ["classes"] and "depth" not in doc["history"][-1]["val"]
    # a run started before depth_weight existed (its saved settings lack the key) resumes as class-only
    new = doc["settings"]
    legacy = dict(new, config={k: v for k, v in new["config"].items() if k != "depth_weight"})
    assert _without_epochs(legacy) == _without_epochs(new)
    with_w = dict(new, config=dict(new["config"], depth_weight=0.5))
    assert _without_epochs(legacy) != _without_epochs(with_w)

def test_an_old_collection_without_depth_serves_classes_and_refuses_depth_in_one_line(old, tmp_path, capsys):
    assert len(load_labelled([old])[0]) == 6
    with pytest.raises(TrainError, match="has no depth"):
        load_labelled([old], depth=True)
    rc = main(["-q", "train", "--data", str(old), "--out", str(tmp_path / "r"), "--epochs", "1", "--batch-size", "4",
               "--val-fraction", "0.5", "--depth-weight", "0.5"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "has no depth" in err and "--depth-weight 0" in err
    with pytest.raises(TrainError, match="before depth was recorded"):
        collect_labelled(LabelSettings(frames=6, episode_frames=3, every=1, seed=5), old, **quiet)
