"""Collecting one DAgger round: its episodes planned from the settings, driven by the
expert/learner mixture in worker processes, written as shards of the aggregate.

Episode ``j`` of round ``i`` is seeded by ``SeedSequence([seed, i, j])`` (location, traffic,
route, and the per-frame coin of who acts), so a round does not depend on the number of
workers. Episodes are grouped into shards of consecutive episodes by the collection's rule
(:mod:`ocdrive_agents.data.plan`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ocdrive_agents.dagger.config import DaggerConfig
from ocdrive_agents.dagger.mixture import DaggerError, MixtureSpec, drive_mixture_episode, drive_mixture_episodes, make_mixture_env
from ocdrive_agents.dagger.schedule import beta_schedule
from ocdrive_agents.data.shards import ShardWriter, shard_name
from ocdrive_agents.data.plan import episode_lengths, group_shards
from ocdrive_agents.drivers import FORWARD_ROWS, PolicyDriver
from ocdrive_agents.perception.label import STAMP, weights_digest
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents import backends
from ocdrive_agents.workers import start_pool

ENTRY_KEYS = ("file", "frames", "episodes", "first_episode", "round")
"""What the aggregate's manifest lists of each shard."""
EPISODES_TOGETHER = FORWARD_ROWS
"""Learner episodes a worker drives together (one batched forward pass a frame, filling
:data:`~ocdrive_agents.drivers.FORWARD_ROWS`); the shards are the same for any number."""


# ------------------------------------------------------------------------------ the plan
def episode_seed(seed: int, round_index: int, j: int) -> int:
    """The seed of episode ``j`` of round ``round_index`` of a run with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(round_index), int(j)]).generate_state(1, np.uint32)[0])


def plan_round(cfg: DaggerConfig, round_index: int, first_episode: int,
               record_detector: bool = False) -> list[list[MixtureSpec]]:
    """Round ``round_index``'s episodes, grouped into shards of consecutive episodes (as collection does).

    ``cfg.frames_per_round`` frames in episodes of ``cfg.episode_frames`` (the last one
    shorter), numbered from ``first_episode``; ``record_detector``: they record the learned
    detector's columns too (:attr:`~ocdrive_agents.dagger.mixture.MixtureSpec.record_detector`)."""
    beta = beta_schedule(cfg.beta, cfg.beta_param, round_index, cfg.rounds)
    specs = [MixtureSpec(env_id=cfg.env_id, index=first_episode + j, seed=episode_seed(cfg.seed, round_index, j),
                         frames=frames, round=round_index, beta=beta, image_size=tuple(cfg.image_size), boxes=cfg.boxes,
                         takeover_s=float(cfg.takeover_s), record_detector=bool(record_detector))
             for j, frames in enumerate(episode_lengths(cfg.frames_per_round, cfg.episode_frames))]
    return group_shards(specs, cfg.episode_frames)


# ------------------------------------------------------------------------------ the workers
_WORKER: dict = {}


def _load_learner(checkpoint: str) -> PolicyDriver:
    model, _ = load_checkpoint(checkpoint)
    return PolicyDriver(model)


def _init_worker(checkpoint: str) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER["learner"] = _load_learner(checkpoint)


def _stamp(env) -> str:
    """The SHA-256 of the detector weights ``env`` drove with (its episodes are driven: the detector is loaded)."""
    det = env.learned_detector
    if det is None:
        raise DaggerError("the episodes recorded the learned detector's boxes but the env has no detector; "
                          "this is a bug, please report it")
    stamps = _WORKER.setdefault("stamps", {})
    if det.meta["path"] not in stamps:
        stamps[det.meta["path"]] = weights_digest(det)
    return stamps[det.meta["path"]]


def _collect_shard(task: tuple[str, list[MixtureSpec]]) -> dict:
    """Drive a group of episodes and write them as one shard; returns its manifest entry + stats."""
    return _collect_shards([task])[0]


def _collect_shards(tasks: list[tuple[str, list[MixtureSpec]]]) -> list[dict]:
    """Drive the episodes of several shards together (:func:`~ocdrive_agents.dagger.mixture.drive_mixture_episodes`:
    one batched forward pass of the learner per frame, each episode in an env of its own, kept by
    the worker) and write each shard; returns their manifest entries + stats, each shard's the
    one :func:`_collect_shard` gives it alone but for ``seconds`` (from the group's start to this shard written)."""
    learner = _WORKER["learner"]
    specs = [spec for _, mine in tasks for spec in mine]
    envs = _WORKER.setdefault("envs", [])
    while len(envs) < len(specs):
        envs.append(make_mixture_env(specs[0]))
    learners = [learner] + [learner.twin() if isinstance(learner, PolicyDriver) else learner for _ in specs[1:]]
    t0 = time.perf_counter()
    episodes = iter([drive_mixture_episode(specs[0], learner, env=envs[0])] if len(specs) == 1
                    else drive_mixture_episodes(specs, learners, envs[:len(specs)]))
    out = []
    for path, mine in tasks:
        learner_frames = collisions = 0
        takeovers: dict[str, int] = {}
        driven_m = 0.0
        attrs = {"env_id": mine[0].env_id, "round": int(mine[0].round)}
        if mine[0].record_detector:            # the weights its detector columns came from, as labelling stamps them
            attrs[STAMP] = _stamp(envs[0])
        with ShardWriter(path, attrs=attrs) as writer:
            for _ in mine:
                ep = next(episodes)
                writer.write(ep)
                learner_frames += int((~ep.frames["expert_acted"]).sum())
                collisions += int(np.sum(np.diff(ep.frames["collision"].astype(np.int8), prepend=0) > 0))
                for cause, n in ep.attrs.get("takeovers", {}).items():
                    takeovers[cause] = takeovers.get(cause, 0) + int(n)
                driven_m += float(ep.attrs.get("driven_m", 0.0))
        out.append({"file": Path(path).name, "frames": sum(s.frames for s in mine), "episodes": len(mine),
                    "first_episode": mine[0].index, "round": int(mine[0].round), "learner_frames": learner_frames,
                    "collisions": collisions, "takeovers": takeovers, "driven_m": driven_m,
                    "seconds": time.perf_counter() - t0})
    return out


