"""Training with the levers of a policy that drives (``--recipe drive`` and each flag): soft
lateral labels, the speed loss, route commands; a dataset without commands is refused."""

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from ocdrive_env.control import SoftAction
from ocdrive_env.expert.config import command_curvature
from ocdrive_agents.data.collect import Settings, collect
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.drivers import load_agent
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.config import RECIPES, TrainConfig, TrainError, levers_of
from ocdrive_agents.training.objective import Batch, row_losses, soft_labels
from ocdrive_agents.training.train import build_parser, train

pytestmark = pytest.mark.usefixtures("one_thread")
SIZE = (48, 80)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("recipe") / "urban"
    collect(Settings(env_id="OCDrive-Urban-v0", frames=1200, seed=4, episode_s=20.0, image_size=SIZE),
            out, n_workers=2, quiet=True)
    return out


def test_soft_labels_keep_the_speed_and_spread_the_steering(data):
    ds = open_dataset(data)
    rows = ds.get(np.arange(len(ds)), fields=("label", "expert_command"))
    soft = soft_labels(rows["label"], rows["expert_command"]).reshape(-1, 3, 3)
    assert np.allclose(soft.sum(axis=(1, 2)), 1.0)
    lon = soft.sum(axis=1)                                          # the longitudinal marginal is the label's
    assert np.array_equal(lon.argmax(1), rows["label"] % 3) and np.allclose(lon.max(1), 1.0)
    lat = soft.sum(axis=2)
    kappa = np.array([command_curvature(c[1]) for c in rows["expert_command"]])
    expected = (lat[:, 0] - lat[:, 2]) / 5.5
    assert np.allclose(expected, np.clip(kappa, -1 / 5.5, 1 / 5.5), atol=1e-6)
    # a gentle bend, below the discretisation's 25 m threshold: "straight" as a hard label, 1.8 % left soft
    steer = -np.arctan(2.7 / 300.0) / np.radians(35.0)
    gentle = soft_labels(np.array([3]), np.array([[0.5, steer, 0.0]])).reshape(3, 3)
    assert gentle[:, 0] == pytest.approx([5.5 / 300.0, 1 - 5.5 / 300.0, 0.0])
    # with speed-scaled corners the same bend at 28 m/s is most of a (4 m/s^2) turn
    scaled = soft_labels(np.array([3]), np.array([[0.5, steer, 0.0]]), np.array([28.0]), corner_accel=4.0)
    assert scaled.reshape(3, 3)[0, 0] == pytest.approx(784.0 / 4.0 / 300.0)


def test_row_losses_are_cross_entropy_plus_the_weighted_speed_error():
    from ocdrive_agents.policies import PolicyOutput

    torch.manual_seed(0)
    logits = torch.randn(5, 9)
    label = torch.tensor([0, 3, 5, 7, 8])
    one_hot = torch.nn.functional.one_hot(label, 9).float()
    speed = torch.rand(5, 1) * 8
    out = PolicyOutput(logits, None, None, None, None, logits, speed=speed[:, 0] + 1.0)
    b = Batch(None, None, None, speed, label, None, one_hot)
    ce = torch.nn.functional.cross_entropy(logits, label, reduction="none")
    assert torch.allclose(row_losses(out, b._replace(soft=None)), ce)
    assert torch.allclose(row_losses(out, b), ce, atol=1e-6)        # a one-hot soft label is the hard one
    assert torch.allclose(row_losses(out, b, speed_loss=0.5), ce + 0.5 * (1.0 / 10.0) ** 2, atol=1e-6)
    # waiting frames (standing, labelled stop: actions 2, 5, 8) are scaled by wait_weight, others not
    standing = b._replace(speed=torch.tensor([[0.0], [0.0], [0.2], [3.0], [0.1]]), soft=None)
    weighted = row_losses(out, standing, wait_weight=0.25)
    assert torch.allclose(weighted, ce * torch.tensor([1.0, 1.0, 0.25, 1.0, 0.25]))
    # frames labelled left or right (actions 0, 7, 8) are scaled by turn_weight
    turned = row_losses(out, standing, turn_weight=3.0)
    assert torch.allclose(turned, ce * torch.tensor([3.0, 1.0, 1.0, 3.0, 3.0]))


