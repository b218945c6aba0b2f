"""Behavioural cloning on a small real dataset: every model learns, runs resume exactly,
checkpoints reload, bad input is one clear line."""

import json

import numpy as np
import pytest
import torch

from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.policies import MODEL_NAMES, load_checkpoint
from ocdrive_agents.training.train import InMemoryFrames, TrainConfig, TrainError, evaluate, main, select_frames, train


@pytest.fixture(scope="module")
def data(collect_urban):
    return collect_urban("bc", frames=2400, seed=3, episode_s=20.0)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_every_model_learns_well_below_chance(data, tmp_path, model):
    cfg = TrainConfig(model=model, epochs=4, batch_size=64, val_fraction=0.2, seed=0)
    s = train(cfg, data, tmp_path / model, progress=False, echo=lambda *a: None)
    val = s["history"][-1]["val"]
    chance = s["chance_loss"]
    # held-out episodes: far below uniform guessing (log 9), and not worse than guessing the
    # training label frequencies by more than a little (2000 frames are few to generalise from)
    assert val["loss"] < 0.65 * chance["uniform"], (model, val, chance)
    assert val["loss"] < 1.15 * chance["label_prior"], (model, val, chance)
    # the training frames: clearly learned from the images, beyond the label frequencies
    ds = open_dataset(data)
    tr, _, _ = select_frames(ds, cfg)
    fitted, _ = load_checkpoint(tmp_path / model)
    seen = evaluate(fitted, InMemoryFrames(ds, tr, "gt"))
    assert seen["loss"] < 0.75 * chance["label_prior"], (model, seen["loss"], chance)
    assert s["history"][-1]["step"] == 4 * int(np.ceil(s["split"]["train_frames"] / 64))
    assert s["history"][0]["val"]["frames"] == val["frames"] == s["split"]["val_frames"] > 0


def test_checkpoint_reloads_to_the_same_validation_loss(data, tmp_path):
    cfg = TrainConfig(model="sparse", epochs=1, batch_size=64)
    s = train(cfg, data, tmp_path / "r", progress=False, echo=lambda *a: None, log_every=5)
    model, extra = load_checkpoint(tmp_path / "r")
    assert extra["epoch"] == 1 and extra["train"]["model"] == "sparse"
    ds = open_dataset(data)
    _, val, _ = select_frames(ds, cfg)
    again = evaluate(model, InMemoryFrames(ds, val, "gt"))
    assert again["loss"] == pytest.approx(s["history"][-1]["val"]["loss"], rel=1e-5)
    rows = (tmp_path / "r" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,step,split,loss,accuracy,acc_left-fast")
    assert any(",val," in r for r in rows[1:])
    assert list((tmp_path / "r" / "tb").glob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "r" / "tb")).Reload()
    assert {"lr", "train/loss", "val/loss", "hparams/val_loss"} <= set(acc.Tags()["scalars"])
    assert acc.Scalars("hparams/val_loss")[0].value == pytest.approx(s["history"][-1]["val"]["loss"], rel=1e-6)
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    (events,) = (tmp_path / "r" / "tb").glob("events.out.tfevents.*")       # one run, one file
    plugins = {v.metadata.plugin_data.plugin_name for e in EventFileLoader(str(events)).Load()
               if e.HasField("summary") for v in e.summary.value}
    assert "hparams" in plugins                       # TensorBoard's HParams tab has the run
    summary = json.loads((tmp_path / "r" / "train.json").read_text())
    assert summary["split"]["train_frames"] == s["split"]["train_frames"]


def test_interrupted_run_resumes_to_the_same_weights(data, tmp_path):
    cfg = TrainConfig(model="dense", epochs=2, batch_size=64)
    quiet = dict(progress=False, echo=lambda *a: None, save_every=5)
    full = train(cfg, data, tmp_path / "full", **quiet)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, tmp_path / "cut", stop_after_steps=23, **quiet)
    with pytest.raises(TrainError, match="already holds a run"):
        train(cfg, data, tmp_path / "cut", **quiet)
    resumed = train(cfg, data, tmp_path / "cut", resume=True, **quiet)
    assert resumed["history"][-1]["step"] == full["history"][-1]["step"]
    # the log rows after the last save (step 20) were dropped on resume: each step once, as uninterrupted
    rows = [(tmp_path / r / "metrics.csv").read_text().splitlines() for r in ("full", "cut")]
    assert [r.split(",")[:-2] for r in rows[0]] == [r.split(",")[:-2] for r in rows[1]]
    a, _ = load_checkpoint(tmp_path / "full")
    b, _ = load_checkpoint(tmp_path / "cut")
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(va, vb), k
    # other settings than the run was started with: refused, nothing lost
    with pytest.raises(TrainError, match="other settings"):
        train(TrainConfig(model="dense", epochs=2, batch_size=64, lr=1e-4), data, tmp_path / "cut",
              resume=True, **quiet)


