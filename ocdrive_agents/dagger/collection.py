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
from ocdrive_agents.dagger.mixture import MixtureSpec, drive_mixture_episode, make_mixture_env
from ocdrive_agents.dagger.schedule import beta_schedule
from ocdrive_agents.data.shards import ShardWriter, shard_name
from ocdrive_agents.data.plan import episode_lengths, group_shards
from ocdrive_agents.drivers import PolicyDriver
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents import backends
from ocdrive_agents.workers import start_pool

ENTRY_KEYS = ("file", "frames", "episodes", "first_episode", "round")
"""What the aggregate's manifest lists of each shard."""


# ------------------------------------------------------------------------------ the plan
def episode_seed(seed: int, round_index: int, j: int) -> int:
    """The seed of episode ``j`` of round ``round_index`` of a run with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(round_index), int(j)]).generate_state(1, np.uint32)[0])


def plan_round(cfg: DaggerConfig, round_index: int, first_episode: int) -> list[list[MixtureSpec]]:
    """Round ``round_index``'s episodes, grouped into shards of consecutive episodes (as collection does).

    ``cfg.frames_per_round`` frames in episodes of ``cfg.episode_frames`` (the last one
    shorter), numbered from ``first_episode``."""
    beta = beta_schedule(cfg.beta, cfg.beta_param, round_index, cfg.rounds)
    specs = [MixtureSpec(env_id=cfg.env_id, index=first_episode + j, seed=episode_seed(cfg.seed, round_index, j),
                         frames=frames, round=round_index, beta=beta, image_size=tuple(cfg.image_size), boxes=cfg.boxes,
                         takeover_s=float(cfg.takeover_s))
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


def _collect_shard(task: tuple[str, list[MixtureSpec]]) -> dict:
    """Drive a group of episodes and write them as one shard; returns its manifest entry + stats."""
    path, specs = task
    learner = _WORKER["learner"]
    env = _WORKER.get("env")
    if env is None:
        env = _WORKER["env"] = make_mixture_env(specs[0])
    learner_frames = collisions = 0
    takeovers: dict[str, int] = {}
    driven_m = 0.0
    t0 = time.perf_counter()
    with ShardWriter(path, attrs={"env_id": specs[0].env_id, "round": int(specs[0].round)}) as writer:
        for spec in specs:
            ep = drive_mixture_episode(spec, learner, env=env)
            writer.write(ep)
            learner_frames += int((~ep.frames["expert_acted"]).sum())
            collisions += int(np.sum(np.diff(ep.frames["collision"].astype(np.int8), prepend=0) > 0))
            for cause, n in ep.attrs.get("takeovers", {}).items():
                takeovers[cause] = takeovers.get(cause, 0) + int(n)
            driven_m += float(ep.attrs.get("driven_m", 0.0))
    return {"file": Path(path).name, "frames": sum(s.frames for s in specs), "episodes": len(specs),
            "first_episode": specs[0].index, "round": int(specs[0].round), "learner_frames": learner_frames,
            "collisions": collisions, "takeovers": takeovers, "driven_m": driven_m,
            "seconds": time.perf_counter() - t0}


def _relocate_shard(task: tuple[str, list[MixtureSpec]], folder: Path) -> tuple[str, list[MixtureSpec]]:
    path, specs = task
    return str(folder / Path(path).name), specs


def _run_tasks(tasks: list, checkpoint: Path, workers: int, progress: bool, desc: str) -> list[dict]:
    """Run :func:`_collect_shard` over ``tasks`` (in a pool of ``workers`` spawned processes when
    more than one); returns the results in the order of ``tasks``."""
    total = sum(sum(s.frames for s in specs) for _, specs in tasks)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", dynamic_ncols=True, disable=not progress)
    results = []
    backend = backends.current()
    try:
        if backend.is_ray:
            tasks = [(str(Path(p).absolute()), specs) for p, specs in tasks]       # Ray workers have their own cwd
            for res in backends.map_unordered(_collect_shard, tasks, backend, workers, initializer=_init_worker,
                                              initargs=(str(Path(checkpoint).absolute()),),
                                              relocate=_relocate_shard, out=Path(tasks[0][0]).parent):
                results.append(res)
                bar.update(res["frames"])
        elif workers > 1 and len(tasks) > 1:
            with start_pool(min(workers, len(tasks)), initializer=_init_worker, initargs=(str(checkpoint),)) as pool:
                for res in pool.imap_unordered(_collect_shard, tasks):
                    results.append(res)
                    bar.update(res["frames"])
        else:
            _WORKER.clear()
            _WORKER["learner"] = _load_learner(str(checkpoint))
            try:
                for task in tasks:
                    res = _collect_shard(task)
                    results.append(res)
                    bar.update(res["frames"])
            finally:
                _WORKER.clear()
    finally:
        bar.close()
    order = {Path(p).name: k for k, (p, _) in enumerate(tasks)}
    return sorted(results, key=lambda r: order[r["file"]])


def collect_round(cfg: DaggerConfig, round_index: int, data_dir: Path, next_shard: int, next_episode: int,
                  learner: Path, progress: bool) -> tuple[list[dict], dict, int, int]:
    """Collect round ``round_index`` (>= 1) into ``data_dir`` with the learner of the checkpoint
    directory ``learner``; shards are numbered from ``next_shard``, episodes from ``next_episode``.

    Returns ``(manifest entries, stats, next_shard, next_episode)``; stats: ``frames``,
    ``episodes``, ``learner_frames``, ``collisions`` (new contacts), ``beta`` and, with take-overs
    (``cfg.takeover_s > 0``), ``takeovers`` (the incidents of the mixture's driving, by cause)
    and ``driven_m`` (its distance outside take-overs).
    """
    plan = plan_round(cfg, round_index, next_episode)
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
