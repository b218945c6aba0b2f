"""DAgger (Ross et al. 2011): ``python -m ocdrive_agents.dagger --model sparse --env OCDrive-Urban-v0 --out runs/dagger``.

Round 0 is behavioural cloning on expert data: an existing dataset (``--data``; with
``--round0-checkpoint`` also its already-trained BC run) or ``--round0-frames`` collected here
by :func:`ocdrive_agents.collect.collect`. Each round ``i = 1 .. --rounds`` then

1. **rolls out the mixture** on training locations: every frame, with probability ``beta_i`` the
   expert's continuous command is executed, otherwise the learner's (round ``i - 1``'s model)
   discrete action through the env's shared PID controller (reset at every hand-over from the
   expert to the learner); no noise injection;
2. **labels** every visited frame with the privileged expert's discretised action for that
   state (the env's ``expert_labels=True``: ``info["expert_action"]`` is computed for the state
   the observation shows, whoever drives);
3. **aggregates**: appends the ``--frames-per-round`` frames to ``<out>/data`` and, with
   ``--max-frames``, drops frames of the oldest round first (a seeded random subset of its
   episodes, the last one trimmed at its end) until the aggregate fits;
4. **retrains**: ``--retrain continue`` (default) starts from round ``i - 1``'s weights and
   trains ``--round-epochs`` epochs on the aggregate; ``--retrain scratch`` trains a fresh model
   for ``--epochs``;
5. **evaluates** closed loop on the env's held-out locations (``--eval-rollouts`` x
   ``--eval-minutes`` per location, the protocol of :mod:`ocdrive_agents.evaluate`).

Beta schedules (round 0 is pure expert data, ``beta_0 = 1``; every value clamped to [0, 1]):

* ``linear``: ``beta_i = max(0, 1 - i / N)``, ``N = --beta-param`` (> 0; default ``--rounds``,
  so the last round is the learner alone). E.g. 3 rounds: 1, 2/3, 1/3, 0.
* ``exponential``: ``beta_i = p ** i``, ``p = --beta-param`` in [0, 1] (default 0.5):
  1, 0.5, 0.25, 0.125, ...

Episodes are ``--episode-s`` long; episode ``j`` of round ``i`` is seeded by
``SeedSequence([--seed, i, j])`` (location, traffic, route, and the per-frame coin of who acts),
so a run is reproducible and does not depend on ``--workers``.

Output layout of ``--out``::

    data/                the aggregate dataset (open_dataset / train read it unchanged): the
                         fields of ocdrive_agents.episodes.FRAME_FIELDS plus, per frame, `round`
                         (int16), `expert_acted` (bool) and `learner_action` (int8, -1 when the
                         expert acted); round-0 shards are copies of --data with those columns
                         added (round 0, expert_acted true). manifest.json lists per shard its
                         round and per round what was collected and dropped.
    round-<i>/           the training run of round i (a checkpoint for models.load_checkpoint,
                         train.json, metrics.csv); round-0/ may be a copy of --round0-checkpoint
    round-<i>/eval/      its closed-loop evaluation (metrics.json as python -m ocdrive_agents.rollout)
    dagger.json          settings + under "rounds" one row per finished round (beta, frames collected, share of
                         frames the learner drove, aggregate size, validation loss/accuracy,
                         interventions/collisions per 100 m and distance between interventions
                         with 95% intervals)
    dagger.csv, dagger.png  the rows as a table, interventions per 100 m against round

Resume: a round is finished when its row is in ``dagger.json``'s ``rounds``. ``--resume`` checks that the
settings match (naming the ones that differ) and continues at the first unfinished round: a round
cut off while collecting is collected again (its partial shards are discarded), one cut off while
training resumes from the training run's own resume checkpoint, one cut off while evaluating
reuses its finished rollouts. An existing ``--out`` is refused without ``--resume`` or
``--overwrite``; a lock file keeps a second writer out.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import shlex
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np

import ocdrive_env
from ocdrive_env.control import N_ACTIONS
from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import parse_location

from ocdrive_agents.data.collect import (FPS, MIN_SHARDS, SHARD_TARGET_FRAMES, Settings, _image_size, _nonneg_int, _Parser,
                      _positive_int, _seed)
from ocdrive_agents.data.dataset import (EXTRA_FIELDS, MANIFEST_NAME, SMALL_CHUNK_FRAMES, SMALL_COMPRESSION, TMP_SUFFIX, DatasetError,
                      ShardWriter, check_shard, lock_directory, open_dataset, read_manifest, shard_name,
                      unlock_directory, write_manifest)
from ocdrive_agents.data.episodes import ENV_SCENES, FRAME_FIELDS, FUTURE_FRAMES, Episode, future_speeds, new_frames, record_frame
from ocdrive_agents.evaluation.protocol import Protocol
from ocdrive_agents.dagger.mixture import (DAGGER_FIELDS, DaggerError, MixtureSpec, after_collision,  # noqa: F401
                                           drive_mixture_episode, make_mixture_env)
from ocdrive_env.expert import ExpertConfig
from ocdrive_agents.policies.models import MODEL_NAMES, load_checkpoint, read_checkpoint_config
from ocdrive_agents.evaluation.rollout import PolicyDriver, resolve_locations, run_evaluation
from ocdrive_agents.training.train import RESUME_DIR, STATE_FILE, SUMMARY_FILE, TrainConfig, train

SCHEMA_VERSION = 1
SUMMARY_NAME = "dagger.json"
CSV_NAME = "dagger.csv"
PLOT_NAME = "dagger.png"
LOCK_NAME = ".dagger.lock"
DATA_DIR = "data"
EXPERT_DIR = "expert-data"          # round 0's expert collection while it runs (removed once imported)
BETA_KINDS = ("linear", "exponential")
RETRAIN = ("continue", "scratch")
DEFAULT_EXPONENTIAL_P = 0.5
EXIT_USAGE, EXIT_ERROR, EXIT_INTERRUPTED = 2, 1, 130

METRICS = ("interventions_per_100m", "collisions_per_100m", "distance_between_interventions_m")


# ------------------------------------------------------------------------------ the schedule
def beta_schedule(kind: str, param: float | None, round_index: int, rounds: int) -> float:
    """The probability that the expert acts in round ``round_index`` (see the module docstring).

    ``beta_0 = 1``; linear ``max(0, 1 - i / N)`` with ``N = param`` (default ``rounds``);
    exponential ``p ** i`` with ``p = param`` in [0, 1] (default 0.5). Raises :class:`DaggerError`
    for an unknown kind or a parameter that gives a beta outside [0, 1].
    """
    if kind not in BETA_KINDS:
        raise DaggerError(f"beta={kind!r} is not a schedule; choose one of {', '.join(BETA_KINDS)}")
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 1:
        raise DaggerError(f"rounds={rounds!r} must be a whole number >= 1")
    if isinstance(round_index, bool) or not isinstance(round_index, (int, np.integer)) or round_index < 0:
        raise DaggerError(f"round_index={round_index!r} must be a whole number >= 0")
    if param is not None and (isinstance(param, bool) or not isinstance(param, (int, float, np.floating, np.integer))
                              or not math.isfinite(float(param))):
        raise DaggerError(f"beta_param={param!r} must be a finite number")
    if kind == "linear":
        n = float(rounds if param is None else param)
        if n <= 0:
            raise DaggerError(f"beta_param={param!r} is out of range for the linear schedule: it is N in "
                              "beta_i = 1 - i/N (the round where beta reaches 0), give N > 0")
        beta = 1.0 - round_index / n
    else:
        p = DEFAULT_EXPONENTIAL_P if param is None else float(param)
        if not 0.0 <= p <= 1.0:
            raise DaggerError(f"beta_param={param!r} is out of range for the exponential schedule: beta_i = p**i "
                              "must stay in [0, 1], give p in [0, 1]")
        beta = p ** round_index
    if round_index == 0:
        return 1.0
    return float(min(1.0, max(0.0, beta)))


# ------------------------------------------------------------------------------ the settings
def _default_workers() -> int:
    return os.cpu_count() or 1


@dataclass(frozen=True)
class DaggerConfig:
    """Everything that decides a DAgger run (all but ``workers`` must match on resume)."""

    model: str = "sparse"
    env_id: str = "OCDrive-Urban-v0"
    rounds: int = 3
    frames_per_round: int = 3000
    beta: str = "linear"
    beta_param: float | None = None
    max_frames: int | None = None
    seed: int = 0
    boxes: str = "gt"
    retrain: str = "continue"
    epochs: int = 3
    round_epochs: int = 1
    round0_frames: int = 20000
    episode_s: float = 60.0
    image_size: tuple[int, int] = (96, 160)
    eval_rollouts: int = 1
    eval_minutes: float = 2.0
    workers: int = field(default_factory=_default_workers)

    def __post_init__(self) -> None:
        def whole(name, low, high=10 ** 12):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
                raise DaggerError(f"{name}={v!r} must be a whole number in [{low}, {high}]")

        if self.model not in MODEL_NAMES:
            raise DaggerError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if self.env_id not in ENV_SCENES:
            raise DaggerError(f"env_id={self.env_id!r} is not valid; choose one of {', '.join(sorted(ENV_SCENES))}")
        whole("rounds", 1, 1000)
        whole("frames_per_round", 1)
        beta_schedule(self.beta, self.beta_param, 1, self.rounds)        # kind and parameter
        if self.max_frames is not None:
            whole("max_frames", 1)
            if self.max_frames < self.frames_per_round:
                raise DaggerError(f"max_frames={self.max_frames} is below frames_per_round={self.frames_per_round}: "
                                  "a round's own frames would not fit; raise --max-frames or lower --frames-per-round")
        whole("seed", 0, 2 ** 32 - 1)
        if self.boxes not in ("gt", "noisy"):
            raise DaggerError(f"boxes={self.boxes!r} is not valid; choose gt or noisy")
        if self.retrain not in RETRAIN:
            raise DaggerError(f"retrain={self.retrain!r} is not valid; choose one of {', '.join(RETRAIN)}")
        whole("epochs", 1, 10_000)
        whole("round_epochs", 1, 10_000)
        whole("round0_frames", 1)
        if not (isinstance(self.episode_s, (int, float)) and 1.0 <= self.episode_s <= 3600.0):
            raise DaggerError(f"episode_s={self.episode_s!r} is out of range; give seconds in [1, 3600]")
        try:
            size = tuple(int(v) for v in self.image_size)
        except (TypeError, ValueError):
            size = ()
        if len(size) != 2 or not all(16 <= v <= 2048 for v in size):
            raise DaggerError(f"image_size={self.image_size!r} must be (height, width), each 16..2048 pixels")
        object.__setattr__(self, "image_size", size)
        whole("eval_rollouts", 0, 1000)
        if not (isinstance(self.eval_minutes, (int, float)) and 0.0 < self.eval_minutes <= 24 * 60):
            raise DaggerError(f"eval_minutes={self.eval_minutes!r} is out of range; give minutes in (0, 1440]")
        whole("workers", 1, 4096)

    @property
    def episode_frames(self) -> int:
        return max(1, int(round(self.episode_s * FPS)))

    def betas(self) -> list[float]:
        """``beta_0 .. beta_rounds``."""
        return [beta_schedule(self.beta, self.beta_param, i, self.rounds) for i in range(self.rounds + 1)]

    def record(self) -> dict:
        """The settings as stored in (and compared against) ``dagger.json``; ``workers`` left out."""
        d = asdict(self)
        d.pop("workers")
        d["image_size"] = list(self.image_size)
        return json.loads(json.dumps(d))

    def command(self, out: Path) -> str:
        h, w = self.image_size
        parts = [f"python -m ocdrive_agents.dagger --model {self.model} --env {self.env_id} --out {shlex.quote(str(out))}",
                 f"--rounds {self.rounds} --frames-per-round {self.frames_per_round} --beta {self.beta}"]
        if self.beta_param is not None:
            parts.append(f"--beta-param {self.beta_param:g}")
        if self.max_frames is not None:
            parts.append(f"--max-frames {self.max_frames}")
        parts.append(f"--seed {self.seed} --boxes {self.boxes} --retrain {self.retrain} --epochs {self.epochs} "
                     f"--round-epochs {self.round_epochs} --round0-frames {self.round0_frames} "
                     f"--episode-s {self.episode_s:g} --image-size {h}x{w} --eval-rollouts {self.eval_rollouts} "
                     f"--eval-minutes {self.eval_minutes:g}")
        return " ".join(parts)


FLAGS = {"model": "--model", "env_id": "--env", "rounds": "--rounds", "frames_per_round": "--frames-per-round",
         "beta": "--beta", "beta_param": "--beta-param", "max_frames": "--max-frames", "seed": "--seed",
         "boxes": "--boxes", "retrain": "--retrain", "epochs": "--epochs", "round_epochs": "--round-epochs",
         "round0_frames": "--round0-frames", "episode_s": "--episode-s", "image_size": "--image-size",
         "eval_rollouts": "--eval-rollouts", "eval_minutes": "--eval-minutes", "data": "--data",
         "round0_checkpoint": "--round0-checkpoint"}


def episode_seed(seed: int, round_index: int, j: int) -> int:
    """The seed of episode ``j`` of round ``round_index`` of a run with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(round_index), int(j)]).generate_state(1, np.uint32)[0])


