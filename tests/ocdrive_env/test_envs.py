"""The Gymnasium environments: API checks, spaces, determinism, bad input, SB3."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocdrive_env
from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import NO_COLLISION, frames_for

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
    # SB3's checker warns about every Box that is neither 1-D nor an image (len(shape) not in
    # (1, 3)). `boxes` is (K, 4) xyxy rows by design (the policies, the datasets and SB3's own
    # flatten default all read it so), so that one warning stays; every other key is a 1-D Box or
    # the image, and nothing else may warn.
    expected = "Your observation boxes has an unconventional shape"
    ours = [w for w in caught if not str(w.message).startswith(expected)]
    assert not ours, [str(w.message) for w in ours]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_observation_matches_design(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=1)
    assert set(obs) == {"image", "boxes", "box_mask", "box_class", "box_score", "speed", "command"}
    assert obs["command"].shape == (1,) and obs["command"].dtype == np.uint8
    assert obs["image"].shape == (96, 160, 3) and obs["image"].dtype == np.uint8
    assert obs["boxes"].shape == (32, 4) and obs["boxes"].dtype == np.float32
    assert obs["box_mask"].shape == (32,) and obs["box_score"].dtype == np.float32
    assert obs["box_mask"].dtype == obs["box_class"].dtype == np.uint8
    assert obs["speed"].shape == (1,) and obs["speed"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for key in ("gt_boxes", "ego_pose", "speed", "distance_m", "collision", "offroad", "location", "time_of_day_h",
                "route", "route_command", "intersection_m", "route_deviations"):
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


def test_sb3_vec_frame_stack_stacks_every_key():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    def make():
        return gym.make("OCDrive-Urban-v0", n_vehicles=4, n_pedestrians=2, episode_s=3)

    single = make().observation_space
    assert all(isinstance(sp, gym.spaces.Box) for sp in single.spaces.values())
    # boxes stack along their first axis ((2K, 4): the older frame's K boxes, then the newer's), so
    # that SB3 repeats the [W, H, W, H] bounds row-wise; the other keys along their last axis
    order = {k: ("first" if k == "boxes" else "last") for k in single.spaces}
    venv = VecFrameStack(DummyVecEnv([make]), n_stack=2, channels_order=order)
    doubled = {k: (sp.shape[:-1] + (2 * sp.shape[-1],) if k != "boxes" else (2 * sp.shape[0],) + sp.shape[1:])
               for k, sp in single.spaces.items()}
    assert {k: sp.shape for k, sp in venv.observation_space.spaces.items()} == doubled
    obs = venv.reset()
    assert {k: v.shape[1:] for k, v in obs.items()} == doubled
    for t in range(frames_for(3)):
        obs, _, done, _ = venv.step(np.array([3]))
        assert {k: v.shape[1:] for k, v in obs.items()} == doubled
        assert venv.observation_space.contains({k: v[0] for k, v in obs.items()})
    assert done[0]                                     # truncated after 3 s, and reset by the vec env
    # the vec env reset on truncation: the older half of the stack is zero padding again
    np.testing.assert_array_equal(obs["box_mask"][0, :32], 0)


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


# --------------------------------------------------------------------------- argument types
@pytest.mark.parametrize("kwargs,match", [
    ({"terminate_on_collision": "no"}, "terminate_on_collision='no'"),
    ({"terminate_on_collision": 1}, "terminate_on_collision=1"),
    ({"terminate_on_collision": None}, "terminate_on_collision=None"),
    ({"episode_s": True}, "episode_s=True"),
    ({"image_size": (96.7, 160.2)}, r"image_size=\(96.7, 160.2\)"),
    ({"image_size": (96, 160.0)}, "whole pixels"),
    ({"image_size": (96, 160, 3)}, "image_size"),
    ({"image_size": "96x160"}, "image_size"),
])
def test_arguments_of_the_wrong_type_are_refused_not_coerced(kwargs, match):
    with pytest.raises(OCDriveError, match=match):
        gym.make("OCDrive-Urban-v0", **kwargs)


def test_flags_and_sizes_of_the_right_type_are_accepted():
    env = gym.make("OCDrive-Urban-v0", terminate_on_collision=np.bool_(True), image_size=(np.int64(48), 80))
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (48, 80, 3) and env.unwrapped.terminate_on_collision is True


@pytest.mark.parametrize("size", [(95, 159), (33, 33), (8, 9)])
def test_odd_image_sizes_render_without_warnings(size):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make("OCDrive-Urban-v0", image_size=size, location="test-0", boxes="noisy")
        obs, _ = env.reset(seed=0)
        for _ in range(12):
            obs, _, _, _, info = env.step(3)
    assert obs["image"].shape == (*size, 3)
    assert env.observation_space.contains(obs)
    g = info["gt_boxes"]["boxes"]
    assert np.all(g[:, [0, 2]] <= size[1]) and np.all(g[:, [1, 3]] <= size[0])
    # the centre column of an odd width is drawn like its neighbours (no hole where its ray is exact)
    img = obs["image"].astype(int)
    mid = size[1] // 2
    if size[1] >= 33:          # (on an 8x9 image the neighbours are a third of the frame apart)
        assert np.abs(img[:, mid] - (img[:, mid - 1] + img[:, mid + 1]) / 2).mean() < 20


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_and_render_before_reset_say_call_reset_first(env_id):
    for render_mode in (None, "rgb_array"):
        env = gym.make(env_id, render_mode=render_mode).unwrapped
        for call in (lambda: env.step(3), env.render, env.separate_collision, env.box_streams):
            with pytest.raises(OCDriveError, match=r"call reset\(\) first"):
                call()
    env.reset(seed=0)
    env.step(3)
    assert env.render().ndim == 3


# --------------------------------------------------------------------------- reset options
def _steps_to_truncation(env, limit=10_000) -> int:
    for t in range(1, limit):
        _, _, term, trunc, _ = env.step(5)
        if term or trunc:
            return t
    return limit


def test_reset_options_set_location_and_time_limit_for_this_and_later_episodes():
    env = gym.make("OCDrive-Urban-v0", location="test-0", episode_s=120.0)
    _, info = env.reset(seed=0, options={"location": "test-1", "episode_s": 5})
    assert info["location"] == "urban/test-1"
    assert _steps_to_truncation(env) == frames_for(5)
    obs, info = env.reset(seed=1)                      # both stay in force
    assert info["location"] == "urban/test-1"
    fresh = gym.make("OCDrive-Urban-v0", location="test-1", episode_s=5.0)
    obs_fresh, _ = fresh.reset(seed=1)                 # the same episode as an env built so
    np.testing.assert_array_equal(obs["image"], obs_fresh["image"])
    assert _steps_to_truncation(env) == frames_for(5)
    _, info = env.reset(seed=2, options={"location": 123456})
    assert info["location"] == "urban/seed-123456" and _steps_to_truncation(env) == frames_for(5)


@pytest.mark.parametrize("options,match", [
    ({"weather": "rain"}, r"reset options \['weather'\] not known; give only keys among \['location', 'episode_s', 'config'\]"),
    ({"episode_s": 0.5}, "episode_s=0.5"),
    ({"episode_s": 7.0, "location": "test-9"}, "test-9"),
    ("test-1", "options='test-1'"),
    ({"location": "test-1", "config": {"location": "test-1"}},
     r"\['location'\] given both as reset options and in options\['config'\]"),
    ({"config": {"weather": "rain"}}, r"options\['config'\] \['weather'\] not known"),
    ({"config": {"n_vehicles": 5, "episode_s": 0.5}}, "episode_s=0.5"),
])
def test_bad_reset_options_are_refused_and_change_nothing(options, match):
    env = gym.make("OCDrive-Urban-v0", location="test-2", episode_s=3.0)
    with pytest.raises(OCDriveError, match=match):
        env.reset(seed=0, options=options)
    _, info = env.reset(seed=0)
    assert info["location"] == "urban/test-2" and env.unwrapped.episode_s == 3.0
    assert env.unwrapped.world_config.n_vehicles == 40


# --------------------------------------------------------------------------- separate_collision
def _collide(env, place) -> dict:
    """Step once (braking) after ``place(world)`` put something on top of the ego; the info."""
    place(env.unwrapped.world)
    _, _, _, _, info = env.step(5)
    assert info["collision"] != NO_COLLISION
    return info


def test_separate_collision_removes_a_vehicle_in_contact_and_observes_the_new_state():
    env = gym.make("OCDrive-Urban-v0", location="test-0", n_pedestrians=0)
    env.reset(seed=0)
    w = env.unwrapped.world
    vid = int(max(w.traffic.ids, default=0)) + 1000

    def vehicle_on_ego(world):
        lane, s, _, _ = world.nearest_lane()
        world.traffic.add(vid, lane, s, v=0.0)

    info = _collide(env, vehicle_on_ego)
    assert info["collision"] == "vehicle" and vid in info["collided_ids"]
    obs, info = env.unwrapped.separate_collision()
    assert w.contact() == NO_COLLISION and vid not in w.traffic.ids
    assert vid not in info["gt_boxes"]["ids"]
    np.testing.assert_array_equal(info["ego_pose"], [w.ego.x, w.ego.y, w.ego.heading])
    assert env.observation_space.contains(obs)
    _, _, _, _, info = env.step(5)                     # and it drives on without a new incident
    assert info["collision"] == NO_COLLISION and not info["new_collision"]


def test_separate_collision_puts_an_ego_in_a_wall_back_on_its_lane():
    env = gym.make("OCDrive-Urban-v0", location="test-0", n_vehicles=0, n_pedestrians=0)
    obs0, _ = env.reset(seed=0)
    w = env.unwrapped.world
    fp = w.scene.building_footprints[0]

    def ego_in_building(world):
        world.ego.x, world.ego.y = (float(v) for v in fp.mean(axis=0))

    info = _collide(env, ego_in_building)
    assert info["collision"] == "static"
    inside = np.array(info["ego_pose"])
    obs, info = env.unwrapped.separate_collision()
    assert w.contact() == NO_COLLISION and abs(w.nearest_lane()[2]) < 0.5      # on a lane centre
    assert np.hypot(*(np.array(info["ego_pose"][:2]) - inside[:2])) > 1.0   # it moved
    np.testing.assert_array_equal(info["ego_pose"], [w.ego.x, w.ego.y, w.ego.heading])
    assert info["speed"] == 0.0
    assert not np.array_equal(obs["image"], obs0["image"]) and env.observation_space.contains(obs)
    assert env.unwrapped.separate_collision(observe=False) is None


# --------------------------------------------------------------------------- config (highway-env's habit)
def _first_obs(env, seed=3):
    obs, info = env.reset(seed=seed)
    for _ in range(6):
        obs, _, _, _, info = env.step(3)
    return obs, info


def _same_obs(a, b):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_config_in_make_equals_keyword_arguments():
    opts = {"n_vehicles": 10, "n_pedestrians": 5, "boxes": "noisy", "image_size": (48, 80), "location": "test-1"}
    by_config = gym.make("OCDrive-Urban-v0", config=opts)
    by_kwargs = gym.make("OCDrive-Urban-v0", **opts)
    mixed = gym.make("OCDrive-Urban-v0", config={"n_vehicles": 10, "boxes": "noisy"},
                     n_pedestrians=5, image_size=(48, 80), location="test-1")
    ref = _first_obs(by_kwargs)[0]
    _same_obs(_first_obs(by_config)[0], ref)
    _same_obs(_first_obs(mixed)[0], ref)
    assert by_config.unwrapped.config == by_kwargs.unwrapped.config
    assert by_config.unwrapped.config["n_vehicles"] == 10 and by_config.observation_space == by_kwargs.observation_space


@pytest.mark.parametrize("kwargs,match", [
    ({"config": {"n_vehicles": 3}, "n_vehicles": 3}, r"\['n_vehicles'\] given both as keyword arguments and in config="),
    ({"config": {"weather": "rain"}}, r"config \['weather'\] not known; give only keys among \['location'"),
    ({"config": {"scene": "highway"}}, "scene"),
    ({"config": "n_vehicles=3"}, "config='n_vehicles=3' must be a dict"),
    ({"config": {"n_vehicles": -1}}, "n_vehicles=-1"),
])
def test_bad_config_in_make_is_refused_in_one_line(kwargs, match):
    with pytest.raises(OCDriveError, match=match) as err:
        gym.make("OCDrive-Urban-v0", **kwargs)
    assert "\n" not in str(err.value)


def test_an_unknown_keyword_is_pythons_type_error_naming_it():
    """The constructor's options are typed keyword arguments, so an unknown one is a TypeError."""
    with pytest.raises(TypeError, match="weather"):
        gym.make("OCDrive-Urban-v0", weather="rain")


