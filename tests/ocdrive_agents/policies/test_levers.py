"""The levers of a policy that drives: route-command branches and input, the speed head, the
layout grid, soft lateral control; and that every lever off is the paper's policy, unchanged."""

import json

import numpy as np
import pytest
import torch

from ocdrive_env.control import (LEFT, RIGHT, STOP, STRAIGHT, FAST, PIDController, SoftAction, action_index,
                                 corner_curvature, lateral_distribution, soft_action)
from ocdrive_agents.drivers import SHIPPED, PolicyDriver
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import ModelConfig, ModelError, build_model, load_checkpoint, synthetic_batch
from ocdrive_agents.policies.config import N_COMMANDS

pytestmark = pytest.mark.usefixtures("one_thread")
SIZE = (48, 80)


def _batch(n=4, seed=0):
    d = synthetic_batch(n, SIZE, generator=torch.Generator().manual_seed(seed))
    return d["image"], d["boxes"], d["box_mask"], d["speed"]


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_branches_pick_the_commanded_head(name):
    torch.manual_seed(0)
    model = build_model(name, image_size=SIZE, command_mode="branch").eval()
    image, boxes, mask, speed = _batch()
    with torch.no_grad():
        x = model.features(image, boxes, mask, speed)           # a branched model's features do not hold the command
        every = model.action_head(x).view(4, N_COMMANDS, 9)
        for c in range(N_COMMANDS):
            out = model(image, boxes, mask, speed, command=torch.full((4, 1), c, dtype=torch.uint8))
            assert torch.allclose(out.logits, every[:, c]), (name, c)
        mixed = model(image, boxes, mask, speed, command=torch.tensor([0, 1, 2, 3])).logits
    assert torch.allclose(mixed, every[torch.arange(4), torch.arange(4)])
    assert not torch.allclose(every[:, 1], every[:, 3])          # the branches are different heads


def test_command_input_is_a_one_hot_of_the_final_layer():
    torch.manual_seed(0)
    model = build_model("sparse", image_size=SIZE, command_mode="input").eval()
    image, boxes, mask, speed = _batch()
    with torch.no_grad():
        x = model.features(image, boxes, mask, speed, command=torch.tensor([0, 1, 2, 3]))
    assert x.shape[1] == model.feature_size and torch.equal(x[:, -N_COMMANDS:], torch.eye(N_COMMANDS))


def test_a_command_model_without_a_command_is_one_clear_error():
    model = build_model("baseline", image_size=SIZE, command_mode="branch")
    with pytest.raises(ModelError, match="pass command"):
        model(*_batch())
    with pytest.raises(ModelError, match="command_mode="):
        ModelConfig("sparse", command_mode="sideways")
    with pytest.raises(ModelError, match="layout="):
        ModelConfig("sparse", layout=(3, 99))


def test_the_speed_head_reads_the_image_features_only():
    torch.manual_seed(0)
    model = build_model("sparse", image_size=SIZE, use_speed=True, speed_head=True).eval()
    image, boxes, mask, speed = _batch()
    with torch.no_grad():
        a = model(image, boxes, mask, speed)
        b = model(image, boxes, mask, speed + 5.0)
    assert a.speed.shape == (4,)
    assert torch.equal(a.speed, b.speed)                          # never the speed input
    assert not torch.allclose(a.logits, b.logits)                 # which the action head does read
    assert build_model("sparse", image_size=SIZE)(image, boxes, mask).speed is None


def test_the_layout_grid_sees_where_things_are():
    torch.manual_seed(0)
    model = build_model("baseline", image_size=SIZE, layout=(3, 5), layout_dim=16).eval()
    assert model.feature_size == model.backbone.out_channels + 16
    image = torch.zeros(2, *SIZE, 3, dtype=torch.uint8)
    image[0, :, :16] = 255                                        # the same white block, left ...
    image[1, :, -16:] = 255                                       # ... and right
    with torch.no_grad():
        x = model.features(image)
    C = model.backbone.out_channels
    layout = x[:, C:]
    assert not torch.allclose(layout[0], layout[1], atol=1e-4)


def test_every_lever_off_is_the_paper_policy():
    """Defaults build the same modules and weights as before the levers (a seed gives the same
    net), and the shipped checkpoints (trained with the drive recipe; the older ones recorded
    before command_mode had its name) load and act on an observation with its route command."""
    config = ModelConfig("sparse")
    assert (config.command_mode, config.speed_head, config.layout, config.lateral) == ("none", False, (0, 0), "argmax")
    torch.manual_seed(0)
    model = build_model("sparse")
    assert model.layout_proj is None and model.speed_out is None and model.action_head.out_features == 9
    shipped = sorted(p for p in SHIPPED.iterdir() if (p / "config.json").exists())
    assert len(shipped) >= 24
    for path in shipped:
        text = (path / "config.json").read_text()                # the -noisy ones written before command_mode
        assert '"command": "branch"' in text or '"command_mode": "branch"' in text, path
        net, meta = load_checkpoint(path)
        assert meta["train"]["command_mode"] == "branch" and "command" not in meta["train"], path
        assert net.config.command_mode == "branch" and net.config.lateral == "argmax" and net.config.use_speed
    h, w = net.config.image_size
    out = net(torch.zeros(1, h, w, 3, dtype=torch.uint8), torch.zeros(1, 32, 4), torch.zeros(1, 32, dtype=torch.bool),
              speed=torch.zeros(1), command=torch.tensor([2]))
    assert out.logits.shape == (1, 9) and torch.isfinite(out.logits).all()


