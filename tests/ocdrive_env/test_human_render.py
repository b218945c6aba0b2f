"""``render_mode="human"`` (issue 29, item 1): a real pygame window on a virtual X display (Xvfb),
whose pixels, read back from the X server's own framebuffer, are the camera with its boxes and
the top-down map that ``render_mode="rgb_array"`` gives for the same seed and actions; at the
env's frame rate; closed by ``close()`` or its close button; one line on a machine without a
display. The window tests skip, saying so, where Xvfb is not installed."""

from __future__ import annotations

import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_env import ENV_IDS, FRAME_HZ, OCDriveError

ACTIONS = (3, 3, 4, 3, 0, 3)
SEED = 3


def _rgb_array_views(env_id: str) -> list[np.ndarray]:
    """``render()`` of an ``rgb_array`` env after reset and after each of :data:`ACTIONS`."""
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=SEED)
    views = [env.render()]
    for a in ACTIONS:
        env.step(a)
        views.append(env.render())
    env.close()
    return views


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_both_envs_declare_human_at_their_frame_rate(env_id):
    meta = gym.make(env_id).metadata
    assert {"human", "rgb_array"} <= set(meta["render_modes"]) and meta["render_fps"] == FRAME_HZ


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_the_window_shows_the_camera_and_the_map_at_the_frame_rate(env_id, x_display):
    want = _rgb_array_views(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # no HumanRendering fallback, no warning
        env = gym.make(env_id, render_mode="human")
    assert "HumanRendering" not in str(env)
    env.reset(seed=SEED)
    where = x_display.find(want[0])
    assert where is not None, "the window does not show the env's rgb_array view after reset"
    start = time.perf_counter()
    for k, a in enumerate(ACTIONS, start=1):
        obs, *_ = env.step(a)
    elapsed = time.perf_counter() - start
    assert elapsed >= (len(ACTIONS) - 1) / FRAME_HZ, "the window ran faster than the env's frame rate"
    assert env.render() is None                    # human mode draws, returns nothing
    x, y = where
    assert x_display.find(want[-1]) == where       # the last step's view, in the same place
    shown = x_display.grab()[y:y + want[-1].shape[0], x:x + want[-1].shape[1]]
    u = env.unwrapped
    H, W = u.camera_config.height_px, u.camera_config.width_px
    camera, top = shown[:, :3 * W], shown[:, 3 * W:]
    assert np.array_equal(top, u.top_down(3 * H)), "the right of the window is the top-down map"
    seen = camera[1::3, 1::3] == obs["image"]      # the camera, scaled 3x, but for the boxes and the text on it
    assert seen.all(axis=2).mean() > 0.9 and top.std() > 10 and camera.std() > 10
    env.close()
    assert u._viewer.closed
    deadline = time.monotonic() + 5
    while x_display.find(want[-1], timeout_s=0) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert x_display.find(want[-1], timeout_s=0) is None, "close() left the window on the screen"
    env.close()                                    # again: nothing


def test_the_close_button_closes_the_window_and_the_env_drives_on(x_display):
    env = gym.make("OCDrive-Urban-v0", render_mode="human")
    env.reset(seed=SEED)
    viewer = env.unwrapped._viewer
    viewer.pg.event.post(viewer.pg.event.Event(viewer.pg.QUIT))
    env.step(3)
    assert viewer.closed and env.render() is None
    obs, *_ = env.step(3)
    assert obs["image"].shape == (96, 160, 3)
    env.close()


def test_a_machine_without_a_display_is_one_line_when_the_env_is_made(no_display, monkeypatch):
    for env_id in sorted(ENV_IDS):
        with pytest.raises(OCDriveError, match=r"render_mode='human' needs a display; neither DISPLAY") as err:
            gym.make(env_id, render_mode="human")
        assert "\n" not in str(err.value) and "rgb_array" in str(err.value)
    monkeypatch.setenv("DISPLAY", ":4321")         # a display nobody serves
    with pytest.raises(OCDriveError, match=r"needs a display; pygame cannot open one") as err:
        gym.make("OCDrive-Urban-v0", render_mode="human")
    assert "\n" not in str(err.value)
    gym.make("OCDrive-Urban-v0", render_mode="rgb_array").close()     # the other modes need none