def plan_round(cfg: DaggerConfig, round_index: int, first_episode: int) -> list[list[MixtureSpec]]:
    """Round ``round_index``'s episodes, grouped into shards of consecutive episodes (as collection does)."""
    per = cfg.episode_frames
    n = math.ceil(cfg.frames_per_round / per)
    beta = beta_schedule(cfg.beta, cfg.beta_param, round_index, cfg.rounds)
    specs = [MixtureSpec(env_id=cfg.env_id, index=first_episode + j, seed=episode_seed(cfg.seed, round_index, j),
                         frames=per if j < n - 1 else cfg.frames_per_round - per * (n - 1), round=round_index,
                         beta=beta, image_size=tuple(cfg.image_size), boxes=cfg.boxes)
             for j in range(n)]
    per_shard = max(1, round(SHARD_TARGET_FRAMES / per))
    per_shard = max(1, min(per_shard, math.ceil(n / MIN_SHARDS)))
    return [specs[a:a + per_shard] for a in range(0, n, per_shard)]


# ------------------------------------------------------------------------------ collection workers
_WORKER: dict = {}


def _load_learner(checkpoint: str):
    model, _ = load_checkpoint(checkpoint)
    return PolicyDriver(model)


def _init_worker(checkpoint: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the main process handles Ctrl-C
    import torch

    torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER["learner"] = _load_learner(checkpoint)


def _collect_shard(task) -> dict:
    """Drive a group of episodes and write them as one shard; returns its manifest entry + stats."""
    path, specs = task
    learner = _WORKER["learner"]
    env = _WORKER.get("env")
    if env is None:
        env = _WORKER["env"] = make_mixture_env(specs[0])
    learner_frames = collisions = 0
    t0 = time.perf_counter()
    with ShardWriter(path, attrs={"env_id": specs[0].env_id, "round": int(specs[0].round)}) as writer:
        for spec in specs:
            ep = drive_mixture_episode(spec, learner, env=env)
            writer.write(ep)
            learner_frames += int((~ep.frames["expert_acted"]).sum())
            collisions += int(np.sum(np.diff(ep.frames["collision"].astype(np.int8), prepend=0) > 0))
    return {"file": Path(path).name, "frames": sum(s.frames for s in specs), "episodes": len(specs),
            "first_episode": specs[0].index, "round": int(specs[0].round), "learner_frames": learner_frames,
            "collisions": collisions, "seconds": time.perf_counter() - t0}


def _run_collection(tasks: list, checkpoint: Path, workers: int, progress: bool, desc: str) -> list[dict]:
    total = sum(sum(s.frames for s in specs) for _, specs in tasks)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", dynamic_ncols=True, disable=not progress)
    results = []
    try:
        if workers > 1 and len(tasks) > 1:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(tasks)), initializer=_init_worker, initargs=(str(checkpoint),)) as pool:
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


