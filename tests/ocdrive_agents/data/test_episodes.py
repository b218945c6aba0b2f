"""Recorded episodes (ocdrive_agents.data.episodes): labels, noise flags and future-speed targets."""

import numpy as np
import pytest

from ocdrive_agents.data.episodes import EpisodeSpec, drive_episode, future_speeds
from ocdrive_agents.data.noise import NoiseConfig
from ocdrive_env.config import WorldConfig
from ocdrive_env.expert import discretise
from ocdrive_env.spec import FRAME_HZ

LIMIT = WorldConfig().speed_limit
DT = 1 / FRAME_HZ


@pytest.fixture(scope="module")
def episode():
    spec = EpisodeSpec("OCDrive-Urban-v0", index=0, seed=21, frames=180, image_size=(48, 80),
                       noise=NoiseConfig(every_s=5.0))
    return drive_episode(spec)


def test_labels_are_the_discretised_expert_command(episode):
    f = episode.frames
    for t in range(len(episode)):
        assert f["label"][t] == discretise(f["expert_command"][t], float(f["speed"][t]), LIMIT)
    assert len(set(f["label"].tolist())) >= 2


def test_recorded_noise_matches_the_schedule(episode):
    f = episode.frames
    n = f["noise"]
    onsets = np.nonzero(n & ~np.concatenate([[False], n[:-1]]))[0]
    assert list(onsets) == [60, 120]
    differs = np.any(np.abs(f["executed_command"] - f["expert_command"]) > 1e-6, axis=1)
    assert not differs[~n].any() and differs[n].sum() >= n.sum() - 2
    for o in onsets:
        end = o + np.argmin(n[o:])
        assert f["after_noise"][end:end + 7].all() and not f["after_noise"][end + 7]


def test_future_speed_targets_match_the_logged_trajectory(episode):
    f = episode.frames
    pose, fut = f["pose"], f["future_speed"]
    T = len(episode)
    for t in range(0, T - 4, 7):
        # linear: distance between the logged poses 4 frames apart (straight-line, a lower bound
        # of the path length) over 1/3 s; angular: the logged heading change over 1/3 s
        chord = np.hypot(*(pose[t + 4, :2] - pose[t, :2])) * 3
        assert fut[t, 0] >= chord - 1e-3 and fut[t, 0] <= chord * 1.02 + 0.02
        dh = (pose[t + 4, 2] - pose[t, 2] + np.pi) % (2 * np.pi) - np.pi
        assert fut[t, 1] == pytest.approx(dh * 3, abs=1e-4)
        # and the mean of the logged speeds over those frames
        assert fut[t, 0] == pytest.approx(f["speed"][t:t + 5].mean(), abs=0.35)
    # hand-made trajectory: a quarter circle of radius 10 m driven in 12 frames
    ang = np.linspace(0, np.pi / 2, 13)
    traj = np.stack([10 * np.sin(ang), 10 * (1 - np.cos(ang)), ang], 1)
    out = future_speeds(traj, DT)
    assert out.shape == (9, 2)
    assert out[:, 1] == pytest.approx(np.full(9, (np.pi / 2 / 12) * 4 / (4 / 12)), rel=1e-6)
    assert out[:, 0] == pytest.approx(np.full(9, 2 * 10 * np.sin(np.pi / 48) * 12), rel=1e-6)


def test_episodes_are_reproducible():
    spec = EpisodeSpec("OCDrive-Highway-v0", index=3, seed=5, frames=40, image_size=(32, 48))
    a, b = drive_episode(spec), drive_episode(spec)
    for k in a.frames:
        assert np.array_equal(a.frames[k], b.frames[k]), k
    assert a.attrs == b.attrs and a.attrs["location"].startswith("highway/train-")
