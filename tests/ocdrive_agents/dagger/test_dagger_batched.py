"""DAgger's learner episodes driven together (one batched forward pass of the learner per frame)
are the episodes driven one at a time, bit for bit, and so are the shards a round writes (on
ground-truth boxes, and on the learned detector's, recorded as they drive)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from ocdrive_agents.dagger import collection
from ocdrive_agents.dagger.mixture import MixtureSpec, drive_mixture_episode, drive_mixture_episodes
from ocdrive_agents.drivers import SHIPPED, load_agent

pytestmark = pytest.mark.usefixtures("one_thread")
CHECKPOINT = SHIPPED / "urban-sparse-gt"         # a trained learner (96 x 160, GT boxes)


def _specs(n: int, frames: int = 48, boxes: str = "gt") -> list[MixtureSpec]:
    return [MixtureSpec(env_id="OCDrive-Urban-v0", index=j, seed=40 + j, frames=frames, round=1, beta=0.4,
                        image_size=(96, 160), takeover_s=1.0 if j % 2 else 0.0, boxes=boxes,
                        record_detector=boxes == "detector") for j in range(n)]


@pytest.mark.parametrize("boxes", ["gt", "detector"])
def test_episodes_driven_together_are_the_episodes_driven_alone(boxes):
    learner = load_agent("sparse", CHECKPOINT, "urban", "gt")
    specs = _specs(3, 36, boxes)
    alone = [drive_mixture_episode(s, learner) for s in specs]
    together = drive_mixture_episodes(specs, [learner] + [learner.twin() for _ in specs[1:]])
    assert learner._together == {"checked": True, "exact": True}
    for a, b in zip(alone, together):
        assert a.attrs == b.attrs and a.frames.keys() == b.frames.keys()
        assert all(np.array_equal(a.frames[k], b.frames[k]) for k in a.frames), a.attrs["seed"]
    assert any(not ep.frames["expert_acted"].all() for ep in alone)          # the learner drove
    assert ("detector_boxes" in alone[0].frames) == (boxes == "detector")


def _shard(path) -> dict:
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        return out


@pytest.mark.parametrize("boxes", ["gt", "detector"])
def test_a_round_writes_the_same_shards_for_any_number_driven_together(tmp_path, boxes):
    tasks = {n: [(str(tmp_path / f"t{n}" / f"shard-{k}.h5"), [spec]) for k, spec in enumerate(_specs(3, 24, boxes))]
             for n in (1, 3)}
    results = {}
    for n, mine in tasks.items():
        (tmp_path / f"t{n}").mkdir()
        results[n] = [{k: v for k, v in r.items() if k != "seconds"}
                      for r in collection._run_tasks(mine, CHECKPOINT, 1, False, "test", together=n)]
    assert results[1] == results[3]
    for (a, _), (b, _) in zip(tasks[1], tasks[3]):
        x, y = _shard(a), _shard(b)
        assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
        assert ("frames/detector_boxes" in x) == (boxes == "detector")


def test_shard_groups_fill_the_batch_and_keep_the_workers_busy():
    tasks = [(f"s{k}", [k]) for k in range(9)]
    assert [len(g) for g in collection.shard_groups(tasks, 8, 2)] == [5, 4]
    assert [len(g) for g in collection.shard_groups(tasks, 8, 1)] == [5, 4]       # 9 episodes: 2 batches of 8 rows
    assert [len(g) for g in collection.shard_groups(tasks, 1, 2)] == [1] * 9
    assert sum(collection.shard_groups(tasks, 3, 2), []) == tasks