# ------------------------------------------------------------------------------ the aggregate dataset
def _add_columns(path: Path, round_index: int) -> None:
    """Add the :data:`DAGGER_FIELDS` columns of expert frames to a demonstration shard, in place."""
    with h5py.File(path, "a", locking=False) as f:
        n = int(f.attrs["n_frames"])
        values = {"round": round_index, "expert_acted": True, "learner_action": -1}
        for name, dtype in DAGGER_FIELDS.items():
            if name in f["frames"]:
                del f["frames"][name]
            dt = np.dtype(dtype)
            rows = max(1, min(SMALL_CHUNK_FRAMES, n))
            compression, opts = SMALL_COMPRESSION
            f["frames"].create_dataset(name, data=np.full(n, values[name], dt), maxshape=(None,), chunks=(rows,),
                                       compression=compression, compression_opts=opts, shuffle=dt.itemsize > 1,
                                       fletcher32=True)
        f.attrs["round"] = int(round_index)


def _data_manifest(cfg: DaggerConfig, out: Path, entries: list[dict], rounds: dict, next_shard: int,
                   next_episode: int, source: dict) -> dict:
    return {"package_version": ocdrive_env.__version__, "dagger": True, "env_id": cfg.env_id,
            "scene": ENV_SCENES[cfg.env_id], "image_size": list(cfg.image_size), "seed": cfg.seed,
            "expert": asdict(ExpertConfig()), "round0_source": source,
            "n_frames": int(sum(e["frames"] for e in entries)), "n_episodes": int(sum(e["episodes"] for e in entries)),
            "n_shards": len(entries), "shards": entries, "rounds": rounds, "next_shard": int(next_shard),
            "next_episode": int(next_episode), "complete": True,
            "command": cfg.command(out)}


def _shard_entry(path: Path, round_index: int) -> dict:
    info = check_shard(path)
    return {"file": path.name, "frames": info["n_frames"], "episodes": info["n_episodes"],
            "first_episode": int(info["episodes"]["index"][0]), "round": int(round_index)}


