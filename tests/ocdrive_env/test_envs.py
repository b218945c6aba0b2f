"""The Gymnasium environments: API checks, spaces, determinism, bad input, SB3."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocdrive_env
from ocdrive_env.errors import OCDriveError

ENV_IDS = ["OCDrive-Urban-v0", "OCDrive-Highway-v0"]


def test_registration_is_idempotent():
    ocdrive_env._register()
    ocdrive_env._register()
    for env_id in ENV_IDS:
        assert env_id in gym.registry


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("boxes", ["gt", "noisy"])
def test_gymnasium_and_sb3_env_checkers_pass_without_warnings(env_id, boxes):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make(env_id, boxes=boxes)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check(env.unwrapped, skip_render_check=True)
        sb3_check(env.unwrapped, warn=True)
    # DESIGN.md fixes `boxes` as (K, 4); SB3 flags any 2-D non-image vector, and its flatten
    # default works on it, so that one warning is expected. Anything else is not.
    expected = "Your observation boxes has an unconventional shape"
    ours = [w for w in caught if not str(w.message).startswith(expected)]
    assert not ours, [str(w.message) for w in ours]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_observation_matches_design(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=1)
    assert set(obs) == {"image", "boxes", "box_mask", "box_class", "box_score", "speed"}
    assert obs["image"].shape == (96, 160, 3) and obs["image"].dtype == np.uint8
    assert obs["boxes"].shape == (32, 4) and obs["boxes"].dtype == np.float32
    assert obs["box_mask"].shape == (32,) and obs["box_score"].dtype == np.float32
    assert obs["speed"].shape == (1,) and obs["speed"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for key in ("gt_boxes", "ego_pose", "speed", "distance_m", "collision", "offroad", "location", "time_of_day_h"):
        assert key in info
    assert env.action_space == gym.spaces.Discrete(9)
    for _ in range(24):
        obs, r, term, trunc, info = env.step(3)
    assert info["speed"] > 1.0 and info["distance_m"] > 0
    n = int(obs["box_mask"].sum())
    np.testing.assert_array_equal(obs["boxes"][n:], 0)
    np.testing.assert_array_equal(obs["boxes"][:n], info["gt_boxes"]["boxes"][:n])


def test_two_envs_with_one_seed_give_identical_observations():
    for env_id in ENV_IDS:
        for boxes in ("gt", "noisy"):
            a, b = gym.make(env_id, boxes=boxes), gym.make(env_id, boxes=boxes)
            oa, _ = a.reset(seed=42)
            ob, _ = b.reset(seed=42)
            rng = np.random.default_rng(0)
            for t in range(60):
                for k in oa:
                    np.testing.assert_array_equal(oa[k], ob[k])
                act = int(rng.integers(9))
                oa, ra, *_ = a.step(act)
                ob, rb, *_ = b.step(act)
                assert ra == rb


def test_noisy_stream_differs_from_ground_truth():
    gt = gym.make("OCDrive-Urban-v0", boxes="gt", location="test-2")
    noisy = gym.make("OCDrive-Urban-v0", boxes="noisy", location="test-2")
    og, _ = gt.reset(seed=3)
    on, _ = noisy.reset(seed=3)
    diff = 0
    for _ in range(48):
        og, *_ = gt.step(4)
        on, *_ = noisy.step(4)
        np.testing.assert_array_equal(og["image"], on["image"])
        diff += int(not np.array_equal(og["boxes"], on["boxes"]))
        assert set(np.unique(og["box_score"])) <= {0.0, 1.0}
    assert diff > 10


def test_continuous_actions_and_time_limit():
    env = gym.make("OCDrive-Highway-v0", action_mode="continuous", episode_s=2.0)
    env.reset(seed=0)
    assert env.action_space.shape == (3,)
    done, steps = False, 0
    while not done:
        _, _, term, trunc, info = env.step(np.array([0.5, 0.0, 0.0], np.float32))
        steps += 1
        done = term or trunc
    assert trunc and not term and steps == 24
    assert info["command"] == (0.5, 0.0, 0.0)


def test_location_option_and_render():
    env = gym.make("OCDrive-Urban-v0", location="test-3", render_mode="rgb_array")
    _, info = env.reset(seed=0)
    assert info["location"] == "urban/test-3"
    view = env.render()
    assert view.ndim == 3 and view.shape[0] == 96 * 3 and view.shape[1] > 160 * 3
    env = gym.make("OCDrive-Urban-v0", location=123456)
    assert env.reset(seed=0)[1]["location"] == "urban/seed-123456"


@pytest.mark.parametrize("kwargs,match", [
    ({"boxes": "yolo"}, "boxes='yolo'"),
    ({"location": "test-9"}, "test-9"),
    ({"action_mode": "joystick"}, "action_mode='joystick'"),
    ({"image_size": (0, 160)}, "image_size"),
    ({"image_size": (96, 100000)}, "image_size"),
    ({"n_vehicles": 10000}, "n_vehicles=10000"),
    ({"speed_limit_kmh": -5}, "speed_limit_kmh=-5"),
])
def test_bad_arguments_raise_value_error_naming_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("OCDrive-Urban-v0", **kwargs)


def test_actions_outside_the_space_are_rejected():
    env = gym.make("OCDrive-Urban-v0")
    env.reset(seed=0)
    for bad in (9, -1, 2.5, np.array([1, 2])):
        with pytest.raises(OCDriveError, match="action"):
            env.unwrapped.step(bad)
    env = gym.make("OCDrive-Urban-v0", action_mode="continuous")
    env.reset(seed=0)
    for bad in (np.array([2.0, 0, 0]), np.array([0.5, 0.0]), np.array([np.nan, 0, 0])):
        with pytest.raises(OCDriveError, match="action"):
            env.unwrapped.step(bad)


def test_ppo_multi_input_policy_constructs_and_steps():
    from stable_baselines3 import PPO

    env = gym.make("OCDrive-Urban-v0", episode_s=10.0)
    model = PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=256)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))


def test_expert_labels_drive_the_car_like_the_expert():
    env = gym.make("OCDrive-Urban-v0", location="test-1", expert_labels=True, image_size=(48, 80))
    obs, info = env.reset(seed=4)
    assert 0 <= info["expert_action"] < 9 and len(info["expert_command"]) == 3
    dist, hits = 0.0, 0
    for _ in range(12 * 60):
        obs, _, _, _, info = env.step(info["expert_action"])   # follow the labels through the PID
        dist += info["distance_m"]
        hits += info["new_collision"]
    assert hits == 0 and dist > 150
    plain = gym.make("OCDrive-Urban-v0", location="test-1", image_size=(48, 80))
    _, info = plain.reset(seed=4)
    assert "expert_action" not in info
    with pytest.raises(OCDriveError):
        gym.make("OCDrive-Urban-v0", expert_labels="yes")