def test_parallel_read_gives_the_same_frames(data):
    ds = open_dataset(data)
    idx = np.random.default_rng(0).permutation(len(ds))[:700]
    a = InMemoryFrames(ds, idx, "noisy", readers=1)
    b = InMemoryFrames(ds, idx, "noisy", readers=2, min_parallel_rows=1)
    ref = ds.get(idx, fields=("image", "noisy_boxes", "label"))
    for k in a.arrays:
        assert np.array_equal(a.arrays[k], b.arrays[k]), k
    assert np.array_equal(b.arrays["image"], ref["image"]) and np.array_equal(b.arrays["label"], ref["label"])


def test_config_refuses_bad_values_in_one_line():
    for bad in (dict(epochs=0), dict(epochs=True), dict(batch_size=2.5), dict(lr=float("nan")), dict(lr=0.0),
                dict(weight_decay=-1.0), dict(val_fraction=1.0), dict(data_fraction=0.0), dict(boxes="both"),
                dict(k=0), dict(target="future")):
        with pytest.raises(TrainError) as info:
            TrainConfig(model="sparse", **bad)
        assert "\n" not in str(info.value)


def test_data_fraction_uses_whole_episodes_and_keeps_validation(data):
    ds = open_dataset(data)
    tr, va, info = select_frames(ds, TrainConfig(model="baseline"))
    tr2, va2, info2 = select_frames(ds, TrainConfig(model="baseline", data_fraction=0.3))
    assert np.array_equal(va, va2)
    assert set(tr2) < set(tr) and info2["train_episodes"] == int(np.ceil(0.3 * info["train_episodes"]))
    ep = ds.column("episode")
    for e in np.unique(ep[tr2]):                     # every chosen episode is there whole (less flagged frames)
        assert np.array_equal(tr2[ep[tr2] == e], tr[ep[tr] == e])
    assert not set(ep[tr]) & set(ep[va])
    assert not ds.flagged()[tr].any()


def test_cli_bad_input_is_one_line(data, tmp_path, capsys):
    def run(*args):
        rc = main(list(args))
        err = capsys.readouterr().err.strip().splitlines()
        return rc, err

    rc, err = run("--model", "transformer", "--data", str(data), "--out", str(tmp_path / "x"))
    assert rc == 2 and len(err) == 1 and "unknown model 'transformer'" in err[0] and "sparse" in err[0]
    rc, err = run("--model", "sparse", "--data", str(data), "--out", str(tmp_path / "x"), "--data-fraction", "0")
    assert rc == 2 and len(err) == 1 and "--data-fraction" in err[0] and "(0, 1]" in err[0]
    for flags, needle in ((["--val-fraction", "1"], "val_fraction"), (["--k", "40"], "k=40"),
                          (["--seed", "-1"], "--seed"), (["--epochs", "0"], "--epochs"), (["--lr", "0"], "--lr")):
        rc, err = run("--model", "sparse", "--data", str(data), "--out", str(tmp_path / "x"), *flags)
        assert rc == 2 and len(err) == 1 and needle in err[0], (flags, err)
    rc, err = run("--model", "sparse", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x"))
    assert rc == 1 and len(err) == 1 and err[0].startswith("error:")
    bad = tmp_path / "other-schema"
    bad.mkdir()
    for f in data.iterdir():
        (bad / f.name).symlink_to(f)
    (bad / "manifest.json").unlink()
    m = json.loads((data / "manifest.json").read_text())
    m["schema_version"] = 99
    (bad / "manifest.json").write_text(json.dumps(m))
    rc, err = run("--model", "sparse", "--data", str(bad), "--out", str(tmp_path / "y"))
    assert rc == 1 and len(err) == 1 and "schema" in err[0]
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
