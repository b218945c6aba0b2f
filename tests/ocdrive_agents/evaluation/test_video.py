"""Videos and progress bars through the outside libraries: our H.264 writer, the rollout's
``--video``, Gymnasium's ``RecordVideo`` (moviepy) and SB3's ``progress_bar=True`` (rich)."""

from __future__ import annotations

import gymnasium
import imageio_ffmpeg
import numpy as np
import pytest

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_agents.evaluation.rollout import main as rollout_main
from ocdrive_agents.evaluation.video import H264Writer, video_codec

pytestmark = pytest.mark.usefixtures("one_thread")


def _frames(path) -> list[np.ndarray]:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]


def test_h264_writer_round_trips_frames(tmp_path):
    path = tmp_path / "v.mp4"
    rng = np.random.default_rng(0)
    levels = [20, 120, 220]
    with H264Writer(path, fps=12) as w:
        for lv in levels:
            img = np.full((95, 161, 3), lv, np.uint8)           # odd sides: padded to even
            img[10:30, 10:50] = rng.integers(0, 255, 3)
            w.write(img)
    assert video_codec(path) == "h264"
    frames = _frames(path)
    assert len(frames) == 3 and frames[0].shape == (96, 162, 3)
    for f, lv in zip(frames, levels):
        assert abs(float(np.median(f[40:90, 60:150])) - lv) < 4     # lossy, but the same picture


def test_rollout_video_is_h264(tmp_path):
    out = tmp_path / "eval"
    rc = rollout_main(["--expert-pid", "--locations", "urban/test-4", "--rollouts", "1", "--minutes", "0.1",
                       "--video", "--out", str(out)])
    assert rc == 0
    (video,) = sorted((out / "videos").glob("*.mp4"))
    assert video_codec(video) == "h264"
    assert len(_frames(video)) == int(round(0.1 * 60 * 12))


def test_gymnasium_record_video(tmp_path):
    env = gymnasium.make("OCDrive-Urban-v0", render_mode="rgb_array", n_vehicles=6, n_pedestrians=4, episode_s=2.0)
    env = gymnasium.wrappers.RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    shape = env.render().shape
    done = False
    steps = 0
    while not done:
        _, _, term, trunc, _ = env.step(4)
        done, steps = term or trunc, steps + 1
    env.close()
    (video,) = sorted((tmp_path / "videos").glob("*.mp4"))
    assert video_codec(video) == "h264"
    frames = _frames(video)
    assert steps == 24 and len(frames) == steps      # moviepy writes what the wrapper collected
    assert frames[0].shape == shape


def test_sb3_progress_bar(tmp_path, capsys):
    from stable_baselines3 import PPO

    from ocdrive_agents.policies.sb3 import OCDriveExtractor

    env = gymnasium.make("OCDrive-Urban-v0", n_vehicles=4, n_pedestrians=2, episode_s=4.0)
    ppo = PPO("MultiInputPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu",
              policy_kwargs=dict(features_extractor_class=OCDriveExtractor,
                                 features_extractor_kwargs=dict(model="baseline")))
    ppo.learn(total_timesteps=16, progress_bar=True)
    assert ppo.num_timesteps >= 16
    env.close()
