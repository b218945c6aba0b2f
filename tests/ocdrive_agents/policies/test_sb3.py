"""The SB3 extractor: what SB3 hands it, PPO training, and starting PPO from BC weights."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecTransposeImage

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_agents.policies import CheckpointError, ModelError, build_model, save_checkpoint
from ocdrive_agents.policies.sb3 import OCDriveExtractor, load_bc_weights


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def env():
    e = gymnasium.make("OCDrive-Urban-v0", n_vehicles=6, n_pedestrians=4, episode_s=8.0)
    yield e
    e.close()


def _ppo(env, net_arch=None, seed=0, **extractor_kwargs) -> PPO:
    policy_kwargs = dict(features_extractor_class=OCDriveExtractor, features_extractor_kwargs=extractor_kwargs)
    if net_arch is not None:
        policy_kwargs["net_arch"] = net_arch
    return PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=seed, device="cpu",
               policy_kwargs=policy_kwargs)


def _bc_checkpoint(path, name="sparse", seed=3):
    torch.manual_seed(seed)
    model = build_model(name)
    with torch.no_grad():  # make it clearly different from any fresh init
        model.action_head.weight.mul_(5.0)
        model.action_head.bias.copy_(torch.linspace(-1, 1, 9))
    save_checkpoint(path, model, extra={"note": "test"})
    return model.eval()


def test_extractor_gets_sb3_preprocessed_images(env):
    ppo = _ppo(env, model="sparse")
    assert isinstance(ppo.get_env(), VecTransposeImage)
    ex = ppo.policy.features_extractor
    assert isinstance(ex, OCDriveExtractor)
    assert ex.features_dim == ex.model.feature_size == ex.config.feature_dim + ex.config.channels[-1]
    assert ex.config.image_size == (96, 160)
    seen = {}
    handle = ex.register_forward_pre_hook(lambda mod, args: seen.update(args[0]))
    obs, _ = env.reset(seed=1)
    ppo.predict(obs, deterministic=True)
    handle.remove()
    image = seen["image"]
    assert image.dtype == torch.float32 and tuple(image.shape) == (1, 3, 96, 160)
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    assert seen["box_mask"].dtype == torch.float32
    # the features SB3 computes equal the model's on the raw env observation
    with torch.no_grad():
        sb3_feats = ex(seen)
        raw = {k: torch.as_tensor(np.asarray(v))[None] for k, v in obs.items()}
        direct = ex.model.features(raw["image"], raw["boxes"], raw["box_mask"])
    assert torch.allclose(sb3_feats, direct, atol=1e-5)


def test_unnormalized_images_option(env):
    """normalize_images=False in SB3 hands over 0..255 floats; the extractor's flag matches it."""
    torch.manual_seed(0)
    a = _ppo(env, model="dense")
    b = PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, device="cpu", policy_kwargs=dict(
        normalize_images=False, features_extractor_class=OCDriveExtractor,
        features_extractor_kwargs=dict(model="dense", normalized_images=False)))
    b.policy.features_extractor.load_state_dict(a.policy.features_extractor.state_dict())
    obs, _ = env.reset(seed=4)
    with torch.no_grad():
        fa = a.policy.extract_features(a.policy.obs_to_tensor(obs)[0], a.policy.features_extractor)
        fb = b.policy.extract_features(b.policy.obs_to_tensor(obs)[0], b.policy.features_extractor)
    assert torch.allclose(fa, fb, atol=1e-5)


def test_ppo_trains_a_few_hundred_steps(env):
    ppo = _ppo(env, model="sparse")
    before = {k: v.clone() for k, v in ppo.policy.features_extractor.model.state_dict().items()}
    ppo.learn(total_timesteps=192)
    assert ppo.num_timesteps >= 192
    after = ppo.policy.features_extractor.model.state_dict()
    assert all(torch.isfinite(v).all() for v in after.values())
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    # (the selector learns only from frames with 2+ boxes, rare in this sparse little town)
    assert any(k.startswith("backbone.") for k in changed)


def test_load_bc_weights_makes_ppo_start_from_the_bc_policy(env, tmp_path):
    bc = _bc_checkpoint(tmp_path / "bc")
    ppo = _ppo(env, net_arch=[], model="sparse")
    report = load_bc_weights(ppo, tmp_path / "bc")
    assert report == {"model": "sparse", "extractors": 1, "action_head": True}
    obs, _ = env.reset(seed=2)
    obs_t, _ = ppo.policy.obs_to_tensor(obs)
    with torch.no_grad():
        probs = ppo.policy.get_distribution(obs_t).distribution.probs
        raw = {k: torch.as_tensor(np.asarray(v))[None] for k, v in obs.items()}
        bc_probs = torch.softmax(bc(raw["image"], raw["boxes"], raw["box_mask"]).logits, dim=1)
    assert torch.allclose(probs, bc_probs, atol=1e-5)
    # with hidden layers the extractor is still loaded; the action head cannot be
    ppo2 = _ppo(env, model="sparse")
    assert load_bc_weights(ppo2, tmp_path / "bc")["action_head"] is False
    sd = ppo2.policy.features_extractor.model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in bc.state_dict().items())


def test_checkpoint_kwarg_survives_orthogonal_init(env, tmp_path):
    bc = _bc_checkpoint(tmp_path / "bc", name="dense")
    ppo = _ppo(env, checkpoint=str(tmp_path / "bc"))  # model taken from the checkpoint
    ex = ppo.policy.features_extractor
    assert ex.config.name == "dense"
    sd = ex.model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in bc.state_dict().items())


def test_wrong_model_is_a_clear_error(env, tmp_path):
    _bc_checkpoint(tmp_path / "dense", name="dense")
    ppo = _ppo(env, model="sparse")
    with pytest.raises(CheckpointError, match="holds model 'dense'.*extractor is 'sparse'"):
        load_bc_weights(ppo, tmp_path / "dense")
    with pytest.raises(CheckpointError, match="holds model 'dense'.*asked for 'sparse'"):
        _ppo(env, model="sparse", checkpoint=str(tmp_path / "dense"))
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "k3", build_model("sparse", k=3))
    with pytest.raises(CheckpointError, match=r"another configuration \(k: 3 vs 5\)"):
        load_bc_weights(ppo, tmp_path / "k3")
    with pytest.raises(ModelError, match="Dict observation"):
        OCDriveExtractor(gymnasium.spaces.Box(0, 255, (96, 160, 3), np.uint8))


def test_a_branched_command_model_hands_sb3_the_command(env):
    """A branched model's features carry the command's one-hot, so PPO's own heads can read it;
    PPO learns with it on the real env."""
    from ocdrive_agents.policies import ModelConfig
    from ocdrive_agents.policies.config import N_COMMANDS

    ppo = _ppo(env, model=ModelConfig("sparse", command_mode="branch", use_speed=True))
    ex = ppo.policy.features_extractor
    assert ex.features_dim == ex.model.feature_size + N_COMMANDS
    obs, _ = env.reset(seed=0)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    batch["command"] = np.array([[1], [3]], dtype=np.uint8)
    t = ppo.policy.obs_to_tensor(batch)[0]
    with torch.no_grad():
        x = ex(t)
    assert torch.equal(x[:, -N_COMMANDS:], torch.eye(N_COMMANDS)[[1, 3]])
    ppo.learn(64)