def test_configure_applies_at_the_next_reset_like_a_fresh_env():
    env = gym.make("OCDrive-Urban-v0", location="test-0", image_size=(48, 80))
    env.reset(seed=0)
    new = {"n_vehicles": 6, "n_pedestrians": 0, "boxes": "noisy", "image_size": (32, 64), "location": "test-2",
           "speed_limit_kmh": 30.0, "episode_s": 2.0, "expert_labels": True}
    env.unwrapped.configure(new)
    obs, *_ = env.step(3)                              # this episode goes on as it was
    assert obs["image"].shape == (48, 80, 3)
    assert env.unwrapped.config["n_vehicles"] == 6
    fresh = gym.make("OCDrive-Urban-v0", **new)
    obs, info = _first_obs(env)
    ref, ref_info = _first_obs(fresh)
    _same_obs(obs, ref)
    assert info["location"] == "urban/test-2" and info["expert_action"] == ref_info["expert_action"]
    assert env.observation_space == fresh.observation_space
    assert env.observation_space.contains(obs)
    assert _steps_to_truncation(env) == frames_for(2) - 6
    _same_obs(_first_obs(env, seed=4)[0], _first_obs(fresh, seed=4)[0])     # and it stays in force


def test_configure_can_switch_the_action_mode():
    env = gym.make("OCDrive-Highway-v0")
    env.reset(seed=0)
    env.unwrapped.configure({"action_mode": "continuous"})
    env.reset(seed=0)
    assert env.action_space.shape == (3,)
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.0], np.float32))
    assert info["command"] == (0.5, 0.0, 0.0)