def test_recipe_drive_trains_a_policy_that_reads_commands_and_steers_softly(data, tmp_path):
    cfg = TrainConfig(model="sparse", epochs=1, batch_size=64, **{**RECIPES["drive"], "lateral": "expected"})
    s = train(cfg, data, tmp_path / "drive", progress=False, echo=lambda *a: None)
    model, extra = load_checkpoint(tmp_path / "drive")
    c = model.config
    assert (c.command_mode, c.use_speed, c.speed_head, c.lateral, c.layout) == ("branch", True, True, "expected", (3, 5))
    assert extra["train"]["soft_lateral"] and extra["train"]["speed_loss"] == RECIPES["drive"]["speed_loss"]
    val = s["history"][-1]["val"]
    assert np.isfinite(val["loss"]) and 0.0 <= val["speed_rmse"] < 20.0
    import gymnasium as gym

    env = gym.make("OCDrive-Urban-v0", image_size=SIZE)
    obs, _ = env.reset(seed=1)
    driver = load_agent("sparse", tmp_path / "drive", "urban")
    assert isinstance(driver.act(obs, env.unwrapped), SoftAction)
    env.close()


def test_flags_override_the_recipe():
    args = build_parser().parse_args(["--model", "sparse", "--data", "d", "--out", "o", "--recipe", "drive",
                                      "--no-soft-lateral", "--layout", "2x4", "--command-mode", "input"])
    levers = levers_of(args)
    assert levers == {**RECIPES["drive"], "soft_lateral": False, "layout": (2, 4), "command_mode": "input"}
    args = build_parser().parse_args(["--model", "sparse", "--data", "d", "--out", "o", "--lateral", "hybrid",
                                      "--wait-weight", "0.2"])
    assert levers_of(args) == {"lateral": "hybrid", "wait_weight": 0.2}
    assert TrainConfig(**levers_of(args)).model_config().lateral == "hybrid"
    assert levers_of(build_parser().parse_args(["--model", "sparse", "--data", "d", "--out", "o"])) == {}


def test_the_old_command_flag_and_keyword_still_work_and_warn(capsys):
    """``--command`` is the old name of ``--command-mode`` and ``command=`` of ``command_mode=``
    (the model's command mode, not the route command): both work for now, with a warning."""
    with pytest.warns(DeprecationWarning, match="--command is deprecated"):
        args = build_parser().parse_args(["--model", "sparse", "--data", "d", "--out", "o", "--command", "input"])
    assert levers_of(args) == {"command_mode": "input"} and "warning: --command is deprecated" in capsys.readouterr().err
    with pytest.warns(DeprecationWarning, match="command= is deprecated"):
        cfg = TrainConfig(command="branch")
    assert cfg == TrainConfig(command_mode="branch") and cfg.model_config().command_mode == "branch"
    with pytest.warns(DeprecationWarning, match=r"\.command is deprecated"):
        assert cfg.command == "branch"
    with pytest.raises(TypeError, match="old name"):
        TrainConfig(command="branch", command_mode="none")


def test_a_run_recorded_with_the_old_command_key_resumes(data, tmp_path):
    """A run whose resume state (and checkpoint) recorded the config with ``command`` (before
    ``command_mode``) resumes under the new name, and finishes as the same run."""
    from safetensors.torch import save

    from ocdrive_agents.training.resume import STATE_FILE, _digest, _read
    from ocdrive_agents.training.config import with_legacy

    cfg = TrainConfig(model="sparse", epochs=1, batch_size=64, command_mode="branch")
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, out, progress=False, echo=lambda *a: None, save_every=1, stop_after_steps=2)
    state = out / "resume" / STATE_FILE
    meta, tensors = _read(state)
    doc = json.loads(meta["state"])
    config = doc["settings"]["config"]
    doc["settings"]["config"] = {("command" if k == "command_mode" else k): v for k, v in config.items()}
    meta["state"] = json.dumps(doc)
    meta["sha256"] = _digest(tensors, meta["state"])
    state.write_bytes(save(tensors, metadata=meta))
    assert '"command": "branch"' in meta["state"] and "command_mode" not in meta["state"]
    said = []
    s = train(cfg, data, out, resume=True, progress=False, echo=said.append)
    assert any("resuming" in line for line in said) and s["settings"]["config"]["command_mode"] == "branch"
    assert with_legacy({"command": "input"})["command_mode"] == "input"
    with pytest.raises(TrainError, match="old name"):
        with_legacy({"command": "input", "command_mode": "none"})