# ------------------------------------------------------------------------------ the old name of command_mode
def test_configs_recorded_with_the_old_command_key_read_as_command_mode(tmp_path):
    """``command`` was the command mode's name (it is not the route command): a recorded config
    (a checkpoint's config.json, its run's TrainConfig, an exported file's metadata) with it reads
    as ``command_mode``, silently; a dict with both is refused."""
    from ocdrive_agents.policies import save_checkpoint
    from ocdrive_agents.policies.export import read_names

    assert ModelConfig.from_dict({"name": "sparse", "command": "input"}) == ModelConfig("sparse", command_mode="input")
    with pytest.raises(ModelError, match="old name"):
        ModelConfig.from_dict({"name": "sparse", "command": "input", "command_mode": "none"})
    model = build_model("sparse", image_size=SIZE, command_mode="branch")
    save_checkpoint(tmp_path / "ck", model, extra={"train": {"model": "sparse", "command_mode": "branch"}})
    path = tmp_path / "ck" / "config.json"
    path.write_text(path.read_text().replace('"command_mode"', '"command"'))   # as written before the rename
    assert '"command_mode"' not in path.read_text()
    again, extra = load_checkpoint(tmp_path / "ck")
    assert again.config == model.config and extra["train"] == {"model": "sparse", "command_mode": "branch"}
    old = {"model": "sparse", "command": "branch", "inputs": {"command": "uint8 [B, 1], route command 0..3"},
           "config": {"name": "sparse", "command": "branch"}}
    meta = read_names(json.loads(json.dumps(old)))
    assert meta["command_mode"] == "branch" and meta["config"] == {"name": "sparse", "command_mode": "branch"}
    assert "command" not in meta and meta["inputs"] == old["inputs"]          # the route command input keeps its name


@pytest.mark.filterwarnings("ignore::FutureWarning")        # torch.jit's own deprecation
def test_an_exported_file_of_the_old_metadata_loads_with_command_mode(tmp_path):
    """A TorchScript file whose metadata says ``command`` (written before the rename; a stand-in
    module: only the metadata is read here) gives ``command_mode`` from load_exported."""
    from ocdrive_agents.policies.export import METADATA_FILE, load_exported

    old = {"format": "ocdrive-exported-policy", "format_version": 3, "command": "input",
           "config": ModelConfig("sparse", command_mode="input").to_dict()}
    old["config"]["command"] = old["config"].pop("command_mode")
    scripted = torch.jit.script(torch.nn.Identity())
    torch.jit.save(scripted, str(tmp_path / "old.pt"), _extra_files={METADATA_FILE: json.dumps(old)})
    _, meta = load_exported(tmp_path / "old.pt")
    assert meta["command_mode"] == "input" and ModelConfig.from_dict(meta["config"]).command_mode == "input"


def test_the_old_command_keyword_still_works_and_warns():
    with pytest.warns(DeprecationWarning, match="command= is deprecated"):
        config = ModelConfig("sparse", command="branch")
    assert config == ModelConfig("sparse", command_mode="branch") and config.uses_command
    with pytest.warns(DeprecationWarning, match="command= is deprecated"):
        assert ModelConfig("sparse").replace(command="input").command_mode == "input"
    with pytest.warns(DeprecationWarning, match="command= is deprecated"):
        assert build_model("sparse", image_size=SIZE, command="input").config.command_mode == "input"
    with pytest.warns(DeprecationWarning, match=r"\.command is deprecated"):
        assert config.command == "branch"
    assert "command" not in config.to_dict() and config.to_dict()["command_mode"] == "branch"
    with pytest.raises(TypeError, match="old name"):
        ModelConfig("sparse", command="branch", command_mode="none")


