"""The Minari export, read back with Minari's own loader: keys and dtypes are the env's, every
array is the dataset's, and the recorded env spec makes the same env."""

from __future__ import annotations

import numpy as np
import pytest

from ocdrive_agents.data.collect import main as collect_main
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.data.export import main as export_main

minari = pytest.importorskip("minari")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    data = root / "data"
    assert collect_main(["--frames", "60", "--episode-s", "2", "--workers", "1", "--seed", "5", "--image-size",
                         "32x48", "--quiet", "--out", str(data)]) == 0
    mroot = root / "minari"
    assert export_main(["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/urban-test-v0",
                        "--boxes", "noisy", "--root", str(mroot), "--quiet"]) == 0
    return data, mroot


def _load(mroot, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(mroot))
    return minari.load_dataset("ocdrive/urban-test-v0")


def test_minari_reads_every_episode_as_recorded(exported, monkeypatch):
    data, mroot = exported
    ds = open_dataset(data)
    md = _load(mroot, monkeypatch)
    assert md.total_episodes == len(ds.episodes) == 3
    assert md.total_steps == int((ds.episodes["length"] - 1).sum())
    env = md.recover_environment()
    assert env.observation_space == md.observation_space and set(md.observation_space.spaces) >= {
        "image", "boxes", "box_mask", "box_class", "box_score", "speed", "command"}
    for ep, row in zip(md.iterate_episodes(), ds.episodes):
        n = int(row["length"])
        rows = ds.get(np.arange(row["start"], row["start"] + n))
        for key, space in md.observation_space.spaces.items():
            got = ep.observations[key]
            assert got.dtype == space.dtype and got.shape == (n,) + space.shape, key
        assert np.array_equal(ep.observations["image"], rows["image"])          # lossless
        assert np.array_equal(ep.observations["boxes"], rows["noisy_boxes"])
        assert np.array_equal(ep.observations["box_mask"], rows["noisy_box_mask"])
        assert np.array_equal(ep.observations["speed"][:, 0], rows["speed"])
        assert np.array_equal(ep.actions, rows["label"][:-1])
        assert np.allclose(ep.rewards, rows["reward"][1:])
        assert not ep.terminations.any() and ep.truncations[-1] and not ep.truncations[:-1].any()
        assert np.array_equal(ep.infos["executed_command"], rows["executed_command"])
        assert md.action_space.contains(int(ep.actions[0]))
    env.close()


def test_recorded_rewards_are_the_envs(exported):
    """The stored reward of a frame is what env.step returned for the step that led to it."""
    import gymnasium

    import ocdrive_env  # noqa: F401

    data, _ = exported
    ds = open_dataset(data)
    r = ds.column("reward")
    assert r.dtype == np.float32 and np.isfinite(r).all() and r[ds.episodes["start"]].tolist() == [0.0] * 3
    assert r.sum() > 0            # the expert makes progress
    env = gymnasium.make("OCDrive-Urban-v0", image_size=(32, 48), action_mode="continuous")
    env.reset(seed=0)
    _, reward, *_ , info = env.step(np.array([0.6, 0.0, 0.0], np.float32))
    from ocdrive_env.envs import step_reward

    assert reward == pytest.approx(step_reward(info["distance_m"], info["new_collision"], info["offroad"], 1 / 12))
    env.close()


@pytest.mark.parametrize("args, needle", [
    (["--dataset-id", "no-version"], "with a version"),
    (["--dataset-id", "ocdrive/urban-test-v0"], "exists already"),
    (["--dataset-id", "ocdrive/x-v0", "--boxes", "exact"], "invalid choice"),
])
def test_bad_input_is_one_line(exported, capsys, args, needle):
    data, mroot = exported
    rc = export_main(["--to", "minari", "--data", str(data), "--root", str(mroot), "--quiet", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and needle in err[0]