def test_a_dataset_without_commands_is_refused_for_a_command_model(data, tmp_path):
    """Strip ``command`` from a copy's shards (a dataset collected before route commands)."""
    import shutil

    import h5py

    old = tmp_path / "old"
    shutil.copytree(data, old)
    for shard in old.glob("shard-*.h5"):
        with h5py.File(shard, "r+") as f:
            for group in f.values():
                if isinstance(group, h5py.Group) and "command" in group:
                    del group["command"]
            if "command" in f:
                del f["command"]
    assert not open_dataset(old).has_commands
    with pytest.raises(TrainError, match="has no command field"):
        train(TrainConfig(model="sparse", epochs=1, command_mode="branch"), old, tmp_path / "run", progress=False,
              echo=lambda *a: None)
    s = train(TrainConfig(model="sparse", epochs=1, batch_size=64), old, tmp_path / "paper", progress=False,
              echo=lambda *a: None)
    assert json.loads((tmp_path / "paper" / "train.json").read_text())["settings"]["config"]["command_mode"] == "none"
    assert s["history"][-1]["val"]["frames"] > 0


def test_key_frames_are_the_stop_go_changes_of_one_episode():
    from ocdrive_agents.training.frames import key_frames

    # labels: 0 left-fast, 2 left-stop, 4 straight-slow, 5 straight-stop (label % 3 == 2 is stop)
    label = np.array([3, 3, 4, 3, 5, 5, 5, 5, 3, 3, 3, 3, 5, 5])
    ep = np.array([0] * 12 + [1] * 2)
    key = key_frames(label, ep, window=1)
    # fast->slow (frame 2) is no key frame; stop at 4 and go at 8 are; the change 11->12 is a new episode
    assert np.flatnonzero(key).tolist() == [3, 4, 5, 7, 8, 9]
    assert not key_frames(label[:4], ep[:4]).any() and key_frames(label[:0], ep[:0]).shape == (0,)


def test_keyframe_repeat_shows_each_training_key_frame_that_many_times(data):
    from ocdrive_agents.training.frames import key_frames, select_frames

    ds = open_dataset(data)
    plain, val, _ = select_frames(ds, TrainConfig())
    more, val3, info = select_frames(ds, TrainConfig(keyframe_repeat=3))
    row_ep = np.repeat(np.arange(len(ds.episodes)), ds.episodes["length"])
    key = key_frames(ds.get(np.arange(len(ds)), fields=("label",))["label"], row_ep)
    counts = np.bincount(more, minlength=len(ds))
    assert np.array_equal(val, val3) and set(more) == set(plain)
    assert info["key_frames"] == int(key[plain].sum()) > 0
    assert (counts[plain] == np.where(key[plain], 3, 1)).all() and len(more) == len(plain) + 2 * info["key_frames"]
    with pytest.raises(TrainError):
        TrainConfig(keyframe_repeat=0)
    assert levers_of(build_parser().parse_args(["--model", "sparse", "--data", "d", "--out", "o",
                                                "--keyframe-repeat", "4"]))["keyframe_repeat"] == 4


def test_training_seeds_share_one_split_unless_told_otherwise(data):
    """The validation episodes and the data_fraction subset follow split_seed (0), not seed, so
    training seeds differ only in the weights and the batch order; split_seed=None is how runs
    before the field split (by their seed), which a recorded config without it still means."""
    from ocdrive_agents.training.config import with_legacy
    from ocdrive_agents.training.frames import select_frames
    from ocdrive_agents.training.train import _config

    ds = open_dataset(data)
    fixed = [select_frames(ds, TrainConfig(seed=s, data_fraction=0.5))[:2] for s in range(6)]
    assert all(np.array_equal(t, fixed[0][0]) and np.array_equal(v, fixed[0][1]) for t, v in fixed)
    assert len(fixed[0][1]) > 0 and len(fixed[0][0]) > 0
    old = [select_frames(ds, TrainConfig(seed=s, split_seed=None, data_fraction=0.5))[:2] for s in range(6)]
    assert np.array_equal(old[0][0], fixed[0][0])                      # seed 0 split as split seed 0 does
    assert any(not np.array_equal(t, old[0][0]) for t, _ in old[1:])   # other seeds moved the split
    moved = select_frames(ds, TrainConfig(seed=0, split_seed=3, data_fraction=0.5))[0]
    assert np.array_equal(moved, old[3][0])
    recorded = {k: v for k, v in asdict(TrainConfig(seed=2)).items() if k != "split_seed"}
    assert TrainConfig(**with_legacy(recorded)).data_seed == 2
    args = ["--model", "sparse", "--data", "d", "--out", "o"]
    assert _config(build_parser().parse_args(args)).split_seed == 0
    assert _config(build_parser().parse_args(args + ["--split-seed", "seed", "--seed", "4"])).data_seed == 4
    with pytest.raises(TrainError):
        TrainConfig(split_seed=-1)
