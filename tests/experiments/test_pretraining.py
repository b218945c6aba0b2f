"""``experiments.pretraining``: the closed-loop difference pooled over training seeds, and the
offline difference bootstrapped over test episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.pretraining import closed_loop, paired
from ocdrive_agents.cli import UsageError


def _evaluation(folder, per_start):
    """A rollout folder whose starts drove ``(interventions, metres)`` each."""
    folder.mkdir()
    rollouts = [{"location": f"urban/seed-{10011 + i}", "rollout": 0, "scene": "urban", "distance_m": m,
                 "interventions": {"stuck": n}, "collisions": {}, "minutes": 2.0} for i, (n, m) in enumerate(per_start)]
    (folder / "metrics.json").write_text(json.dumps({"rollouts": rollouts}))
    return folder


def test_closed_loop_pools_the_seeds_and_pairs_the_starts(tmp_path):
    starts = 8
    s0 = _evaluation(tmp_path / "s0", [(2, 100.0)] * starts)
    s1 = _evaluation(tmp_path / "s1", [(1, 100.0)] * starts)
    p0 = _evaluation(tmp_path / "p0", [(1, 100.0)] * starts)
    p1 = _evaluation(tmp_path / "p1", [(0, 100.0)] * starts)
    d = closed_loop([s0, s1], [p0, p1], "urban")
    assert d["b"] == pytest.approx(1.5) and d["a"] == pytest.approx(0.5)          # per 100 m, pooled over seeds
    assert d["mean"] == pytest.approx(-1.0) and d["starts"] == starts and d["seeds"] == (2, 2)
    assert d["ci_low"] <= -1.0 <= d["ci_high"] < 0
    with pytest.raises(UsageError, match="one scratch and one pretrained"):
        closed_loop([s0], [p0, p1], "urban")
    with pytest.raises(UsageError, match="metrics.json"):
        closed_loop([tmp_path / "none"], [p0], "urban")


def test_offline_difference_is_bootstrapped_over_episodes():
    episode = np.repeat(np.arange(6), 50)
    a = np.full(300, 4.0)
    b = a + np.where(episode < 3, -0.2, -0.4)         # pretrained better in every episode
    d = paired(a, b, episode)
    assert d["mean"] == pytest.approx(-0.3) and d["episodes"] == 6
    assert -0.4 <= d["ci_low"] < d["ci_high"] <= -0.2
