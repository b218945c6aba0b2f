"""The learned detector trained for real on frames the world renders: the command, its resume,
and its boxes in the env's observation (``boxes="detector"``)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from safetensors.torch import load_file

import ocdrive_env  # noqa: F401
from ocdrive_agents.perception import train as train_mod
from ocdrive_agents.perception.train import main
from ocdrive_env.errors import OCDriveError
from ocdrive_env.sensors.learned_detector import LearnedDetector, LearnedDetectorConfig
from ocdrive_env.spec import MAX_BOXES

pytestmark = pytest.mark.usefixtures("one_thread")

FLAGS = ["--steps", "6", "--batch", "4", "--every", "2", "--save-every", "3", "--log-every", "2",
         "--width", "8", "8", "16", "16", "--neck", "8", "-q"]


@pytest.fixture(scope="module")
def frames(collect_urban):
    return collect_urban("detector", frames=48, seed=4, episode_s=2.0, workers=1, image_size=(96, 160))


@pytest.fixture(scope="module")
def trained(frames, tmp_path_factory):
    out = tmp_path_factory.mktemp("det") / "run"
    assert main(["--data", str(frames), "--out", str(out), *FLAGS]) == 0
    return out


def test_training_writes_weights_report_and_log(trained, frames):
    report = json.loads((trained / "detector.json").read_text())
    assert report["command_line"].startswith("python -m ocdrive_agents.train_detector --data")
    assert report["data"][0]["directory"] == str(frames) and report["data"][0]["env_id"] == "OCDrive-Urban-v0"
    assert report["train_frames"] + report["val_frames"] <= 48 and report["train_frames"] >= 4
    assert 0.0 < report["score_threshold"] < 1.0
    rows = (trained / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and [r.split(",")[0] for r in rows[1:]] == ["2", "4", "6"]
    assert all(np.isfinite(float(r.split(",")[1])) for r in rows[1:])


def test_an_interrupted_run_resumes_to_the_same_weights(trained, frames, tmp_path, monkeypatch):
    loss = train_mod.centernet_loss
    calls = []

    def interrupt_at_step_4(*a):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return loss(*a)

    monkeypatch.setattr(train_mod, "centernet_loss", interrupt_at_step_4)
    out = tmp_path / "run"
    assert main(["--data", str(frames), "--out", str(out), *FLAGS]) == 130
    assert not (out / "model.safetensors").exists() and (out / "resume.safetensors").exists()
    monkeypatch.setattr(train_mod, "centernet_loss", loss)
    assert main(["--data", str(frames), "--out", str(out), *FLAGS]) == 2          # neither --resume nor --overwrite
    assert main(["--data", str(frames), "--out", str(out), *FLAGS, "--resume"]) == 0
    a, b = load_file(str(trained / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert a.keys() == b.keys() and all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
    other = [f if f != "6" else "8" for f in FLAGS]
    assert main(["--data", str(frames), "--out", str(out), *other, "--resume"]) == 1   # other settings: refused


def test_its_boxes_come_through_the_env_in_the_observation_form(trained):
    cfg = LearnedDetectorConfig(weights=str(trained / "model.safetensors"), score_threshold=1e-3)
    env = gym.make("OCDrive-Urban-v0", boxes="detector", detector=cfg, location="test-0", episode_s=5.0)
    ref = gym.make("OCDrive-Urban-v0", boxes="gt", location="test-0", episode_s=5.0)
    obs, _ = env.reset(seed=3)
    gt_obs, _ = ref.reset(seed=3)
    assert np.array_equal(obs["image"], gt_obs["image"])                 # the same world, another stream
    det = LearnedDetector(cfg)
    for t in range(3):
        assert env.observation_space.contains(obs)
        assert {k: (v.shape, v.dtype) for k, v in obs.items()} == {k: (v.shape, v.dtype) for k, v in gt_obs.items()}
        n = int(obs["box_mask"].sum())
        assert 0 < n <= MAX_BOXES and obs["box_mask"][:n].all() and not obs["box_mask"][n:].any()
        assert not obs["boxes"][n:].any() and not obs["box_score"][n:].any()
        assert np.all(np.diff(obs["box_score"][:n]) <= 0) and np.all(obs["box_score"][:n] >= 1e-3)
        b = obs["boxes"][:n]
        assert np.all(b[:, 2] - b[:, 0] >= 1) and np.all(b[:, 3] - b[:, 1] >= 1)
        direct = det.detect(obs["image"])                             # the env adds nothing, drops nothing
        assert np.array_equal(obs["boxes"][:n], direct.boxes[:n]) and np.array_equal(obs["box_class"][:n],
                                                                                        direct.box_class[:n])
        assert set(env.unwrapped.box_streams()) == {"gt", "noisy"}          # what a dataset records
        streams = env.unwrapped.box_streams(("gt", "noisy", "detector"))
        assert np.array_equal(streams["detector"]["boxes"], obs["boxes"])
        obs, *_ = env.step(4)
        gt_obs, *_ = ref.step(4)
    again = gym.make("OCDrive-Urban-v0", boxes="detector", detector=cfg, location="test-0", episode_s=5.0)
    first, _ = again.reset(seed=3)
    o2, _ = env.reset(seed=3)
    assert all(np.array_equal(first[k], o2[k]) for k in first)          # seeded: the same frames, the same boxes
    assert ref.unwrapped.learned_detector is None and set(ref.unwrapped.box_streams()) == {"gt", "noisy"}


def test_bad_weights_are_one_line_errors(trained, tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    for path, words in ((tmp_path / "none.safetensors", "not found"), (junk, "cannot be read"),
                        (trained / "resume.safetensors", "not a detector's weights")):
        with pytest.raises(OCDriveError, match=words) as e:
            gym.make("OCDrive-Urban-v0", boxes="detector", detector=LearnedDetectorConfig(weights=str(path)))
        assert "\n" not in str(e.value)


def test_a_dataset_without_frames_is_refused(tmp_path):
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "run"), *FLAGS]) == 1


def test_labelling_a_dataset_adds_the_detector_stream_once(trained, frames, tmp_path):
    import shutil

    from ocdrive_agents.data.dataset import open_dataset
    from ocdrive_agents.perception.label import label

    data = tmp_path / "urban"
    shutil.copytree(frames, data)
    weights = str(trained / "model.safetensors")
    assert label(str(data), weights) == (2, 0) and label(str(data), weights) == (0, 2)   # two shards; a rerun: none
    ds = open_dataset(data)
    got = ds.get([0, 5], ["image", "detector_boxes", "detector_box_mask", "detector_box_class", "detector_relevant"])
    det = LearnedDetector(LearnedDetectorConfig(weights=weights))
    for i in range(2):
        d = det.detect(got["image"][i]).padded(MAX_BOXES)
        assert np.array_equal(got["detector_boxes"][i], d["boxes"])
        assert np.array_equal(got["detector_box_mask"][i], d["box_mask"].astype(np.uint8))
    assert got["detector_relevant"].dtype == np.uint8


def test_the_detector_env_passes_gymnasiums_checker(trained):
    from gymnasium.utils.env_checker import check_env

    cfg = LearnedDetectorConfig(weights=str(trained / "model.safetensors"), score_threshold=1e-3)
    check_env(gym.make("OCDrive-Urban-v0", boxes="detector", detector=cfg, location="test-1").unwrapped,
              skip_render_check=True)


def test_evaluate_scores_both_streams_on_the_same_frames(trained, frames, tmp_path):
    from ocdrive_agents.perception.evaluate import main as evaluate

    out = tmp_path / "results"
    assert evaluate(["--data", str(frames), "--weights", str(trained / "model.safetensors"), "--time", "4",
                     "--out", str(out), "-q"]) == 0
    r = json.loads((out / "results.json").read_text())
    d = r["datasets"][0]
    assert d["frames"] == 48 and d["detector"]["all"]["n_gt"] == d["noisy"]["all"]["n_gt"] > 0
    assert set(d["detector"]["by_class_size"]) == {"vehicle", "pedestrian", "traffic_light"}
    assert r["timing"]["frames"] == 4 and r["timing"]["single_ms_median"] > 0
    assert "| vehicle | small |" in (out / "results.md").read_text()
    assert evaluate(["--data", str(tmp_path), "-q"]) == 1                 # not a dataset: one line, exit 1