def _rewrite_shard(src: Path, dst: Path, keep: dict[int, int]) -> dict | None:
    """Write the episodes of ``src`` named in ``keep`` (episode index -> frames kept from its start)
    to ``dst``; returns its entry, or None when nothing is kept."""
    if not keep:
        return None
    with h5py.File(src, "r", locking=False) as f:
        eps = {name: f["episodes"][name][()] for name in f["episodes"]}
        names = [k for k in f["frames"] if k not in EXTRA_FIELDS]
        attrs = {k: v for k, v in f.attrs.items() if k not in ("schema_version", "complete", "n_frames", "n_episodes")}
        with ShardWriter(dst, attrs=attrs) as writer:
            for j, index in enumerate(eps["index"]):
                n = keep.get(int(index))
                if not n:
                    continue
                a = int(eps["start"][j])
                frames = {name: f["frames"][name][a:a + n] for name in names}
                loc = eps["location"][j]
                drv = eps["driver"][j]
                ep_attrs = {"index": int(index), "seed": int(eps["seed"][j]),
                            "location": loc.decode() if isinstance(loc, bytes) else str(loc),
                            "location_seed": int(eps["location_seed"][j]), "time_of_day_h": float(eps["time_of_day_h"][j]),
                            "driver": drv.decode() if isinstance(drv, bytes) else str(drv)}
                writer.write(Episode(frames=frames, attrs=ep_attrs))
    return _shard_entry(dst, int(attrs.get("round", 0)))


def _bound(entries: list[dict], data: Path, max_frames: int, newest: int, seed: int,
           next_shard: int) -> tuple[list[dict], int, dict[int, int]]:
    """Drop frames of the oldest rounds first until the aggregate holds at most ``max_frames``.

    Within a round, shards are taken in a seeded random order (each shard is consecutive
    episodes, each at its own random training location) and dropped whole while they fit in
    the excess; the rest comes from one more shard: a seeded random subset of its episodes and
    the end of one more episode, so at most one shard per call is rewritten (under a new name).
    Returns ``(entries, next_shard, {round: frames dropped})``.
    """
    total = sum(e["frames"] for e in entries)
    dropped: dict[int, int] = {}
    while total > max_frames:
        excess = total - max_frames
        oldest = min(e["round"] for e in entries)
        mine = [e for e in entries if e["round"] == oldest]
        have = sum(e["frames"] for e in mine)
        if have <= excess:
            if oldest == newest:        # DaggerConfig keeps max_frames >= frames_per_round
                raise DaggerError(f"max_frames={max_frames} cannot hold round {newest}; raise --max-frames")
            entries = [e for e in entries if e["round"] != oldest]
            dropped[oldest] = dropped.get(oldest, 0) + have
            total -= have
            continue
        rng = np.random.default_rng([int(seed), 0xB0D, int(newest), int(oldest)])
        gone, left, cut = set(), excess, None
        for k in rng.permutation(len(mine)):
            e = mine[k]
            if e["frames"] <= left:
                gone.add(e["file"])
                left -= e["frames"]
            else:
                cut = e
                break
            if left == 0:
                break
        new_entries = []
        for e in entries:
            if e["file"] in gone:
                continue
            if cut is not None and e["file"] == cut["file"] and left > 0:
                info = check_shard(data / e["file"], e["frames"], e["episodes"])
                eps = [(int(i), int(n)) for i, n in zip(info["episodes"]["index"], info["episodes"]["length"])]
                keep = dict(eps)
                for j in rng.permutation(len(eps)):
                    i, n = eps[j]
                    if n <= left:
                        del keep[i]
                        left -= n
                    else:
                        keep[i] = n - left       # trim its end: the frames kept stay a prefix
                        left = 0
                    if left == 0:
                        break
                dst = data / shard_name(next_shard)
                next_shard += 1
                e = _rewrite_shard(data / e["file"], dst, keep)
            new_entries.append(e)
        entries = new_entries
        dropped[oldest] = dropped.get(oldest, 0) + excess
        total -= excess
    return entries, next_shard, dropped


def _referenced(data: Path) -> set[str]:
    try:
        return {e["file"] for e in read_manifest(data)["shards"]}
    except DatasetError:
        return set()


def _clean_data(data: Path) -> int:
    """Delete the shards (and temporary files) of ``data`` that its manifest does not list."""
    keep = _referenced(data)
    n = 0
    if data.is_dir():
        for p in data.iterdir():
            if p.name == MANIFEST_NAME:
                continue
            if p.name.endswith(TMP_SUFFIX) or (p.suffix == ".h5" and p.name not in keep):
                p.unlink()
                n += 1
    return n


# ------------------------------------------------------------------------------ the run directory
def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + TMP_SUFFIX)
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def _lock(out: Path):
    return lock_directory(out / LOCK_NAME, f"another DAgger run is writing to {out} right now; wait for it or stop it",
                          DaggerError)


def _unlock(out: Path, fd) -> None:
    unlock_directory(out / LOCK_NAME, fd)


def _settings_doc(cfg: DaggerConfig, data: Path | None, round0_checkpoint: Path | None) -> dict:
    return {**cfg.record(), "data": None if data is None else str(Path(data).resolve()),
            "round0_checkpoint": None if round0_checkpoint is None else str(Path(round0_checkpoint).resolve())}


