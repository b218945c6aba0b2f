"""How a job's frames are cut into episodes and its episodes grouped into shards.

One rule for every writer of shards: the collection (:func:`ocdrive_agents.data.collect.plan_shards`)
and each DAgger round (:func:`ocdrive_agents.dagger.collection.plan_round`). ``frames`` are cut
into episodes of ``episode_frames`` frames (the last one shorter), and consecutive episodes are
grouped ``E`` to a shard: ``E`` is the number that makes about :data:`SHARD_TARGET_FRAMES`
frames, lowered so that a job has at least :data:`MIN_SHARDS` shards when it has that many
episodes (so small jobs still spread over the workers).
"""

from __future__ import annotations

import math
from typing import Sequence, TypeVar

SHARD_TARGET_FRAMES = 3600    # a shard holds about this many frames (5 min of driving) ...
MIN_SHARDS = 16               # ... but a job is cut into at least this many shards when it can be

T = TypeVar("T")


def episode_lengths(frames: int, episode_frames: int) -> list[int]:
    """The frames of each episode of a job of ``frames`` frames: ``episode_frames`` each, the last
    one shorter when they do not divide evenly (``ceil(frames / episode_frames)`` episodes)."""
    n = math.ceil(frames / episode_frames)
    return [episode_frames if i < n - 1 else frames - episode_frames * (n - 1) for i in range(n)]


def episodes_per_shard(n_episodes: int, episode_frames: int) -> int:
    """How many consecutive episodes of ``episode_frames`` frames go into one shard of a job of
    ``n_episodes`` episodes (see the module docstring)."""
    per_shard = max(1, round(SHARD_TARGET_FRAMES / episode_frames))
    return max(1, min(per_shard, math.ceil(n_episodes / MIN_SHARDS)))


def group_shards(episodes: Sequence[T], episode_frames: int) -> list[list[T]]:
    """``episodes`` (a job's, in order) grouped into shards of :func:`episodes_per_shard` each."""
    per_shard = episodes_per_shard(len(episodes), episode_frames)
    return [list(episodes[a:a + per_shard]) for a in range(0, len(episodes), per_shard)]


__all__ = ["SHARD_TARGET_FRAMES", "MIN_SHARDS", "episode_lengths", "episodes_per_shard", "group_shards"]
