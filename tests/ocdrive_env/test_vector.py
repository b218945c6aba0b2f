"""Gymnasium's vector envs: ``make_vec`` sync and async (fork and spawn), with autoreset, give
the single envs' observations, rewards and infos bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_env.spec import frames_for

KW = dict(n_vehicles=6, n_pedestrians=6, episode_s=1.0, image_size=(32, 48))
STEPS = frames_for(1.0) + 4          # past the first truncation: the autoreset is exercised
ACTIONS = [[3, 4], [0, 5], [6, 3]]


def _single(env_id: str, seeds: list[int]) -> list[list[tuple]]:
    """What each env does alone, with Gymnasium's next-step autoreset done by hand: the step
    after a truncation resets (with no seed) and returns the reset observation, reward 0."""
    runs = []
    for i, seed in enumerate(seeds):
        env = gym.make(env_id, **KW)
        obs, info = env.reset(seed=seed)
        rows, done = [(obs, 0.0, info)], False
        for t in range(STEPS):
            if done:
                obs, info = env.reset()
                rows.append((obs, 0.0, info))
                done = False
                continue
            obs, r, term, trunc, info = env.step(ACTIONS[t % 3][i])
            rows.append((obs, r, info))
            done = term or trunc
        env.close()
        runs.append(rows)
    return runs


def _vector(env_id: str, mode: str, context: str | None, seeds: list[int]) -> list[tuple]:
    kwargs = {} if context is None else {"context": context}
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, vector_kwargs=kwargs, **KW)
    obs, info = venv.reset(seed=seeds)
    rows = [(obs, np.zeros(2), info)]
    for t in range(STEPS):
        obs, r, term, trunc, info = venv.step(np.array(ACTIONS[t % 3]))
        rows.append((obs, r, info))
    venv.close()
    return rows


@pytest.mark.parametrize("env_id, mode, context", [
    ("OCDrive-Urban-v0", "sync", None), ("OCDrive-Urban-v0", "async", "fork"), ("OCDrive-Urban-v0", "async", "spawn"),
    ("OCDrive-Highway-v0", "sync", None), ("OCDrive-Highway-v0", "async", "fork")])
def test_vector_envs_equal_single_envs(env_id, mode, context):
    seeds = [3, 11]
    single = _single(env_id, seeds)
    vector = _vector(env_id, mode, context, seeds)
    for t, (obs, r, info) in enumerate(vector):
        for i in range(2):
            s_obs, s_r, s_info = single[i][t]
            for k in s_obs:
                np.testing.assert_array_equal(obs[k][i], s_obs[k], err_msg=f"{mode}/{context} t={t} env {i} {k}")
            assert r[i] == s_r
            for key in ("speed", "distance_m", "time_s", "red_light", "route_command"):
                assert info[key][i] == s_info[key], (key, t, i)
            np.testing.assert_array_equal(info["gt_boxes"]["boxes"][i], s_info["gt_boxes"]["boxes"])
            np.testing.assert_array_equal(info["collided_ids"][i], s_info["collided_ids"])
            np.testing.assert_array_equal(info["route"][i], s_info["route"])


def test_info_entries_have_fixed_shapes():
    env = gym.make("OCDrive-Urban-v0", **KW)
    _, info = env.reset(seed=0)
    shapes = {}
    for t in range(24):
        _, _, _, _, info = env.step(3)
        g = info["gt_boxes"]
        assert g["boxes"].shape == (32, 4) and g["mask"].sum() == min(g["count"], 32)
        assert np.all(g["ids"][~g["mask"]] == -1) and np.all(g["class"][~g["mask"]] == -1)
        full = env.unwrapped.ground_truth()
        assert len(full["boxes"]) == g["count"]
        np.testing.assert_array_equal(full["boxes"][:32], g["boxes"][g["mask"]])
        for k, v in info.items():
            if isinstance(v, np.ndarray):
                assert shapes.setdefault(k, v.shape) == v.shape, k
    assert info["collided_ids"].shape == (8,)
    env.close()