def shard_groups(tasks: list, together: int, workers: int) -> list[list]:
    """Consecutive shards ``tasks`` (``(path, specs)``) in groups a worker drives together: about
    ``together`` episodes each, at least one shard, as many groups as ``workers`` keep busy (the
    count rounded up to a multiple of ``workers``, at most one group per shard)."""
    if not tasks:
        return []
    episodes = sum(len(specs) for _, specs in tasks)
    n = -(-episodes // max(int(together), 1))
    n = min(len(tasks), -(-n // max(int(workers), 1)) * max(int(workers), 1))
    size = -(-len(tasks) // n)
    return [list(tasks[i:i + size]) for i in range(0, len(tasks), size)]


def _relocate_shard(task: tuple[str, list[MixtureSpec]], folder: Path) -> tuple[str, list[MixtureSpec]]:
    path, specs = task
    return str(folder / Path(path).name), specs


def _relocate_shards(tasks: list, folder: Path) -> list:
    return [_relocate_shard(task, folder) for task in tasks]


def _run_tasks(tasks: list, checkpoint: Path, workers: int, progress: bool, desc: str,
               together: int | None = None) -> list[dict]:
    """Run :func:`_collect_shards` over ``tasks`` in groups of about ``together`` episodes
    (default :data:`EPISODES_TOGETHER`; :func:`shard_groups`; in a pool of ``workers`` spawned
    processes when more than one); returns the results in the order of ``tasks``, the same for
    any ``together``."""
    together = EPISODES_TOGETHER if together is None else together
    total = sum(sum(s.frames for s in specs) for _, specs in tasks)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", dynamic_ncols=True, disable=not progress)
    results = []
    backend = backends.current()
    try:
        if backend.is_ray:
            tasks = [(str(Path(p).absolute()), specs) for p, specs in tasks]       # Ray workers have their own cwd
            for group in backends.map_unordered(_collect_shards, shard_groups(tasks, together, workers), backend,
                                                workers, initializer=_init_worker,
                                                initargs=(str(Path(checkpoint).absolute()),),
                                                relocate=_relocate_shards, out=Path(tasks[0][0]).parent):
                results += group
                bar.update(sum(res["frames"] for res in group))
        elif workers > 1 and len(tasks) > 1:
            n = min(workers, len(tasks))
            with start_pool(n, initializer=_init_worker, initargs=(str(checkpoint),)) as pool:
                for group in pool.imap_unordered(_collect_shards, shard_groups(tasks, together, n)):
                    results += group
                    bar.update(sum(res["frames"] for res in group))
        else:
            _WORKER.clear()
            _WORKER["learner"] = _load_learner(str(checkpoint))
            try:
                for group in shard_groups(tasks, together, 1):
                    res = _collect_shards(group)
                    results += res
                    bar.update(sum(r["frames"] for r in res))
            finally:
                _WORKER.clear()
    finally:
        bar.close()
    order = {Path(p).name: k for k, (p, _) in enumerate(tasks)}
    return sorted(results, key=lambda r: order[r["file"]])


def collect_round(cfg: DaggerConfig, round_index: int, data_dir: Path, next_shard: int, next_episode: int,
                  learner: Path, progress: bool, record_detector: bool = False) -> tuple[list[dict], dict, int, int]:
    """Collect round ``round_index`` (>= 1) into ``data_dir`` with the learner of the checkpoint
    directory ``learner``; shards are numbered from ``next_shard``, episodes from ``next_episode``.
    ``record_detector``: the shards also record the learned detector's columns, stamped with its
    weights as :func:`~ocdrive_agents.perception.label.label` stamps a labelled shard.

    Returns ``(manifest entries, stats, next_shard, next_episode)``; stats: ``frames``,
    ``episodes``, ``learner_frames``, ``collisions`` (new contacts), ``beta`` and, with take-overs
    (``cfg.takeover_s > 0``), ``takeovers`` (the incidents of the mixture's driving, by cause)
    and ``driven_m`` (its distance outside take-overs).
    """
    plan = plan_round(cfg, round_index, next_episode, record_detector)
    tasks = [(str(data_dir / shard_name(next_shard + k)), specs) for k, specs in enumerate(plan)]
    res = _run_tasks(tasks, learner, cfg.workers, progress, f"round {round_index} collect")
    entries = [{k: x[k] for k in ENTRY_KEYS} for x in res]
    stats = {"frames": sum(x["frames"] for x in res), "episodes": sum(x["episodes"] for x in res),
             "learner_frames": sum(x["learner_frames"] for x in res),
             "collisions": sum(x["collisions"] for x in res),
             "beta": beta_schedule(cfg.beta, cfg.beta_param, round_index, cfg.rounds)}
    if cfg.takeover_s > 0:
        causes = sorted({c for x in res for c in x["takeovers"]})
        stats["takeovers"] = {c: sum(x["takeovers"].get(c, 0) for x in res) for c in causes}
        stats["driven_m"] = round(sum(x["driven_m"] for x in res), 2)
    return entries, stats, next_shard + len(plan), next_episode + sum(len(s) for s in plan)


__all__ = ["episode_seed", "plan_round", "collect_round", "ENTRY_KEYS"]
