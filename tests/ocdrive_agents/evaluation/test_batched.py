"""Batched closed-loop evaluation: several rollouts driven together, one policy forward pass per
frame, give the records of the rollouts driven one at a time, bit for bit (shipped checkpoints,
real rollouts with take-overs)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ocdrive_agents.drivers import FORWARD_ROWS, PolicyDriver, load_agent
from ocdrive_agents.evaluation.protocol import Protocol, run_rollout, run_rollouts
from ocdrive_agents.evaluation.rollout import batches, run_evaluation
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_env.envs import OCDriveEnv

pytestmark = pytest.mark.usefixtures("one_thread")

#: short clocks, so that a rollout of a few seconds has its incidents and take-overs
SHORT = Protocol(rollouts=3, minutes=0.25, stuck_s=2.0, hard_stuck_s=4.0, takeover_min_s=2.0)


@pytest.fixture(scope="module")
def frames() -> list[dict]:
    """12 observations of the town as the shipped models see them (96 x 160, GT boxes)."""
    out = []
    for seed in (3, 4):
        env = OCDriveEnv(scene="urban", location="test-1", boxes="gt", action_mode="discrete")
        obs, _ = env.reset(seed=seed)
        for a in (3, 3, 4, 3, 2, 3):
            obs, *_ = env.step(a)
            out.append({k: np.array(v) for k, v in obs.items()})
        env.close()
    return out


def test_a_batch_acts_as_each_frame_alone_for_every_model(frames):
    for name in MODEL_NAMES:
        one = load_agent(name, None, "urban", "gt")
        twins = [one] + [one.twin() for _ in frames[1:]]
        alone = [one.act(f, None) for f in frames]
        lasts = []
        for f in frames:
            one.act(f, None)
            lasts.append(one.last)
        together = one.act_together(twins, frames, [None] * len(frames))    # 12 frames: two passes of 8 rows
        assert together == alone, name
        for d, last in zip(twins, lasts):
            assert all(a is None and b is None or torch.equal(a, b) for a, b in zip(d.last, last)), name


def test_a_drop_top_model_batches_both_of_its_passes(frames):
    net = load_agent("sparse", None, "urban", "gt").model
    net.config = net.config.replace(drop_top=2)
    one = PolicyDriver(net)
    twins = [one] + [one.twin() for _ in frames[1:]]
    assert one.act_together(twins, frames, [None] * len(frames)) == [one.act(f, None) for f in frames]


def test_a_cpu_whose_batches_differ_is_caught_and_driven_frame_by_frame(frames, monkeypatch):
    one = load_agent("baseline", None, "urban", "gt")
    alone = [one.act(f, None) for f in frames[:4]]
    real = PolicyDriver._forward

    def position_dependent(self, image, boxes, mask, speed, command):   # kernels that read a row's place
        out = real(self, image, boxes, mask, speed, command)
        return out._replace(logits=out.logits + 1e-3 * torch.arange(len(out.logits))[:, None])

    monkeypatch.setattr(PolicyDriver, "_forward", position_dependent)
    twins = [one] + [one.twin() for _ in range(3)]
    with pytest.warns(UserWarning, match="driven one forward pass each"):
        assert one.act_together(twins, frames[:4], [None] * 4) == alone
    assert not one._together["exact"] and one.act_together(twins, frames[:4], [None] * 4) == alone


def test_rollouts_driven_together_are_the_rollouts_driven_alone():
    agent = load_agent("sparse", None, "urban", "gt")
    starts = [("test-0", 11), ("test-1", 12), ("test-2", 13)]
    alone = [run_rollout(agent, "urban", loc, "gt", seed, SHORT) for loc, seed in starts]
    together = run_rollouts([agent.twin() for _ in starts], "urban", starts, "gt", SHORT)
    assert together == alone
    assert agent._together == {"checked": True, "exact": True}      # one forward pass a frame, checked once
    taken = [r["frames_intervened"] for r in alone]                # take-overs in some rollouts, at other times:
    assert max(taken) > 0 and len(set(taken)) > 1                  # the batch shrinks and grows as it drives


def _metrics(path) -> dict:
    doc = json.loads((path / "metrics.json").read_text())
    for r in doc["rollouts"]:
        r.pop("wall_s"), r.pop("frames_per_s")
    return doc


def test_an_evaluation_gives_the_same_metrics_for_any_batch(tmp_path):
    locations = [("highway", "highway/test-0"), ("highway", "highway/test-1")]
    p = Protocol(rollouts=2, minutes=0.1, stuck_s=2.0, hard_stuck_s=4.0, takeover_min_s=2.0)
    for batch in (1, 3):
        run_evaluation("sparse", locations, "gt", p, tmp_path / f"b{batch}", seed=5, batch=batch, progress=False,
                       incident_frames=False)
    assert _metrics(tmp_path / "b1") == _metrics(tmp_path / "b3")


def test_batches_are_even_over_the_workers_and_keep_to_one_scene():
    class Job:
        def __init__(self, scene):
            self.scene = scene

    jobs = [Job("urban") for _ in range(24)] + [Job("highway") for _ in range(3)]
    sizes = [(b[0].scene, len(b)) for b in batches(jobs, FORWARD_ROWS, 2)]
    assert sizes == [("urban", 6)] * 4 + [("highway", 2), ("highway", 1)]
    assert all(len({j.scene for j in b}) == 1 for b in batches(jobs, 8, 2))
    assert [len(b) for b in batches(jobs[:5], 1, 2)] == [1] * 5
    assert [len(b) for b in batches(jobs[:5], 8, 1)] == [5]
