"""The executed controls under an unambiguous name: ``info["controls"]`` and
``info["expert_controls"]`` (the old ``command``/``expert_command`` keys stay, deprecated; the
observation's ``command`` is the route command), and the highway env's class is not named like
highway-env's own ``HighwayEnv``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_env.envs import HighwayEnv, OCDriveHighwayEnv


def test_controls_beside_their_old_names():
    env = gym.make("OCDrive-Urban-v0", n_vehicles=2, n_pedestrians=0, expert_labels=True, action_mode="continuous")
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.0], np.float32))
    assert info["controls"] == info["command"] == (0.5, 0.0, 0.0)
    assert len(info["expert_controls"]) == 3 and info["expert_controls"] == info["expert_command"]
    env.close()


def test_the_highway_class_has_its_own_name():
    assert gym.spec("OCDrive-Highway-v0").entry_point == "ocdrive_env.envs:OCDriveHighwayEnv"
    assert HighwayEnv is OCDriveHighwayEnv
    env = gym.make("OCDrive-Highway-v0", n_vehicles=2)
    assert type(env.unwrapped) is OCDriveHighwayEnv
    env.close()