# ------------------------------------------------------------------------------ soft lateral control
def test_soft_action_executes_the_expected_curvature():
    p = np.zeros((3, 3))
    p[LEFT, FAST], p[STRAIGHT, FAST], p[STRAIGHT, STOP] = 0.1, 0.5, 0.4
    a = soft_action(p.reshape(9), turn_radius_m=5.5)
    assert isinstance(a, int) and int(a) == action_index(STRAIGHT, FAST)
    assert a.curvature == pytest.approx(0.1 / 5.5)
    for kappa in (0.0, 1 / 300.0, -1 / 40.0, 1 / 5.5):
        dist = lateral_distribution(kappa, 5.5)
        q = np.outer(dist, [1.0, 0.0, 0.0]).reshape(9)
        assert soft_action(q, 5.5).curvature == pytest.approx(kappa)
    assert lateral_distribution(1.0, 5.5).tolist() == [1.0, 0.0, 0.0]     # clipped to the corner
    # hybrid: a most probable turn steers its whole corner, a most probable straight the expectation
    turn = np.zeros((3, 3))
    turn[RIGHT, FAST], turn[STRAIGHT, FAST] = 0.6, 0.4
    assert soft_action(turn.reshape(9), 5.5, "hybrid").curvature == pytest.approx(-1 / 5.5)
    assert soft_action(turn.reshape(9), 5.5, "expected").curvature == pytest.approx(-0.6 / 5.5)
    assert soft_action(p.reshape(9), 5.5, "hybrid").curvature == pytest.approx(0.1 / 5.5)
    with pytest.raises(Exception, match="non-negative"):
        soft_action(-np.ones(9))


def test_the_pid_steers_a_soft_action_to_its_curvature():
    pid = PIDController(10.0)
    left = pid(action_index(LEFT, FAST), 5.0, 0.0)
    pid.reset()
    same = pid(SoftAction(action_index(STRAIGHT, FAST), 1 / 5.5), 5.0, 0.0)
    assert same == pytest.approx(left)
    pid.reset()
    gentle = pid(SoftAction(action_index(RIGHT, FAST), -1 / 300.0), 5.0, 0.0)
    assert 0.0 < gentle[1] < -left[1] / 20                          # a little right, far less than a corner


def test_policy_driver_returns_soft_actions_for_an_expected_lateral_model():
    import gymnasium as gym

    env = gym.make("OCDrive-Urban-v0", image_size=SIZE)
    obs, _ = env.reset(seed=2)
    torch.manual_seed(0)
    soft = PolicyDriver(build_model("sparse", image_size=SIZE, command_mode="branch", lateral="expected"))
    hard = PolicyDriver(build_model("sparse", image_size=SIZE, command_mode="branch"))
    a, b = soft.act(obs, env.unwrapped), hard.act(obs, env.unwrapped)
    assert isinstance(a, SoftAction) and abs(a.curvature) <= 1 / 5.5
    assert type(b) is int and 0 <= b < 9
    env.close()


def test_the_driving_loop_executes_a_soft_actions_curvature():
    """A SoftAction is an int; the loop must hand it to the PID as it is, not as its int."""
    import gymnasium as gym

    from ocdrive_agents.driving import command_of

    env = gym.make("OCDrive-Urban-v0", image_size=SIZE, action_mode="continuous")
    env.reset(seed=0)
    u = env.unwrapped
    plain = command_of(u, action_index(STRAIGHT, FAST))
    u.pid.reset()
    soft = command_of(u, SoftAction(action_index(STRAIGHT, FAST), 1 / 20.0))
    u.pid.reset()
    corner = command_of(u, action_index(LEFT, FAST))
    assert plain[1] == 0.0 and corner[1] < soft[1] < 0.0            # left is negative steer; 20 m is gentler
    assert soft[0] == plain[0] and soft[2] == plain[2]
    env.close()


def test_corners_scale_with_speed_when_asked():
    assert corner_curvature(28.0) == pytest.approx(1 / 5.5)                         # the paper's fixed corner
    assert corner_curvature(28.0, corner_accel=4.0) == pytest.approx(4.0 / 28.0 ** 2)  # a 196 m radius at speed
    assert corner_curvature(3.0, corner_accel=4.0) == pytest.approx(1 / 5.5)        # town turning speed: unchanged
    assert np.allclose(corner_curvature(np.array([0.0, 3.0, 28.0]), corner_accel=4.0),
                       [1 / 5.5, 1 / 5.5, 4.0 / 784.0])
    p = np.zeros(9)
    p[action_index(LEFT, FAST)] = 1.0
    a = soft_action(p, 1.0 / corner_curvature(28.0, corner_accel=4.0), "argmax")  # a full left on the highway
    assert int(a) == action_index(LEFT, FAST) and a.curvature == pytest.approx(4.0 / 784.0)


def test_the_same_weights_executed_otherwise_are_another_agent():
    """Rollouts of a model executed by its argmax are not reused for the expected curvature."""
    from ocdrive_agents.drivers import execution
    from ocdrive_agents.evaluation.records import agent_record, difference

    torch.manual_seed(0)
    plain = PolicyDriver(build_model("sparse", image_size=SIZE))
    soft = PolicyDriver(build_model("sparse", image_size=SIZE, lateral="expected"))
    assert execution(plain) is None
    assert execution(soft) == {"lateral": "expected", "corner_accel": 0.0}
    a = agent_record("sparse", "abc", "gt", SIZE, {"minutes": 2.0}, execution(plain))
    b = agent_record("sparse", "abc", "gt", SIZE, {"minutes": 2.0}, execution(soft))
    assert "execution" not in a                       # records of the argmax stay as they always were
    assert difference(a, a) is None and difference(b, b) is None
    assert difference(a, b) is not None and difference(b, a) is not None