def _differences(old: dict, new: dict) -> list[str]:
    return [f"{FLAGS.get(k, k)} {old.get(k)!r} there, {new.get(k)!r} here"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def write_table(out: Path, doc: dict) -> None:
    """``dagger.csv`` and ``dagger.png`` from the rows of ``dagger.json``."""
    rows = doc["rounds"]
    cols = ["round", "beta", "frames_collected", "learner_share", "aggregate_frames", "train_frames", "val_loss",
            "val_accuracy"] + [f"{m}_{s}" for m in METRICS for s in ("mean", "ci_low", "ci_high")] + ["eval_km"]
    tmp = out / (CSV_NAME + TMP_SUFFIX)
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            vals = [r["round"], f"{r['beta']:.6g}", r["frames_collected"], f"{r['learner_share']:.4f}",
                    r["aggregate_frames"], r.get("train_frames", ""),
                    "" if r.get("val_loss") is None else f"{r['val_loss']:.6f}",
                    "" if r.get("val_accuracy") is None else f"{r['val_accuracy']:.6f}"]
            for m in METRICS:
                s = r.get(m)
                vals += ["", "", ""] if s is None else [f"{s[k]:.6g}" for k in ("mean", "ci_low", "ci_high")]
            vals.append("" if r.get("eval_distance_m") is None else f"{r['eval_distance_m'] / 1000:.4f}")
            w.writerow(vals)
    os.replace(tmp, out / CSV_NAME)
    plot(out / PLOT_NAME, doc)


def plot(path: Path, doc: dict) -> None:
    """Interventions per 100 m against round, with the 95% intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    s = doc.get("settings", {})
    fig = Figure(figsize=(5.0, 3.4), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    pts = [(r["round"], r["interventions_per_100m"]) for r in doc["rounds"] if r.get("interventions_per_100m")]
    if pts:
        x = np.array([p[0] for p in pts])
        y = np.array([p[1]["mean"] for p in pts])
        lo = np.array([p[1]["ci_low"] for p in pts])
        hi = np.array([p[1]["ci_high"] for p in pts])
        ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], marker="o", capsize=3,
                    label=f"{s.get('model', '')} ({s.get('boxes', '')} boxes)")
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, "no closed-loop evaluation yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("DAgger round (0 = behavioural cloning)")
    ax.set_ylabel("interventions per 100 m")
    ax.set_title(f"DAgger on {s.get('env_id', '')}, beta {s.get('beta', '')}", fontsize=9)
    rounds = s.get("rounds")
    if rounds is not None:
        ax.set_xticks(range(int(rounds) + 1))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------ the run
def _val(summary: dict) -> dict:
    hist = summary.get("history") or []
    v = (hist[-1].get("val") if hist else None) or {}
    return {"val_loss": v.get("loss"), "val_accuracy": v.get("accuracy"),
            "train_frames": (summary.get("split") or {}).get("train_frames")}


def run_dagger(cfg: DaggerConfig, out: Path, data: Path | None = None, round0_checkpoint: Path | None = None,
               resume: bool = False, overwrite: bool = False, progress: bool = True, echo=print,
               device: str = "cpu") -> dict:
    """Run (or finish, with ``resume``) the DAgger study ``cfg`` into ``out``; returns ``dagger.json``.

    Args:
        cfg: the settings.
        out: the run directory (layout in the module docstring).
        data: an expert dataset for round 0 (else ``cfg.round0_frames`` are collected); it is
            copied into ``out/data`` (with the DAgger columns added), never modified.
        round0_checkpoint: a BC run directory trained on ``data`` (needs ``data``), used as
            round 0 instead of training it again; its files are copied into ``out/round-0``.
        resume, overwrite: continue the run in ``out`` / delete it and start again.
        progress: progress bars.
        echo: where the per-round summary lines go.

    Raises :class:`DaggerError` (and the :class:`~ocdrive_env.errors.OCDriveError`\\ s of the
    dataset, training and models) with one line saying what to do, and ``KeyboardInterrupt``
    when interrupted (everything finished is kept; resume with ``resume=True``).
    """
    out = Path(out)
    if resume and overwrite:
        raise DaggerError("resume and overwrite exclude each other; choose one")
    # ---- check the inputs before touching anything
    src_manifest = None
    if round0_checkpoint is not None and data is None:
        raise DaggerError("--round0-checkpoint needs --data, the dataset it was trained on (round 0's share of the "
                          "aggregate)")
    if data is not None:
        data = Path(data)
        src = open_dataset(data)
        src_manifest = src.manifest
        src.close()
        if src_manifest.get("env_id") != cfg.env_id:
            raise DaggerError(f"--data {data} was collected in {src_manifest.get('env_id')}, not {cfg.env_id}; "
                              "pass the matching --env or another --data")
        size = tuple(src_manifest.get("image_size") or ())
        if size != tuple(cfg.image_size):
            raise DaggerError(f"--data {data} has images of {size}, the run is set to {tuple(cfg.image_size)}; pass "
                              f"--image-size {size[0]}x{size[1]}" if len(size) == 2 else f"--data {data} has no image size")
        if any(name in src.field_info for name in DAGGER_FIELDS):
            raise DaggerError(f"--data {data} already has DAgger columns (is it another run's data/?); give an "
                              "expert dataset written by python -m ocdrive_agents.collect")
    if round0_checkpoint is not None:
        round0_checkpoint = Path(round0_checkpoint)
        mcfg, extra = read_checkpoint_config(round0_checkpoint)
        if mcfg.name != cfg.model:
            raise DaggerError(f"--round0-checkpoint {round0_checkpoint} holds a {mcfg.name!r} model, not "
                              f"{cfg.model!r}; pass --model {mcfg.name} or another checkpoint")
        boxes = (extra.get("train") or {}).get("boxes")
        if boxes is not None and boxes != cfg.boxes:
            raise DaggerError(f"--round0-checkpoint {round0_checkpoint} was trained on {boxes} boxes, the run uses "
                              f"{cfg.boxes}; pass --boxes {boxes}")
    settings = _settings_doc(cfg, data, round0_checkpoint)
    if out.exists() and not out.is_dir():
        raise DaggerError(f"--out {out} exists and is not a directory; choose a directory path")
    existing = [p for p in out.iterdir() if p.name != LOCK_NAME] if out.is_dir() else []
    summary_path = out / SUMMARY_NAME
    old = None
    if existing:
        if not (resume or overwrite):
            raise DaggerError(f"--out {out} already holds a DAgger run (or other files); pass --resume to continue it, "
                              "--overwrite to replace it, or choose another --out")
        if not summary_path.is_file():
            raise DaggerError(f"{'cannot --resume' if resume else '--overwrite: refusing to empty'} {out}: it has no "
                              f"{SUMMARY_NAME}, so it is not a DAgger run; choose another --out")
        if resume:
            try:
                old = json.loads(summary_path.read_text())
            except (OSError, ValueError) as exc:
                raise DaggerError(f"{summary_path} cannot be read ({exc}); start again with --overwrite") from None
            diff = _differences(old.get("settings", {}), settings)
            if diff:
                raise DaggerError(f"cannot --resume {out}: it was started with other settings ({'; '.join(diff)}); "
                                  f"rerun with its settings ({old.get('command', 'see ' + SUMMARY_NAME)}) or pass --overwrite")
    elif resume and not summary_path.is_file():
        raise DaggerError(f"nothing to resume in {out}; run without --resume to start")

    out.mkdir(parents=True, exist_ok=True)
    lock_fd = _lock(out)
    try:
        if overwrite and existing:
            for p in existing:
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            echo(f"--overwrite: removed the old run in {out}")
        doc = old or {"schema_version": SCHEMA_VERSION, "package_version": ocdrive_env.__version__,
                      "settings": settings, "betas": cfg.betas(), "command": cfg.command(out),
                      "round0": None, "rounds": [], "complete": False}
        doc["workers"] = cfg.workers
        doc["eval_image_size"] = [96, 160]          # rollout.run_evaluation renders at the env default
        if tuple(cfg.image_size) != (96, 160) and cfg.eval_rollouts > 0 and not doc["rounds"]:
            echo(f"note: the closed-loop evaluation renders 96x160 images; the models are trained on "
                 f"{cfg.image_size[0]}x{cfg.image_size[1]} (they are fully convolutional)")
        _write_json(summary_path, doc)
        data_dir = out / DATA_DIR
        data_dir.mkdir(exist_ok=True)
        removed = _clean_data(data_dir)
        if removed and resume:
            echo(f"--resume: discarded {removed} partial files of an unfinished round in {data_dir}")
        locations = resolve_locations("test", cfg.env_id)
        protocol = Protocol(rollouts=max(cfg.eval_rollouts, 1), minutes=float(cfg.eval_minutes))
        finished = {r["round"] for r in doc["rounds"]}
        if resume:
            todo = [r for r in range(cfg.rounds + 1) if r not in finished]
            echo(f"--resume: {len(finished)} of {cfg.rounds + 1} rounds finished" +
                 (f", continuing at round {todo[0]}" if todo else ", nothing to do"))
        for r in range(cfg.rounds + 1):
            if r in finished:
                continue
            run_dir = out / f"round-{r}"
            t0 = time.perf_counter()
            manifest = read_manifest(data_dir) if (data_dir / MANIFEST_NAME).is_file() else None
            rounds = dict(manifest["rounds"]) if manifest else {}
            # ---- 1. collect and aggregate
            if str(r) not in rounds:
                if run_dir.exists():
                    shutil.rmtree(run_dir)          # anything there belongs to an attempt before the data
                entries = list(manifest["shards"]) if manifest else []
                next_shard = manifest["next_shard"] if manifest else 0
                next_episode = manifest["next_episode"] if manifest else 0
                source = manifest["round0_source"] if manifest else None
                if r == 0:
                    new, source, stats = _round0_data(cfg, out, data_dir, data, src_manifest, progress, echo)
                    next_shard = len(new)
                    next_episode = max(int(e["first_episode"]) + int(e["episodes"]) for e in new)
                else:
                    plan = plan_round(cfg, r, next_episode)
                    tasks = []
                    for specs in plan:
                        tasks.append((str(data_dir / shard_name(next_shard)), specs))
                        next_shard += 1
                    res = _run_collection(tasks, out / f"round-{r - 1}", cfg.workers, progress, f"round {r} collect")
                    new = [{k: x[k] for k in ("file", "frames", "episodes", "first_episode", "round")} for x in res]
                    next_episode += sum(len(s) for s in plan)
                    frames = sum(x["frames"] for x in res)
                    stats = {"frames": frames, "episodes": sum(x["episodes"] for x in res),
                             "learner_frames": sum(x["learner_frames"] for x in res),
                             "collisions": sum(x["collisions"] for x in res),
                             "beta": beta_schedule(cfg.beta, cfg.beta_param, r, cfg.rounds)}
                entries = entries + new
                dropped = {}
                if cfg.max_frames is not None:
                    entries, next_shard, dropped = _bound(entries, data_dir, cfg.max_frames, r, cfg.seed, next_shard)
                for k, n in dropped.items():
                    rounds[str(k)] = {**rounds[str(k)], "dropped": rounds[str(k)].get("dropped", 0) + n}
                stats["collect_s"] = round(time.perf_counter() - t0, 2)
                stats["dropped"] = 0
                rounds[str(r)] = stats
                manifest = _data_manifest(cfg, out, entries, rounds, next_shard, next_episode, source)
                write_manifest(data_dir, manifest)
                _clean_data(data_dir)                # shards replaced by rewritten ones
                if r == 0 and (out / EXPERT_DIR).exists():
                    shutil.rmtree(out / EXPERT_DIR)
            stats = rounds[str(r)]
            aggregate = int(manifest["n_frames"])
            by_round = {}
            for e in manifest["shards"]:
                by_round[str(e["round"])] = by_round.get(str(e["round"]), 0) + int(e["frames"])
            t1 = time.perf_counter()
            # ---- 2. train
            init_from = None
            if r == 0 and round0_checkpoint is not None:
                summary, how = _copy_round0(round0_checkpoint, run_dir), "copied"
            else:
                scratch = r == 0 or cfg.retrain == "scratch"
                tcfg = TrainConfig(model=cfg.model, boxes=cfg.boxes, epochs=cfg.epochs if scratch else cfg.round_epochs,
                                   seed=cfg.seed)
                init_from = None if scratch else out / f"round-{r - 1}"
                summary, again = None, (run_dir / RESUME_DIR / STATE_FILE).is_file()
                if (run_dir / SUMMARY_FILE).is_file():      # trained before it was cut off evaluating
                    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
                    s = summary.get("settings", {})
                    if s.get("dataset_frames") != aggregate or s.get("config", {}).get("epochs") != tcfg.epochs:
                        summary, again = None, False
                if summary is None:
                    summary = train(tcfg, data_dir, run_dir, resume=again, overwrite=not again, progress=progress,
                                    echo=echo, init_from=init_from, device=device)
                how = "trained"
            t2 = time.perf_counter()
            # ---- 3. evaluate
            metrics = None
            if cfg.eval_rollouts > 0:
                metrics = run_evaluation(cfg.model, locations, cfg.boxes, protocol, run_dir / "eval",
                                         checkpoint=run_dir, seed=cfg.seed, workers=cfg.workers, progress=progress)
            t3 = time.perf_counter()
            frames = int(stats["frames"])
            row = {"round": r, "beta": float(stats.get("beta", 1.0)), "frames_collected": frames,
                   "episodes_collected": int(stats.get("episodes", 0)),
                   "learner_share": float(stats.get("learner_frames", 0)) / max(frames, 1),
                   "collection_collisions": stats.get("collisions"),
                   "aggregate_frames": aggregate, "aggregate_by_round": by_round, **_val(summary),
                   "checkpoint": run_dir.name, "weights": how,
                   "init_from": None if init_from is None else init_from.name}
            if metrics is not None:
                o = metrics["overall"]
                row.update({m: {k: float(o[m][k]) for k in ("mean", "ci_low", "ci_high")} for m in METRICS})
                row["eval_distance_m"] = float(o["distance_m"]["mean"]) * int(o["n_rollouts"])
                row["eval_rollouts"] = int(o["n_rollouts"])
            else:
                row.update({m: None for m in METRICS})
            row["seconds"] = {"collect": stats.get("collect_s"), "train": round(t2 - t1, 2), "eval": round(t3 - t2, 2)}
            if r == 0:
                doc["round0"] = {"data": "given" if data is not None else "collected", "source": manifest["round0_source"],
                                 "checkpoint": None if round0_checkpoint is None else
                                 {"source": str(round0_checkpoint.resolve()), "mode": "copied"}}
            doc["rounds"] = [x for x in doc["rounds"] if x["round"] != r] + [row]
            doc["rounds"].sort(key=lambda x: x["round"])
            doc["complete"] = len(doc["rounds"]) == cfg.rounds + 1
            _write_json(summary_path, doc)
            write_table(out, doc)
            echo(_summary_line(row))
        if not doc["complete"]:
            doc["complete"] = True
            _write_json(summary_path, doc)
        return doc
    finally:
        _unlock(out, lock_fd)


def _summary_line(row: dict) -> str:
    parts = [f"round {row['round']}: beta {row['beta']:.3f}, {row['frames_collected']} frames "
             f"({row['learner_share']:.0%} driven by the learner), aggregate {row['aggregate_frames']}"]
    if row.get("val_loss") is not None:
        parts.append(f"val loss {row['val_loss']:.3f} acc {row['val_accuracy']:.3f}")
    iv = row.get("interventions_per_100m")
    if iv:
        parts.append(f"interventions/100m {iv['mean']:.3f} [{iv['ci_low']:.3f}, {iv['ci_high']:.3f}]")
    s = row["seconds"]
    parts.append(f"{s['collect'] or 0:.0f}+{s['train']:.0f}+{s['eval']:.0f} s")
    return ", ".join(parts)


def _round0_data(cfg: DaggerConfig, out: Path, data_dir: Path, data: Path | None, src_manifest: dict | None,
                 progress: bool, echo) -> tuple[list[dict], dict, dict]:
    """Round 0's expert shards copied into ``data_dir`` with the DAgger columns; returns
    ``(entries, source record, stats)``."""
    from ocdrive_agents.data.collect import collect

    t0 = time.perf_counter()
    if data is None:
        settings = Settings(env_id=cfg.env_id, frames=cfg.round0_frames, seed=cfg.seed, episode_s=cfg.episode_s,
                            image_size=tuple(cfg.image_size))
        staging = out / EXPERT_DIR
        again = staging.is_dir() and any(staging.iterdir())
        src_manifest = collect(settings, staging, cfg.workers, resume=again, quiet=not progress)
        src = staging
        source = {"collected": True, "settings": settings.record(), "command": settings.command(staging)}
    else:
        src = data
        source = {"collected": False, "path": str(data.resolve()), "command": src_manifest.get("command"),
                  "n_frames": src_manifest.get("n_frames")}
    entries = []
    for k, e in enumerate(src_manifest["shards"]):
        dst = data_dir / shard_name(k)
        tmp = dst.with_name(dst.name + TMP_SUFFIX)
        shutil.copyfile(src / e["file"], tmp)       # a copy: the source dataset is never modified
        _add_columns(tmp, 0)
        os.replace(tmp, dst)
        entries.append({**_shard_entry(dst, 0)})
    frames = sum(e["frames"] for e in entries)
    stats = {"frames": frames, "episodes": sum(e["episodes"] for e in entries), "learner_frames": 0,
             "collisions": None, "beta": 1.0, "seconds_source": round(time.perf_counter() - t0, 2)}
    return entries, source, stats


def _copy_round0(src: Path, dst: Path) -> dict:
    """Copy a BC run's checkpoint (and its logs, not its resume state) into ``dst``; returns its
    train.json (or a stub)."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_file() and not p.name.endswith(TMP_SUFFIX):
            shutil.copy2(p, dst / p.name)
    path = dst / SUMMARY_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


# ------------------------------------------------------------------------------ the CLI
def _fraction_or_number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _minutes(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of minutes") from None
    if not (math.isfinite(v) and 0 < v <= 24 * 60):
        raise argparse.ArgumentTypeError(f"{text!r} is out of range; give minutes in (0, 1440]")
    return v


def build_parser() -> argparse.ArgumentParser:
    d = DaggerConfig(workers=1)
    cores = _default_workers()
    p = _Parser(prog="python -m ocdrive_agents.dagger",
                description="DAgger: round 0 is behavioural cloning on expert data; each further round rolls out the "
                            "expert/learner mixture on training locations, labels every frame with the expert, "
                            "aggregates, retrains and evaluates closed loop on the held-out locations.",
                epilog="Beta: linear beta_i = max(0, 1 - i/N), N = --beta-param (default --rounds); exponential "
                       "beta_i = p**i, p = --beta-param in [0, 1] (default 0.5); beta_0 = 1. Exit codes: 0 done, "
                       "1 error (one line on stderr), 2 bad arguments (nothing written), 130 interrupted (rerun "
                       "with --resume).")
    p.add_argument("--model", default=d.model, choices=MODEL_NAMES, help=f"policy to train (default: {d.model})")
    p.add_argument("--env", default=d.env_id, choices=sorted(ENV_SCENES), help=f"environment (default: {d.env_id})")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="run directory (required)")
    p.add_argument("--rounds", type=_positive_int, default=d.rounds, metavar="N",
                   help=f"DAgger rounds after round 0, >= 1 (default: {d.rounds})")
    p.add_argument("--frames-per-round", type=_positive_int, default=d.frames_per_round, metavar="N",
                   help=f"frames collected per round (default: {d.frames_per_round})")
    p.add_argument("--beta", choices=BETA_KINDS, default=d.beta, help=f"beta schedule (default: {d.beta})")
    p.add_argument("--beta-param", type=_fraction_or_number, default=None, metavar="X",
                   help="linear: N, the round where beta reaches 0 (> 0, default --rounds); exponential: p in [0, 1] "
                        "(default 0.5)")
    p.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="bound on the aggregate dataset; the oldest rounds are subsampled first (default: no bound)")
    p.add_argument("--seed", type=_seed, default=d.seed, metavar="N", help="seed of everything (default: 0)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out at its first unfinished round")
    p.add_argument("--overwrite", action="store_true", help="delete the run in --out and start again")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="expert dataset for round 0 (default: collect --round0-frames frames)")
    p.add_argument("--round0-checkpoint", type=Path, default=None, metavar="DIR",
                   help="a BC run already trained on --data, used as round 0 (copied into --out)")
    p.add_argument("--boxes", choices=("gt", "noisy"), default=d.boxes,
                   help=f"box stream the learner sees and is trained on (default: {d.boxes})")
    p.add_argument("--retrain", choices=RETRAIN, default=d.retrain,
                   help="continue: from the last round's weights for --round-epochs; scratch: a fresh model for "
                        f"--epochs (default: {d.retrain})")
    p.add_argument("--epochs", type=_positive_int, default=d.epochs,
                   help=f"round-0 epochs (and per round with --retrain scratch) (default: {d.epochs})")
    p.add_argument("--round-epochs", type=_positive_int, default=d.round_epochs,
                   help=f"epochs per round with --retrain continue (default: {d.round_epochs})")
    p.add_argument("--round0-frames", type=_positive_int, default=d.round0_frames, metavar="N",
                   help=f"expert frames collected for round 0 without --data (default: {d.round0_frames})")
    p.add_argument("--episode-s", type=float, default=d.episode_s, metavar="S",
                   help=f"seconds per episode (default: {d.episode_s:g})")
    p.add_argument("--image-size", type=_image_size, default=d.image_size, metavar="HxW",
                   help="camera image size (default: 96x160)")
    p.add_argument("--eval-rollouts", type=_nonneg_int, default=d.eval_rollouts, metavar="N",
                   help=f"closed-loop rollouts per held-out location per round, 0 = none (default: {d.eval_rollouts})")
    p.add_argument("--eval-minutes", type=_minutes, default=d.eval_minutes, metavar="M",
                   help=f"minutes per evaluation rollout (default: {d.eval_minutes:g})")
    p.add_argument("--workers", type=_positive_int, default=cores, metavar="N",
                   help=f"worker processes (default: the number of CPU cores, {cores} here)")
    p.add_argument("--device", default="cpu", help="torch device for training, e.g. cuda (default: cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:          # --help (0) or a usage error (2, already printed)
        return int(exc.code or 0)
    try:
        if args.resume and args.overwrite:
            raise DaggerError("--resume and --overwrite exclude each other; choose one")
        if args.round0_checkpoint is not None and args.data is None:
            raise DaggerError("--round0-checkpoint needs --data, the dataset it was trained on")
        cfg = DaggerConfig(model=args.model, env_id=args.env, rounds=args.rounds, frames_per_round=args.frames_per_round,
                           beta=args.beta, beta_param=args.beta_param, max_frames=args.max_frames, seed=args.seed,
                           boxes=args.boxes, retrain=args.retrain, epochs=args.epochs, round_epochs=args.round_epochs,
                           round0_frames=args.round0_frames, episode_s=args.episode_s,
                           image_size=tuple(args.image_size), eval_rollouts=args.eval_rollouts,
                           eval_minutes=args.eval_minutes, workers=args.workers)
    except OCDriveError as exc:
        print(f"error: {exc} (see --help)", file=sys.stderr)
        return EXIT_USAGE

    def on_term(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, on_term)
    t0 = time.perf_counter()
    try:
        doc = run_dagger(cfg, args.out, data=args.data, round0_checkpoint=args.round0_checkpoint, resume=args.resume,
                         overwrite=args.overwrite, progress=not args.quiet, device=args.device)
    except KeyboardInterrupt:
        done = 0
        try:
            done = len(json.loads((Path(args.out) / SUMMARY_NAME).read_text())["rounds"])
        except (OSError, ValueError, KeyError):
            pass
        print(f"\ninterrupted: {done} finished rounds kept in {args.out}; run the same command with --resume to "
              f"continue at round {done}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OCDriveError as exc:        # DaggerError, DatasetError, TrainError, ModelError
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(f"DAgger finished: {len(doc['rounds'])} rounds in {args.out} ({time.perf_counter() - t0:.0f} s); "
          f"{args.out / SUMMARY_NAME}, {args.out / CSV_NAME}, {args.out / PLOT_NAME}")
    return 0


__all__ = ["DaggerConfig", "DaggerError", "MixtureSpec", "beta_schedule", "drive_mixture_episode", "make_mixture_env",
           "plan_round", "run_dagger", "main", "DAGGER_FIELDS"]
