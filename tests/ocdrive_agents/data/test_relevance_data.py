"""The expert's relevant object in datasets: the relevant_id, gt_relevant and noisy_relevant
columns of demonstrations and DAgger episodes, Dataset.has_relevance / relevance, older
datasets without them, and the Minari export's infos."""

import numpy as np
import pytest

from ocdrive_agents.dagger.mixture import MixtureSpec, after_collision, drive_mixture_episode, make_mixture_env
from ocdrive_agents.data.dataset import RELEVANCE_FIELDS, DatasetError, open_dataset
from ocdrive_agents.data.manifest import write_manifest
from ocdrive_agents.data.shards import ShardWriter, shard_name
from ocdrive_agents.data.episodes import FRAME_FIELDS, EpisodeSpec, drive_episode, episode_seconds
from ocdrive_agents.drivers import ConstantDriver
from ocdrive_env.world.signal_heads import HEAD_ID_BASE

SIZE = (48, 80)
FRAMES = 180


@pytest.fixture(scope="module")
def episode():
    """A town demonstration that waits at a red light (seed 11) and follows road users."""
    return drive_episode(EpisodeSpec("OCDrive-Urban-v0", index=0, seed=11, frames=FRAMES, image_size=SIZE))


def _write(directory, episode):
    directory.mkdir(parents=True)
    with ShardWriter(directory / shard_name(0), attrs={"env_id": "OCDrive-Urban-v0"}) as w:
        w.write(episode)
    n = len(episode)
    write_manifest(directory, {"kind": "collection", "env_id": "OCDrive-Urban-v0", "scene": "urban",
                               "image_size": list(SIZE), "frames_requested": n, "n_frames": n, "n_episodes": 1,
                               "n_shards": 1, "complete": True,
                               "shards": [{"file": shard_name(0), "frames": n, "episodes": 1, "first_episode": 0}]})
    return directory


@pytest.fixture(scope="module")
def dirs(episode, tmp_path_factory):
    root = tmp_path_factory.mktemp("relevance")
    old = type(episode)({k: v for k, v in episode.frames.items() if k not in RELEVANCE_FIELDS}, episode.attrs)
    return _write(root / "new", episode), _write(root / "old", old)


def test_columns_are_recorded_with_their_types(episode):
    f = episode.frames
    assert set(RELEVANCE_FIELDS) <= set(f) <= set(FRAME_FIELDS)
    assert f["relevant_id"].dtype == np.int64 and f["relevant_id"].shape == (FRAMES,)
    for stream in ("gt", "noisy"):
        assert f[f"{stream}_relevant"].dtype == np.uint8 and f[f"{stream}_relevant"].shape == (FRAMES, 32)
        assert set(np.unique(f[f"{stream}_relevant"])) <= {0, 1}


def test_relevant_rows_agree_with_the_boxes(episode):
    f = episode.frames
    rid = f["relevant_id"]
    gt, noisy = f["gt_relevant"].astype(bool), f["noisy_relevant"].astype(bool)
    assert not gt[rid < 0].any() and not noisy[rid < 0].any()                 # none: no rows
    assert not (gt & ~f["gt_box_mask"].astype(bool)).any()                    # only real boxes
    assert not (noisy & ~f["noisy_box_mask"].astype(bool)).any()
    light = rid >= HEAD_ID_BASE
    assert light.sum() >= 20 and (gt[light].any(axis=1)).sum() >= 10          # waits at a light in view
    assert (f["gt_box_class"][light][gt[light]] == 2).all()                   # its rows are light heads
    user = (rid >= 0) & ~light
    assert user.any()
    assert (f["gt_box_class"][user][gt[user]] <= 1).all()                     # vehicles or pedestrians
    assert (gt[light].sum(axis=1) <= 2).all()                                 # a signal has two heads
    # a detection of the object exists only where its GT box is among the rows (K is not full here)
    assert not (noisy.any(axis=1) & ~gt.any(axis=1) & (f["gt_box_mask"].sum(axis=1) < 32)).any()
    assert noisy.any(axis=1).sum() >= 5


def test_dataset_reads_them_and_an_old_dataset_still_opens(episode, dirs):
    new, old = open_dataset(dirs[0]), open_dataset(dirs[1])
    assert new.has_relevance and not old.has_relevance and old.has_commands
    idx = np.array([3, 0, FRAMES - 1, 100])
    got = new.relevance(idx)
    assert set(got) == set(RELEVANCE_FIELDS)
    for name in RELEVANCE_FIELDS:
        np.testing.assert_array_equal(got[name], episode.frames[name][idx])
    assert "relevant_id" not in old[0] and len(old) == FRAMES
    np.testing.assert_array_equal(old.get([5], ["gt_boxes"])["gt_boxes"], new.get([5], ["gt_boxes"])["gt_boxes"])
    with pytest.raises(DatasetError, match="collected before relevant objects"):
        old.relevance([0])


def test_a_dagger_episode_records_the_experts_relevant_object():
    spec = MixtureSpec(env_id="OCDrive-Urban-v0", index=0, seed=11, frames=120, round=1, beta=0.5, image_size=SIZE)
    ep = drive_mixture_episode(spec, ConstantDriver())
    f = ep.frames
    env = make_mixture_env(spec)
    _, info = env.reset(seed=spec.seed, options={"location": spec.location,
                                                 "episode_s": episode_seconds(spec.frames)})
    named = 0
    for t in range(len(ep)):
        assert f["relevant_id"][t] == info["relevant_id"], t
        rows = env.relevant_rows(env.expert_relevant)
        np.testing.assert_array_equal(f["gt_relevant"][t], rows["gt"].astype(np.uint8))
        np.testing.assert_array_equal(f["noisy_relevant"][t], rows["noisy"].astype(np.uint8))
        if info["relevant_box"] >= 0:
            named += 1
            assert f["gt_relevant"][t][info["relevant_box"]] == 1
        _, _, _, _, info = env.step(f["executed_command"][t])
        if info["new_collision"]:
            after_collision(env, info)
    assert named >= 5


def test_minari_infos_carry_the_relevant_object(dirs, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    from ocdrive_agents.data.export import main as export_main

    assert export_main(["--to", "minari", "--data", str(dirs[0]), "--dataset-id", "ocdrive/rel-test-v0",
                        "--boxes", "noisy", "--root", str(tmp_path), "--quiet"]) == 0
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ep = next(iter(minari.load_dataset("ocdrive/rel-test-v0").iterate_episodes()))
    ds = open_dataset(dirs[0])
    rows = ds.relevance(np.arange(len(ds)))
    np.testing.assert_array_equal(ep.infos["relevant_id"], rows["relevant_id"])
    np.testing.assert_array_equal(ep.infos["relevant"], rows["noisy_relevant"])