@pytest.mark.parametrize("config,match", [
    ({"n_vehicles": 5, "weather": "rain"}, r"\['weather'\] not known; give only keys among"),
    ({"n_vehicles": 5, "image_size": (4, 4)}, "image_size"),
    ({"n_vehicles": 5, "location": "test-9"}, "test-9"),
    ({"render_mode": "rgb_array"}, r"\['render_mode'\] cannot change after construction"),
    (["n_vehicles"], "must be a dict"),
])
def test_bad_configure_is_refused_at_once_and_changes_nothing(config, match):
    env = gym.make("OCDrive-Urban-v0", location="test-2", n_vehicles=3)
    before = env.unwrapped.config
    with pytest.raises(OCDriveError, match=match):
        env.unwrapped.configure(config)
    assert env.unwrapped.config == before
    _, info = env.reset(seed=0)
    assert info["location"] == "urban/test-2" and env.unwrapped.world_config.n_vehicles == 3
    env.unwrapped.configure({"render_mode": None})     # the value it has is not a change


def test_reset_option_config_is_configure_then_reset():
    env = gym.make("OCDrive-Urban-v0", location="test-0")
    obs, info = env.reset(seed=1, options={"location": "test-3", "episode_s": 4,
                                           "config": {"n_vehicles": 5, "image_size": (40, 72)}})
    fresh = gym.make("OCDrive-Urban-v0", location="test-3", episode_s=4, n_vehicles=5, image_size=(40, 72))
    ref, _ = fresh.reset(seed=1)
    _same_obs(obs, ref)
    assert info["location"] == "urban/test-3" and _steps_to_truncation(env) == frames_for(4)
    assert env.reset(seed=2)[0]["image"].shape == (40, 72, 3)                 # it stays in force

