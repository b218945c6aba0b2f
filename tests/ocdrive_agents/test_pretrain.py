"""Pretraining the backbone (``python -m ocdrive_agents.pretrain``) and starting every model from it
(``--backbone-init pretrained``): labelled frames, a resumed run reaching the same weights, the
exported weights in every model's backbone, damaged weights refused in one line, old runs' configs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import ModelError
from ocdrive_agents.policies import pretrained as shipped
from ocdrive_agents.policies.pretrained import load_pretrained_backbone, read_backbone
from ocdrive_agents.pretrain.cli import main
from ocdrive_agents.pretrain.data import LabelSettings, collect_labelled, load_labelled
from ocdrive_agents.pretrain.train import PretrainConfig, export, pretrain
from ocdrive_agents.training.config import RECIPES, TrainConfig, TrainError, levers_of, with_legacy
from ocdrive_agents.training.resume import settings_differences
from ocdrive_agents.training.train import _build_model, build_parser
from ocdrive_env.sensors.labels import N_CLASSES

pytestmark = pytest.mark.usefixtures("one_thread")
CFG = PretrainConfig(epochs=2, batch_size=4, val_fraction=0.5)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """Two short urban episodes of 4 labelled frames each."""
    out = tmp_path_factory.mktemp("labelled") / "urban"
    assert collect_labelled(LabelSettings(frames=8, episode_frames=4, every=1, seed=5), out, echo=lambda *a: None) == 8
    return out


def test_collection_holds_images_and_labels_and_goes_on(labelled):
    images, labels, episode = load_labelled([labelled])
    assert images.shape == (8, 96, 160, 3) and labels.shape == (8, 96, 160) and labels.max() < N_CLASSES
    assert episode.tolist() == [0] * 4 + [1] * 4
    (labelled / "episode-00001.npz").rename(labelled / "aside.npz")           # as if cut off after episode 1
    try:
        assert collect_labelled(LabelSettings(frames=8, episode_frames=4, every=1, seed=5), labelled,
                                echo=lambda *a: None) == 8
        again = load_labelled([labelled])[1]
        np.testing.assert_array_equal(again, labels)                         # seeded: the same frames again
    finally:
        (labelled / "aside.npz").unlink()
    with pytest.raises(TrainError, match="other settings"):
        collect_labelled(LabelSettings(frames=8, episode_frames=4, every=2, seed=5), labelled)


def test_resumed_pretraining_reaches_the_same_weights(labelled, tmp_path):
    straight = pretrain(CFG, [labelled], tmp_path / "a", echo=lambda *a: None)
    with pytest.raises(KeyboardInterrupt):
        pretrain(CFG, [labelled], tmp_path / "b", echo=lambda *a: None, stop_after_epochs=1)
    resumed = pretrain(CFG, [labelled], tmp_path / "b", resume=True, echo=lambda *a: None)
    a, b = load_file(str(tmp_path / "a" / "net.safetensors")), load_file(str(tmp_path / "b" / "net.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["train_loss"] for h in straight["history"]] == [h["train_loss"] for h in resumed["history"]]
    assert 0.0 <= straight["history"][-1]["val"]["pixel_accuracy"] <= 1.0
    with pytest.raises(TrainError, match="not empty"):
        pretrain(CFG, [labelled], tmp_path / "a", echo=lambda *a: None)
    # a run of 1 epoch resumed with --epochs 2 is the straight 2-epoch run (the epochs say where to stop)
    pretrain(PretrainConfig(**{**CFG.__dict__, "epochs": 1}), [labelled], tmp_path / "c", echo=lambda *a: None)
    pretrain(CFG, [labelled], tmp_path / "c", resume=True, echo=lambda *a: None)
    c = load_file(str(tmp_path / "c" / "net.safetensors"))
    assert all(torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(TrainError, match="other settings"):
        pretrain(PretrainConfig(**{**CFG.__dict__, "epochs": 3, "lr": 1e-3}), [labelled], tmp_path / "c", resume=True)


def test_exported_weights_go_into_every_models_backbone(labelled, tmp_path):
    pretrain(CFG, [labelled], tmp_path / "run", echo=lambda *a: None)
    to = export(tmp_path / "run", "the command", tmp_path / "bb" / "backbone.safetensors")
    info = json.loads((tmp_path / "bb" / "backbone.json").read_text())
    assert info["command_line"] == "the command" and info["collections"][0].startswith("python -m ocdrive_agents.pretrain")
    want = read_backbone(to)
    net = load_file(str(tmp_path / "run" / "net.safetensors"))
    assert all(torch.equal(want[k], net[f"backbone.{k}"]) for k in want)
    for name in MODEL_NAMES:
        model, _ = _build_model(TrainConfig(model=name), None, None, "cpu")
        load_pretrained_backbone(model, to)
        got = model.backbone.state_dict()
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in got), name


def test_backbone_init_pretrained_loads_the_shipped_weights_into_every_model():
    want = read_backbone()                                                    # the package's file
    for name in MODEL_NAMES:
        torch.manual_seed(0)
        model, _ = _build_model(TrainConfig(model=name, backbone_init="pretrained"), None, None, "cpu")
        torch.manual_seed(0)
        scratch, _ = _build_model(TrainConfig(model=name), None, None, "cpu")
        got = model.backbone.state_dict()
        assert all(torch.equal(got[k], want[k]) for k in want), name
        assert not torch.equal(scratch.backbone.state_dict()["net.0.weight"], want["net.0.weight"])
        heads = {k: v for k, v in model.state_dict().items() if not k.startswith("backbone.")}
        s_heads = scratch.state_dict()
        assert all(torch.equal(v, s_heads[k]) for k, v in heads.items()), name    # only the backbone differs


def test_missing_or_damaged_weights_are_one_line_errors(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "backbone.safetensors"
    bad.write_bytes(shipped.BACKBONE_FILE.read_bytes())
    (tmp_path / "backbone.json").write_text(shipped.INFO_FILE.read_text())
    read_backbone(bad)
    blob = bytearray(bad.read_bytes())
    blob[-3] ^= 1
    bad.write_bytes(bytes(blob))
    with pytest.raises(ModelError, match="damaged"):
        read_backbone(bad)
    with pytest.raises(ModelError, match="missing"):
        read_backbone(tmp_path / "nothing.safetensors")
    monkeypatch.setattr(shipped, "BACKBONE_FILE", bad)
    with pytest.raises(TrainError, match="damaged") as err:
        _build_model(TrainConfig(model="sparse", backbone_init="pretrained"), None, None, "cpu")
    assert "\n" not in str(err.value)
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_option_in_the_config_the_recipes_and_old_runs():
    assert TrainConfig().backbone_init == "scratch"
    with pytest.raises(TrainError, match="backbone_init"):
        TrainConfig(backbone_init="imagenet")
    assert RECIPES["drive-pretrained"] == {**RECIPES["drive"], "backbone_init": "pretrained"}
    parse = build_parser().parse_args
    base = ["--model", "sparse", "--data", "d", "--out", "o"]
    assert levers_of(parse(base + ["--recipe", "drive"])).get("backbone_init", "scratch") == "scratch"
    assert levers_of(parse(base + ["--recipe", "drive-pretrained"]))["backbone_init"] == "pretrained"
    assert levers_of(parse(base + ["--recipe", "drive-pretrained", "--backbone-init", "scratch"]))["backbone_init"] \
        == "scratch"
    from dataclasses import asdict
    old = {k: v for k, v in json.loads(json.dumps(asdict(TrainConfig()))).items() if k != "backbone_init"}
    assert settings_differences(with_legacy(old), json.loads(json.dumps(asdict(TrainConfig())))) == []
